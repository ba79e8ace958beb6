"""Import of local LeRobot datasets (v2.1 and v3.0 layouts written by the tests themselves)."""

from __future__ import annotations

import json
import shutil
import subprocess

import numpy as np
import pytest
import torch

from fvla_rl import keys
from fvla_rl.data.lerobot import LeRobotFormatError, ffmpeg_exe, import_lerobot, main, task_name
from fvla_rl.data.store import EpisodeStore
from tests.data.lerobot_fixtures import BASE, TASKS, WRIST, colour, make_frames, write_mp4, write_v21, write_v30

R = 32
MAE_MAX = 8.0  # mp4v at this size codes solid colours within ~3 grey levels; neighbour frames differ by ~20


def _import(root, store, **kw):
    kw.setdefault("resolution", R)
    kw.setdefault("progress", False)
    return import_lerobot(root, store, **kw)


def _view(td, v):
    return td[keys.PIXELS][:, v].permute(0, 2, 3, 1).numpy().astype(np.float64)  # [L, R, R, 3]


def _expected(ep, cam, length):
    """The central square of the written frames is a solid colour: [L, R, R, 3]."""
    return np.stack([np.broadcast_to(np.array(colour(ep, cam, i), np.float64), (R, R, 3)) for i in range(length)])


def _check_pixels(td, ep, view, cam):
    got, exp = _view(td, view), _expected(ep, cam, td.batch_size[0])
    mae = np.abs(got - exp).mean(axis=(1, 2, 3))
    assert mae.max() < MAE_MAX, (ep, view, mae)
    if len(exp) > 1:  # frame-aligned: each frame is far closer to its own colour than to the next one's
        shifted = np.abs(got[:-1] - exp[1:]).mean(axis=(1, 2, 3))
        assert (shifted > 2 * mae[:-1]).all()


def _check_store(store, written, cams=(0, 1)):
    assert len(store) == len(written.lengths)
    assert [e.length for e in store.meta.episodes] == written.lengths
    assert store.meta.resolution == R and store.meta.control_freq == 10
    for i, rec in enumerate(store.meta.episodes):
        td = store.episode(i)
        assert td[keys.PIXELS].shape == (rec.length, 2, 3, R, R) and td[keys.PIXELS].dtype == torch.uint8
        np.testing.assert_array_equal(td[keys.ACTION].numpy(), written.action[i])
        np.testing.assert_array_equal(td[keys.PROPRIO].numpy(), written.state[i])
        assert store.meta.instructions[rec.task] == written.task_of[i]
        assert rec.seed == i and rec.source == f"lerobot:{written.root.name}" and rec.success
        done = td[keys.NEXT, keys.DONE].squeeze(-1)
        assert done[-1] and not done[:-1].any()
        assert td[keys.NEXT, keys.TERMINATED].squeeze(-1)[-1] and not td[keys.NEXT, keys.TRUNCATED].any()
        assert td[keys.NEXT, keys.REWARD].sum() == 1.0
        for view, cam in enumerate(cams):
            _check_pixels(td, i, view, cam)


@pytest.fixture(scope="module")
def v21(tmp_path_factory):
    return write_v21(tmp_path_factory.mktemp("ds") / "libero_v21")


@pytest.fixture(scope="module")
def v30(tmp_path_factory):
    return write_v30(tmp_path_factory.mktemp("ds") / "libero_v30")


def test_import_v21(v21, tmp_path):
    store = _import(v21.root, tmp_path / "store")
    _check_store(store, v21)
    assert sorted(store.meta.instructions.values()) == sorted(TASKS)
    assert store.meta.provenance["lerobot"]["views"] == [BASE, WRIST]
    _check_store(EpisodeStore.open(tmp_path / "store"), v21)  # committed to disk


def test_import_v30_concatenated_files(v30, tmp_path):
    store = _import(v30.root, tmp_path / "store")
    _check_store(store, v30)
    assert store.meta.provenance["lerobot"]["codebase_version"] == "v3.0"


def test_wrist_camera_is_view_1_whatever_the_feature_order(tmp_path):
    written = write_v21(tmp_path / "ds", lengths=(6,), cams=(WRIST, BASE))  # wrist listed first: cam index 0
    store = _import(written.root, tmp_path / "store")
    td = store.episode(0)
    _check_pixels(td, 0, view=1, cam=0)  # the wrist camera (written as cam 0) lands in view 1
    _check_pixels(td, 0, view=0, cam=1)


def test_views_override_and_short_names(v30, tmp_path):
    store = _import(v30.root, tmp_path / "store", views=("wrist_image", BASE), max_episodes=2)
    assert len(store) == 2
    for i in range(2):
        _check_pixels(store.episode(i), i, view=0, cam=1)
        _check_pixels(store.episode(i), i, view=1, cam=0)


