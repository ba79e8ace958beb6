import json

import pytest
import torch

from fvla_rl import keys
from fvla_rl.data.store import EpisodeStore, StoreError, StoreMeta


def _new(tmp_path, **kw):
    return EpisodeStore.create(tmp_path / "store", StoreMeta(resolution=16, control_mode="pd_ee_delta_pose",
                                                              max_frames=kw.pop("max_frames", 500)), **kw)


def test_episodes_round_trip_across_processes(tmp_path, make_episode):
    s = _new(tmp_path)
    a, b = make_episode(30, seed=1), make_episode(12, seed=2)
    s.append_episode(a, task="PickCube-v1", instruction="pick", seed=0, source="test")
    s.append_episode(b, task="PushCube-v1", instruction="push", seed=0, source="test")
    r = EpisodeStore.open(tmp_path / "store")
    assert len(r) == 2 and r.num_frames == 42
    assert torch.equal(r.episode(0)[keys.PIXELS], a[keys.PIXELS])
    assert torch.equal(r.episode(1)[keys.ACTION], b[keys.ACTION])
    assert r.episode(1)[keys.EPISODE].unique().tolist() == [1]
    assert r.episode(1)[keys.TASK_ID].unique().tolist() == [1]
    assert r.meta.instructions == {"PickCube-v1": "pick", "PushCube-v1": "push"}


def test_metadata_has_stats_and_provenance(tmp_path, make_episode):
    s = _new(tmp_path)
    ep = make_episode(20)
    s.append_episode(ep, task="PickCube-v1", seed=4)
    meta = json.loads((tmp_path / "store" / "meta.json").read_text())
    assert meta["control_mode"] == "pd_ee_delta_pose" and meta["resolution"] == 16
    assert "torch" in meta["provenance"]["versions"]
    mean = torch.tensor(meta["action_stats_summary"]["mean"])
    assert torch.allclose(mean.float(), ep[keys.ACTION].mean(0), atol=1e-5)
    assert meta["episodes"][0]["seed"] == 4


def test_appendable_after_reopen(tmp_path, make_episode):
    _new(tmp_path).append_episode(make_episode(10), task="PickCube-v1", seed=0)
    w = EpisodeStore.open(tmp_path / "store", writable=True)
    w.append_episode(make_episode(7), task="PickCube-v1", seed=1)
    r = EpisodeStore.open(tmp_path / "store")
    assert [e.length for e in r.meta.episodes] == [10, 7]
    assert r.seeds_done() == {("PickCube-v1", 0), ("PickCube-v1", 1)}


def test_uncommitted_rows_are_invisible_and_overwritten(tmp_path, make_episode):
    """Rows written after the last meta.json commit (an interrupted append) do not exist for readers."""
    s = _new(tmp_path)
    s.append_episode(make_episode(10), task="PickCube-v1", seed=0)
    s.storage.set(torch.arange(10, 15), make_episode(5, seed=9).exclude(keys.INSTRUCTION).update(
        {keys.EPISODE: torch.full((5,), 1), keys.TASK_ID: torch.zeros(5, dtype=torch.long)}))  # no commit
    r = EpisodeStore.open(tmp_path / "store", writable=True)
    assert r.num_frames == 10 and len(r.storage) == 10
    ep = make_episode(6, seed=3)
    r.append_episode(ep, task="PickCube-v1", seed=1)
    assert torch.equal(EpisodeStore.open(tmp_path / "store").episode(1)[keys.PIXELS], ep[keys.PIXELS])


def test_missing_store_says_how_to_create(tmp_path):
    with pytest.raises(StoreError, match="no episode store.*fvla collect"):
        EpisodeStore.open(tmp_path / "nowhere")


def test_corrupted_meta_is_reported(tmp_path, make_episode):
    _new(tmp_path).append_episode(make_episode(10), task="PickCube-v1")
    (tmp_path / "store" / "meta.json").write_text('{"resolution": 16, "control_')
    with pytest.raises(StoreError, match="corrupted"):
        EpisodeStore.open(tmp_path / "store")


def test_inconsistent_meta_is_reported(tmp_path, make_episode):
    _new(tmp_path).append_episode(make_episode(10), task="PickCube-v1")
    meta = json.loads((tmp_path / "store" / "meta.json").read_text())
    meta["num_frames"] = 99
    (tmp_path / "store" / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(StoreError, match="inconsistent"):
        EpisodeStore.open(tmp_path / "store")


def test_missing_frames_are_reported(tmp_path, make_episode):
    import shutil

    _new(tmp_path).append_episode(make_episode(10), task="PickCube-v1")
    shutil.rmtree(tmp_path / "store" / "frames")
    with pytest.raises(StoreError, match="corrupted"):
        EpisodeStore.open(tmp_path / "store")


def test_layout_mismatch_and_full_store_are_refused(tmp_path, make_episode):
    s = _new(tmp_path, max_frames=25)
    s.append_episode(make_episode(10), task="PickCube-v1")
    with pytest.raises(StoreError, match="layout differs"):
        s.append_episode(make_episode(10, resolution=8), task="PickCube-v1")
    with pytest.raises(StoreError, match="full"):
        s.append_episode(make_episode(20), task="PickCube-v1")
    assert EpisodeStore.open(tmp_path / "store").num_frames == 10


def test_incompatible_reopen_is_refused(tmp_path, make_episode):
    _new(tmp_path).append_episode(make_episode(5), task="PickCube-v1")
    with pytest.raises(StoreError, match="resolution"):
        EpisodeStore.create(tmp_path / "store", StoreMeta(resolution=64, control_mode="pd_ee_delta_pose"), exist_ok=True)


def test_read_only_store_refuses_writes(tmp_path, make_episode):
    _new(tmp_path).append_episode(make_episode(5), task="PickCube-v1")
    with pytest.raises(StoreError, match="read-only"):
        EpisodeStore.open(tmp_path / "store").append_episode(make_episode(5), task="PickCube-v1")


def test_export_video_has_both_views_side_by_side(tmp_path, make_episode):
    import cv2

    from fvla_rl.data.export import export_episode_mp4

    s = _new(tmp_path)
    s.append_episode(make_episode(8), task="PickCube-v1")
    out = export_episode_mp4(s, 0, tmp_path / "ep.mp4", scale=1)
    cap = cv2.VideoCapture(str(out))
    n, w, h = (int(cap.get(p)) for p in (cv2.CAP_PROP_FRAME_COUNT, cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT))
    assert (n, w, h) == (8, 32, 16)
    with pytest.raises(IndexError, match="1 episodes"):
        export_episode_mp4(s, 3, tmp_path / "x.mp4")
