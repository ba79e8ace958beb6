"""Writers of tiny LeRobot datasets (v2.1 and v3.0 layouts) for the importer's tests.

Frames are solid colours (distinct per episode, camera and frame, so a misaligned or swapped frame
is obvious after lossy mp4 coding) with bands of another colour at the left and right edges (which
a center-crop must remove).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

BASE = "observation.images.image"
WRIST = "observation.images.wrist_image"
TASKS = ("pick up the red cube", "put both the alphabet soup and the tomato sauce in the basket and then close the lid")
STATE_DIM, ACTION_DIM = 8, 7
BAND = (255, 0, 255)


@dataclass
class Written:
    """What a fixture wrote, to compare the import against."""

    root: Path
    lengths: list[int]
    task_of: list[str]
    state: dict[int, np.ndarray] = field(default_factory=dict)
    action: dict[int, np.ndarray] = field(default_factory=dict)
    frames: dict[tuple[int, str], np.ndarray] = field(default_factory=dict)  # RGB [L, H, W, 3]


def colour(ep: int, cam: int, i: int) -> tuple[int, int, int]:
    r = (40 + 23 * i + 60 * ep) % 200 + 30
    g = 200 if cam == 0 else 40
    b = (90 + 37 * i + 50 * cam) % 180 + 40
    return r, g, b


def make_frames(ep: int, cam: int, length: int, h: int, w: int) -> np.ndarray:
    out = np.empty((length, h, w, 3), np.uint8)
    for i in range(length):
        out[i] = colour(ep, cam, i)
        if w > h:  # bands outside the central square
            m = (w - h) // 2
            out[i, :, :m] = BAND
            out[i, :, w - m :] = BAND
    return out


def write_mp4(path: Path, frames_rgb: np.ndarray, fps: float) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames_rgb.shape[1:3]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    assert vw.isOpened(), f"cannot write {path}"
    for f in frames_rgb:
        vw.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    vw.release()


def _png_cell(frame_rgb: np.ndarray) -> dict:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(frame_rgb, cv2.COLOR_RGB2BGR))
    assert ok
    return {"bytes": buf.tobytes(), "path": None}


def _features(cams: list[str], h: int, w: int, fps: float, image: bool, v3: bool) -> dict:
    feats: dict = {}
    for k in cams:
        ft = {"dtype": "image" if image else "video", "shape": [h, w, 3], "names": ["height", "width", "channels"]}
        if not image:
            ft["info"] = {
                "video.fps": float(fps),
                "video.height": h,
                "video.width": w,
                "video.channels": 3,
                "video.codec": "mp4v",
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "has_audio": False,
            }
        feats[k] = ft
    feats["observation.state"] = {
        "dtype": "float32",
        "shape": [STATE_DIM],
        "names": [f"s{i}" for i in range(STATE_DIM)],
    }
    feats["action"] = {"dtype": "float32", "shape": [ACTION_DIM], "names": [f"a{i}" for i in range(ACTION_DIM)]}
    for k in ("timestamp",):
        feats[k] = {"dtype": "float32", "shape": [1], "names": None}
    for k in ("frame_index", "episode_index", "index", "task_index"):
        feats[k] = {"dtype": "int64", "shape": [1], "names": None}
    if v3:
        for k, ft in feats.items():
            if ft["dtype"] != "video":
                ft["fps"] = int(fps)
    return feats


def _frame_table(w: Written, ep: int, first_index: int, fps: float, task_index: int, image_cams: list[str]):
    L = w.lengths[ep]
    rng = np.random.default_rng(ep)
    w.state[ep] = rng.standard_normal((L, STATE_DIM)).astype(np.float32)
    w.action[ep] = rng.uniform(-1, 1, (L, ACTION_DIM)).astype(np.float32)
    cols = {
        "observation.state": pa.array(list(w.state[ep]), type=pa.list_(pa.float32())),
        "action": pa.array(list(w.action[ep]), type=pa.list_(pa.float32(), ACTION_DIM)),
        "timestamp": pa.array(np.arange(L, dtype=np.float32) / fps),
        "frame_index": pa.array(np.arange(L, dtype=np.int64)),
        "episode_index": pa.array(np.full(L, ep, np.int64)),
        "index": pa.array(np.arange(first_index, first_index + L, dtype=np.int64)),
        "task_index": pa.array(np.full(L, task_index, np.int64)),
    }
    img_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    for k in image_cams:
        cols[k] = pa.array([_png_cell(f) for f in w.frames[ep, k]], type=img_type)
    return pa.table(cols)


def _write_info(root: Path, info: dict) -> None:
    (root / "meta").mkdir(parents=True, exist_ok=True)
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))


def write_v21(
    root: Path,
    lengths=(12, 15, 10),
    cams=(BASE, WRIST),
    h: int = 48,
    w: int = 64,
    fps: float = 10,
    image: bool = False,
) -> Written:
    """A v2.1 dataset: one parquet per episode, one mp4 per camera per episode."""
    cams = list(cams)
    out = Written(root, list(lengths), [TASKS[e % 2] for e in range(len(lengths))])
    for ep, L in enumerate(lengths):
        for c, k in enumerate(cams):
            out.frames[ep, k] = make_frames(ep, c, L, h, w)
    index = 0
    for ep, L in enumerate(lengths):
        table = _frame_table(out, ep, index, fps, ep % 2, cams if image else [])
        index += L
        path = root / f"data/chunk-000/episode_{ep:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        if not image:
            for k in cams:
                write_mp4(root / f"videos/chunk-000/{k}/episode_{ep:06d}.mp4", out.frames[ep, k], fps)
    _write_info(
        root,
        {
            "codebase_version": "v2.1",
            "robot_type": "panda",
            "total_episodes": len(lengths),
            "total_frames": int(sum(lengths)),
            "total_tasks": 2,
            "total_videos": 0 if image else len(lengths) * len(cams),
            "total_chunks": 1,
            "chunks_size": 1000,
            "fps": fps,
            "splits": {"train": f"0:{len(lengths)}"},
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": None
            if image
            else "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
            "features": _features(cams, h, w, fps, image, v3=False),
        },
    )
    with open(root / "meta/episodes.jsonl", "w") as f:
        for ep, L in enumerate(lengths):
            f.write(json.dumps({"episode_index": ep, "tasks": [out.task_of[ep]], "length": L}) + "\n")
    with open(root / "meta/tasks.jsonl", "w") as f:
        for i, t in enumerate(TASKS):
            f.write(json.dumps({"task_index": i, "task": t}) + "\n")
    return out


def _tasks_parquet(path: Path, index_name: str | None) -> None:
    """As pandas writes ``DataFrame({"task_index": ...}, index=tasks)``: the index becomes a column."""
    col = index_name or "__index_level_0__"
    pandas_meta = {
        "index_columns": [col],
        "column_indexes": [],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {"name": index_name, "field_name": col, "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    table = pa.table({"task_index": pa.array(range(len(TASKS)), pa.int64()), col: pa.array(list(TASKS))})
    table = table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def write_v30(
    root: Path,
    lengths=(12, 15, 10),
    cams=(BASE, WRIST),
    h: int = 48,
    w: int = 64,
    fps: float = 10,
    tasks_index_name: str | None = "task",
) -> Written:
    """A v3.0 dataset. Data: the last episode in data file-001, the others in file-000. Videos: the
    first camera has all episodes in one file; the others have episode 0 in file-000 and the rest in
    file-001 (so episodes start mid-file at different offsets per camera)."""
    cams = list(cams)
    n = len(lengths)
    out = Written(root, list(lengths), [TASKS[e % 2] for e in range(n)])
    for ep, L in enumerate(lengths):
        for c, k in enumerate(cams):
            out.frames[ep, k] = make_frames(ep, c, L, h, w)
    data_file = [0 if ep < n - 1 or n == 1 else 1 for ep in range(n)]
    video_file = {k: [0 if c == 0 or ep == 0 else 1 for ep in range(n)] for c, k in enumerate(cams)}

    ep_rows = []
    index = 0
    tables: dict[int, list] = {}
    for ep, L in enumerate(lengths):
        tables.setdefault(data_file[ep], []).append(_frame_table(out, ep, index, fps, ep % 2, []))
        row = {
            "episode_index": ep,
            "tasks": [out.task_of[ep]],
            "length": L,
            "data/chunk_index": 0,
            "data/file_index": data_file[ep],
            "dataset_from_index": index,
            "dataset_to_index": index + L,
        }
        index += L
        ep_rows.append(row)
    for fi, ts in tables.items():
        path = root / f"data/chunk-000/file-{fi:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.concat_tables(ts), path)
    for k in cams:
        for fi in sorted(set(video_file[k])):
            eps = [ep for ep in range(n) if video_file[k][ep] == fi]
            t = 0.0
            for ep in eps:
                ep_rows[ep][f"videos/{k}/chunk_index"] = 0
                ep_rows[ep][f"videos/{k}/file_index"] = fi
                ep_rows[ep][f"videos/{k}/from_timestamp"] = t
                t += lengths[ep] / fps
                ep_rows[ep][f"videos/{k}/to_timestamp"] = t
            write_mp4(
                root / f"videos/{k}/chunk-000/file-{fi:03d}.mp4", np.concatenate([out.frames[ep, k] for ep in eps]), fps
            )
    for ep, row in enumerate(ep_rows):
        row["meta/episodes/chunk_index"] = 0
        row["meta/episodes/file_index"] = 0
        row["stats/action/mean"] = out.action[ep].mean(0).astype(np.float64).tolist()
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(ep_rows), path)
    _tasks_parquet(root / "meta/tasks.parquet", tasks_index_name)
    _write_info(
        root,
        {
            "codebase_version": "v3.0",
            "robot_type": "panda",
            "total_episodes": n,
            "total_frames": int(sum(lengths)),
            "total_tasks": 2,
            "chunks_size": 1000,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": int(fps),
            "splits": {"train": f"0:{n}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "features": _features(cams, h, w, fps, image=False, v3=True),
        },
    )
    return out
