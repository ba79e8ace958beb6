import json

import pytest
import torch

from fvla_rl import keys
from fvla_rl.data.store import EpisodeStore, StoreError, StoreMeta


def _new(tmp_path, **kw):
    return EpisodeStore.create(
        tmp_path / "store",
        StoreMeta(resolution=16, control_mode="pd_ee_delta_pose", max_frames=kw.pop("max_frames", 500)),
        **kw,
    )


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


def test_render_settings_round_trip_and_a_store_written_before_them_still_opens(tmp_path, make_episode):
    from fvla_rl.data.store import format_summary

    with _new(tmp_path) as s:
        s.meta.render = {"lite_wrist_camera": True, "render_backend": "sapien_cpu"}
        s.append_episode(make_episode(5), task="PickCube-v1", seed=0)
    r = EpisodeStore.open(tmp_path / "store")
    assert r.meta.render == {"lite_wrist_camera": True, "render_backend": "sapien_cpu"}
    assert "render: sapien_cpu, lite wrist camera on" in format_summary(r.summary())
    meta_file = tmp_path / "store" / "meta.json"
    old = json.loads(meta_file.read_text())
    del old["render"]  # what stores collected before render settings were recorded hold
    meta_file.write_text(json.dumps(old))
    r = EpisodeStore.open(tmp_path / "store")
    assert r.meta.render is None and len(r) == 1
    assert "render: not recorded" in format_summary(r.summary())


def test_appendable_after_reopen(tmp_path, make_episode):
    with _new(tmp_path) as s:
        s.append_episode(make_episode(10), task="PickCube-v1", seed=0)
    w = EpisodeStore.open(tmp_path / "store", writable=True)
    w.append_episode(make_episode(7), task="PickCube-v1", seed=1)
    r = EpisodeStore.open(tmp_path / "store")
    assert [e.length for e in r.meta.episodes] == [10, 7]
    assert r.seeds_done() == {("PickCube-v1", 0), ("PickCube-v1", 1)}


def test_uncommitted_rows_are_invisible_and_overwritten(tmp_path, make_episode, monkeypatch):
    """Rows written before a crash at the commit (meta.json not rewritten) do not exist for readers."""
    s = _new(tmp_path)
    s.append_episode(make_episode(10), task="PickCube-v1", seed=0)

    def crash():
        raise KeyboardInterrupt

    monkeypatch.setattr(s, "_commit", crash)
    with pytest.raises(KeyboardInterrupt):
        s.append_episode(make_episode(5, seed=9), task="PickCube-v1", seed=5)
    assert s.num_frames == 10 and len(s) == 1  # the writer object is rolled back too
    s.close()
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
    with pytest.raises(StoreError, match="damaged: the directory frames/ is missing"):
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
    with pytest.raises(StoreError, match="resolution=16 but 64"):
        EpisodeStore.create(
            tmp_path / "store", StoreMeta(resolution=64, control_mode="pd_ee_delta_pose"), exist_ok=True
        )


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


# ------------------------------------------------------------------ integrity (faults a store must survive)
def _filled(tmp_path, make_episode, lengths=(30, 12, 25)):
    """A committed store of synthetic episodes (writer closed) and the episodes written."""
    eps = [make_episode(n, seed=i) for i, n in enumerate(lengths)]
    with _new(tmp_path) as s:
        for i, ep in enumerate(eps):
            s.append_episode(ep, task="PickCube-v1", seed=i)
    return tmp_path / "store", eps


def test_commit_writes_meta_json_only_and_damaged_storage_metadata_does_not_matter(tmp_path, make_episode):
    """The frame layout comes from meta.json: 0-byte TorchRL metadata files (a crash inside the old in-place
    ``dumps()``) no longer stop a store from opening, and a commit writes no such file."""
    path, eps = _filled(tmp_path, make_episode)
    assert not list((path / "frames").rglob("*.json"))
    for name in ("meta.json", "storage_metadata.json", "next/meta.json"):  # what the old layout had
        (path / "frames" / name).parent.mkdir(parents=True, exist_ok=True)
        (path / "frames" / name).write_bytes(b"")
    r = EpisodeStore.open(path)
    assert len(r) == 3 and torch.equal(r.episode(2)[keys.PIXELS], eps[2][keys.PIXELS])


def test_column_is_the_committed_rows_and_a_reader_cannot_write_the_file(tmp_path, make_episode):
    path, eps = _filled(tmp_path, make_episode)
    r = EpisodeStore.open(path)
    act = r.column(keys.ACTION)
    assert act.shape == (67, 7) and type(act) is torch.Tensor
    assert torch.equal(act, torch.cat([e[keys.ACTION] for e in eps]))
    assert torch.equal(r.column((keys.NEXT, keys.DONE)), torch.cat([e[keys.NEXT, keys.DONE] for e in eps]))
    act.zero_()  # a reader's mapping is private: nothing reaches the file
    assert torch.equal(EpisodeStore.open(path).column(keys.ACTION)[:30], eps[0][keys.ACTION])
    with pytest.raises(StoreError, match="no column 'nope'.*action"):
        r.column("nope")