def test_no_wrist_name_takes_feature_order_with_warning(tmp_path):
    written = write_v21(tmp_path / "ds", lengths=(5,), cams=("observation.images.top", "observation.images.side"))
    with pytest.warns(UserWarning, match="no camera key contains"):
        store = _import(written.root, tmp_path / "store")
    _check_pixels(store.episode(0), 0, view=0, cam=0)
    _check_pixels(store.episode(0), 0, view=1, cam=1)


def test_single_camera_is_duplicated_v30(tmp_path):
    written = write_v30(tmp_path / "ds", lengths=(8, 9), cams=(BASE,), tasks_index_name=None)
    store = _import(written.root, tmp_path / "store")
    _check_store(store, written, cams=(0, 0))
    td = store.episode(1)
    assert (td[keys.PIXELS][:, 0] == td[keys.PIXELS][:, 1]).all()


def test_image_features_in_parquet_single_camera(tmp_path):
    written = write_v21(tmp_path / "ds", lengths=(7, 5), cams=(BASE,), image=True)
    store = _import(written.root, tmp_path / "store")
    _check_store(store, written, cams=(0, 0))
    assert np.abs(_view(store.episode(0), 0) - _expected(0, 0, 7)).max() == 0  # PNG is lossless


def test_resume_skips_imported_episodes(v21, tmp_path):
    path = tmp_path / "store"
    assert len(_import(v21.root, path, max_episodes=1)) == 1
    store = _import(v21.root, path)
    assert len(store) == 3
    _check_store(store, v21)
    again = _import(v21.root, path)
    assert len(again) == 3 and again.num_frames == sum(v21.lengths)
    assert sorted(e.seed for e in again.meta.episodes) == [0, 1, 2]


def test_task_names():
    assert task_name("pick up the red cube") == "pick_up_the_red_cube"
    long_a, long_b = TASKS[1], TASKS[1] + " twice"
    assert len(task_name(long_a)) <= 48 and task_name(long_a) != task_name(long_b)


# ------------------------------------------------------------------------------------------ errors
def _copy(src, tmp_path):
    dst = tmp_path / src.name
    shutil.copytree(src, dst)
    return dst