def test_truncated_frame_file_is_refused_and_a_reader_does_not_grow_it(tmp_path, make_episode):
    path, _ = _filled(tmp_path, make_episode)
    pix = path / "frames" / "pixels.memmap"
    row = 2 * 3 * 16 * 16
    with open(pix, "r+b") as f:
        f.truncate(20 * row)
    for writable in (False, True):
        with pytest.raises(StoreError, match=r"pixels.memmap holds 20 whole rows but meta.json commits 67"):
            EpisodeStore.open(path, writable=writable)
    assert pix.stat().st_size == 20 * row


def test_deleted_frame_file_is_refused_and_not_recreated(tmp_path, make_episode):
    path, _ = _filled(tmp_path, make_episode)
    (path / "frames" / "action.memmap").unlink()
    with pytest.raises(StoreError, match=r"action.memmap is missing"):
        EpisodeStore.open(path)
    with pytest.raises(StoreError, match=r"action.memmap is missing"):  # what `fvla collect` into it does
        EpisodeStore.create(path, StoreMeta(resolution=16, control_mode="pd_ee_delta_pose"), exist_ok=True)
    assert not (path / "frames" / "action.memmap").exists()


def test_meta_that_disagrees_with_the_frames_is_refused(tmp_path, make_episode):
    path, _ = _filled(tmp_path, make_episode)
    meta = json.loads((path / "meta.json").read_text())
    meta["episodes"][-1]["length"] += 100
    meta["num_frames"] += 100
    (path / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(
        StoreError,
        match=r"row 67 should be step 25 of episode 2, the frames hold step 0 of "
        r"episode 0 \(100 of 167 committed rows disagree\)",
    ):
        EpisodeStore.open(path)


def test_episode_steps_must_be_whole(tmp_path, make_episode):
    ep = make_episode(5)
    ep[keys.STEP] = torch.arange(3, 8)
    with _new(tmp_path) as s, pytest.raises(StoreError, match="must count 0..4"):
        s.append_episode(ep, task="PickCube-v1")


def test_second_writer_is_refused_with_the_holders_pid_and_readers_need_no_lock(tmp_path, make_episode):
    import subprocess
    import sys

    path, _ = _filled(tmp_path, make_episode)
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from fvla_rl.data.store import EpisodeStore; "
            f"s = EpisodeStore.open({str(path)!r}, writable=True); print('locked', flush=True); time.sleep(60)",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(StoreError, match=rf"being written by process {holder.pid} "):
            EpisodeStore.open(path, writable=True)
        assert len(EpisodeStore.open(path)) == 3
    finally:
        holder.kill()
        holder.wait()
    EpisodeStore.open(path, writable=True).close()  # the kernel released the dead holder's lock


def test_writer_lock_is_released_by_close(tmp_path, make_episode):
    s = _new(tmp_path)
    with pytest.raises(StoreError, match=rf"process {__import__('os').getpid()}"):
        EpisodeStore.open(tmp_path / "store", writable=True)
    s.close()
    assert not s.writable
    EpisodeStore.open(tmp_path / "store", writable=True).close()


_FILL_UNTIL_FULL = """
import sys
from tests.conftest import synthetic_episode
from fvla_rl.data.store import EpisodeStore, StoreError, StoreMeta
s = EpisodeStore.create(sys.argv[1], StoreMeta(resolution=32, control_mode="m", max_frames=10_000))
try:
    for i in range(100):
        s.append_episode(synthetic_episode(100, resolution=32, seed=i), task="t", seed=i)
except StoreError as exc:
    print("ERROR", exc)
print("EPISODES", len(s))
"""


def test_full_disk_is_an_error_and_committed_episodes_stay_intact(small_fs, tmp_path, make_episode):
    """On a 4 MB filesystem (one episode = 0.6 MB): the append that does not fit stops with a message,
    not SIGBUS, and the store reopens with its episodes."""
    import subprocess
    import sys

    mnt = small_fs(4096)
    res = subprocess.run(
        [sys.executable, "-c", _FILL_UNTIL_FULL, str(mnt / "s")], capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 0, res.stderr[-2000:]
    assert f"disk full: 0.6 MB needed at {mnt / 's' / 'frames'}, " in res.stdout and " MB free" in res.stdout
    n = int(res.stdout.split("EPISODES")[1])
    assert 3 <= n <= 6
    r = EpisodeStore.open(mnt / "s")
    assert len(r) == n and r.num_frames == 100 * n
    assert torch.equal(r.episode(n - 1)[keys.PIXELS], make_episode(100, resolution=32, seed=n - 1)[keys.PIXELS])


def test_read_only_store_is_refused_at_writer_open_and_still_readable(small_fs, make_episode):
    from tests.data.conftest import remount_read_only

    mnt = small_fs(2048)
    ep = make_episode(10)
    with EpisodeStore.create(mnt / "s", StoreMeta(resolution=16, control_mode="m", max_frames=100)) as s:
        s.append_episode(ep, task="t")
    del s  # its writable mappings would keep the mount busy
    remount_read_only(mnt)
    with pytest.raises(StoreError, match=r"cannot be written \(Read-only file system\)"):
        EpisodeStore.open(mnt / "s", writable=True)
    with pytest.raises(StoreError, match=r"cannot be written \(Read-only file system\)"):
        EpisodeStore.create(mnt / "s", StoreMeta(resolution=16, control_mode="m"), exist_ok=True)
    assert torch.equal(EpisodeStore.open(mnt / "s").episode(0)[keys.PIXELS], ep[keys.PIXELS])


def test_invalid_settings_create_nothing(tmp_path):
    with pytest.raises(StoreError, match="resolution must be a positive"):
        EpisodeStore.create(tmp_path / "s", StoreMeta(resolution=0, control_mode="m"))
    assert not (tmp_path / "s").exists()


def test_a_store_path_that_is_a_file_is_refused(tmp_path):
    (tmp_path / "f").write_text("x")
    for call in (
        lambda: EpisodeStore.open(tmp_path / "f"),
        lambda: EpisodeStore.create(tmp_path / "f", StoreMeta(resolution=8, control_mode="m")),
    ):
        with pytest.raises(StoreError, match="is a file, not a store directory"):
            call()


def test_an_empty_store_takes_the_settings_of_the_next_command(tmp_path, make_episode):
    EpisodeStore.create(tmp_path / "s", StoreMeta(resolution=64, control_mode="m")).close()
    with EpisodeStore.create(tmp_path / "s", StoreMeta(resolution=16, control_mode="m"), exist_ok=True) as s:
        s.append_episode(make_episode(4), task="t")
    assert EpisodeStore.open(tmp_path / "s").meta.resolution == 16


_WRITE_FOREVER = """
import sys
from tests.conftest import synthetic_episode
from fvla_rl.data.store import EpisodeStore, StoreMeta
s = EpisodeStore.create(sys.argv[1], StoreMeta(resolution=32, control_mode="m", max_frames=200_000), exist_ok=True)
i = len(s)
while True:
    s.append_episode(synthetic_episode(5 + i % 40, resolution=32, seed=i), task=f"t{i % 3}", seed=i)
    i += 1
"""


@pytest.mark.slow
def test_kill_9_of_a_writer_at_random_moments_always_leaves_an_openable_store(tmp_path, make_episode):
    import random
    import subprocess
    import sys
    import time

    path, rng = tmp_path / "s", random.Random(0)
    for _ in range(20):  # the reproduction: 20 rounds, 2 stores would not open
        proc = subprocess.Popen([sys.executable, "-c", _WRITE_FOREVER, str(path)], stderr=subprocess.PIPE)
        t0 = time.time()
        while not (path / "meta.json").exists() and time.time() - t0 < 60:
            time.sleep(0.05)
        time.sleep(rng.uniform(0.0, 1.0))
        proc.kill()
        proc.wait()
        r = EpisodeStore.open(path)
        for i, rec in enumerate(r.meta.episodes):
            assert rec.seed == i
        if len(r):
            last = r.meta.episodes[-1]
            assert torch.equal(
                r.episode(len(r) - 1)[keys.PIXELS],
                make_episode(last.length, resolution=32, seed=last.seed)[keys.PIXELS],
            )
    assert len(EpisodeStore.open(path)) > 0


def test_the_digest_fingerprints_the_content_whatever_order_the_episodes_were_committed_in(tmp_path, make_episode):
    import hashlib

    eps = [(make_episode(30, seed=1), "PickCube-v1", 0), (make_episode(12, seed=2), "PushCube-v1", 0)]
    eps.append((make_episode(9, seed=3), "PickCube-v1", 1))

    def store(name, order, pixel_bump=False):
        s = EpisodeStore.create(tmp_path / name, StoreMeta(resolution=16, control_mode="pd_ee_delta_pose"))
        for i in order:
            ep, task, seed = eps[i]
            if pixel_bump and i == 2:
                ep = ep.clone()
                ep[keys.PIXELS][3, 0, 0, 5, 5] ^= 1  # one bit of one pixel of one frame
            s.append_episode(ep, task=task, seed=seed, source="test")
        s.commit()
        return EpisodeStore.open(tmp_path / name)

    a, b, c = store("a", [0, 1, 2]), store("b", [2, 1, 0]), store("c", [0, 1, 2], pixel_bump=True)
    assert a.column(keys.EPISODE).tolist() != b.column(keys.EPISODE).tolist()  # other ids, other rows
    assert a.digest() == b.digest()
    changed = {k for k in a.digest() if a.digest()[k] != c.digest()[k]}
    assert changed == {"pixels", "all"}
    # a second route to one column's fingerprint: the episodes' pixel bytes in (task, seed) order
    want = hashlib.sha256(b"".join(eps[i][0][keys.PIXELS].numpy().tobytes() for i in (0, 2, 1))).hexdigest()[:16]
    assert a.digest()["pixels"] == want