def test_error_no_info_json(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(LeRobotFormatError, match="no meta/info.json"):
        _import(tmp_path / "empty", tmp_path / "store")


def test_error_unsupported_version(v21, tmp_path):
    root = _copy(v21.root, tmp_path)
    info = json.loads((root / "meta/info.json").read_text())
    info["codebase_version"] = "v1.6"
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(LeRobotFormatError, match=r"'v1.6'.*supported: v2.0, v2.1, v3.0"):
        _import(root, tmp_path / "store")


@pytest.mark.parametrize("which", ["v21", "v30"])
def test_error_missing_parquet(which, v21, v30, tmp_path):
    root = _copy({"v21": v21, "v30": v30}[which].root, tmp_path)
    victim = next(iter(sorted((root / "data").rglob("*.parquet"))))
    victim.unlink()
    with pytest.raises(LeRobotFormatError, match=f"missing parquet file .*{victim.name}"):
        _import(root, tmp_path / "store")


@pytest.mark.parametrize("which", ["v21", "v30"])
def test_error_missing_video(which, v21, v30, tmp_path):
    root = _copy({"v21": v21, "v30": v30}[which].root, tmp_path)
    victim = sorted((root / "videos").rglob("*.mp4"))[-1]
    victim.unlink()
    with pytest.raises(LeRobotFormatError, match=f"missing video file .*{victim.parent.name}/{victim.name}"):
        _import(root, tmp_path / "store")


def test_error_unknown_view_lists_available(v21, tmp_path):
    with pytest.raises(LeRobotFormatError, match=rf"'observation.images.top'.*available.*{BASE}.*{WRIST}"):
        _import(v21.root, tmp_path / "store", views=("observation.images.top", WRIST))


def test_error_frame_count_mismatch_v21(tmp_path):
    written = write_v21(tmp_path / "ds", lengths=(6, 9))
    write_mp4(written.root / f"videos/chunk-000/{WRIST}/episode_000001.mp4", make_frames(1, 1, 7, 48, 64), 10)
    with pytest.raises(LeRobotFormatError, match=r"frame count mismatch .*has 7 frames .*has 9 rows"):
        _import(written.root, tmp_path / "store")


def test_error_frame_count_mismatch_v30(v30, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = _copy(v30.root, tmp_path)
    meta = root / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(meta)
    col = f"videos/{BASE}/to_timestamp"
    ts = table.column(col).to_pylist()
    ts[0] -= 0.3  # 3 frames short at 10 fps
    table = table.set_column(table.column_names.index(col), col, pa.array(ts))
    pq.write_table(table, meta)
    with pytest.raises(
        LeRobotFormatError,
        match=rf"frame count mismatch .*spans {v30.lengths[0] - 3} frames .*"
        rf"has {v30.lengths[0]} rows",
    ):
        _import(root, tmp_path / "store")


def test_cli(v30, tmp_path, capsys):
    assert (
        main(
            [
                str(v30.root),
                str(tmp_path / "store"),
                "--resolution",
                str(R),
                "--max-episodes",
                "2",
                "--views",
                BASE,
                WRIST,
                "--no-progress",
            ]
        )
        == 0
    )
    assert "2 episodes" in capsys.readouterr().out
    assert len(EpisodeStore.open(tmp_path / "store")) == 2
    assert main([str(tmp_path / "nowhere"), str(tmp_path / "store2"), "--no-progress"]) == 2
    assert "not a LeRobot dataset" in capsys.readouterr().err


def _av1_encoder() -> str | None:
    exe = ffmpeg_exe()
    if exe is None:
        return None
    encoders = subprocess.run([exe, "-hide_banner", "-encoders"], capture_output=True, text=True).stdout
    return next((e for e in ("libsvtav1", "libaom-av1") if e in encoders), None)


def _reencode_av1(written):
    """Re-encode every video of a written dataset to AV1 and say so in info.json (as LeRobot writes them)."""
    enc = _av1_encoder()
    for mp4 in sorted((written.root / "videos").rglob("*.mp4")):
        tmp = mp4.with_name("av1.mp4")
        subprocess.run(
            [
                ffmpeg_exe(),
                "-hide_banner",
                "-loglevel",
                "error",
                "-y",
                "-i",
                str(mp4),
                "-c:v",
                enc,
                "-crf",
                "20",
                "-pix_fmt",
                "yuv420p",
                str(tmp),
            ],
            check=True,
            capture_output=True,
        )
        tmp.replace(mp4)
    info_path = written.root / "meta/info.json"
    info = json.loads(info_path.read_text())
    for k in (BASE, WRIST):
        info["features"][k]["info"]["video.codec"] = "av1"
    info_path.write_text(json.dumps(info))
    return written


needs_av1 = pytest.mark.skipif(
    _av1_encoder() is None, reason="needs an ffmpeg with an AV1 encoder (pip imageio-ffmpeg)"
)


@needs_av1
def test_av1_videos_decode_through_ffmpeg(tmp_path):
    """OpenCV 4.11's bundled FFmpeg opens AV1 mp4s but decodes no frame; the importer falls back to ffmpeg."""
    written = _reencode_av1(write_v30(tmp_path / "ds", lengths=(6, 8, 7)))
    store = _import(written.root, tmp_path / "store")
    _check_store(store, written)


@needs_av1
def test_corrupted_av1_video_is_fatal_and_names_file_and_frames(tmp_path):
    """Zeroed bytes inside an AV1 stream: libdav1d reports errors but ffmpeg exits 0. The episode must not
    be imported; the error names the file and where decoding stopped; the episodes before stay committed."""
    written = _reencode_av1(write_v30(tmp_path / "ds", lengths=(20, 25, 20)))
    victim = written.root / "videos" / WRIST / "chunk-000" / "file-001.mp4"  # episodes 1 and 2 of the wrist camera
    data = bytearray(victim.read_bytes())
    mdat, moov = data.find(b"mdat"), data.find(b"moov")
    mid = (mdat + moov) // 2
    data[mid : mid + 300] = bytes(300)
    victim.write_bytes(bytes(data))
    with pytest.raises(
        LeRobotFormatError,
        match=rf"{victim} is damaged .*ffmpeg stopped at frame \d+ while "
        r"decoding frames 0\.\.24",
    ):
        _import(written.root, tmp_path / "store")
    store = EpisodeStore.open(tmp_path / "store")
    assert [e.seed for e in store.meta.episodes] == [0]


def test_full_store_hint_names_the_imports_own_option(v21, tmp_path, capsys):
    assert (
        main([str(v21.root), str(tmp_path / "store"), "--resolution", str(R), "--max-frames", "10", "--no-progress"])
        == 2
    )
    err = capsys.readouterr().err
    assert "is full" in err and "fixed when a store is created" in err and "--max-frames N" in err
    assert "store_max_frames" not in err


def test_next_success_and_reward_columns_are_used(v21, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = _copy(v21.root, tmp_path)
    path = root / "data/chunk-000/episode_000000.parquet"
    table = pq.read_table(path)
    L = table.num_rows
    table = table.append_column("next.success", pa.array([False] * L)).append_column(
        "next.reward", pa.array(np.linspace(0, 0.5, L, dtype=np.float32))
    )
    pq.write_table(table, path)
    store = _import(root, tmp_path / "store", max_episodes=2)
    failed, demo = store.episode(0), store.episode(1)
    assert not store.meta.episodes[0].success and store.meta.episodes[1].success
    assert not failed[keys.NEXT, keys.TERMINATED].any() and failed[keys.NEXT, keys.TRUNCATED].squeeze(-1)[-1]
    np.testing.assert_allclose(failed[keys.NEXT, keys.REWARD].squeeze(-1).numpy(), np.linspace(0, 0.5, L), atol=1e-6)
    assert demo[keys.NEXT, keys.TERMINATED].squeeze(-1)[-1]
