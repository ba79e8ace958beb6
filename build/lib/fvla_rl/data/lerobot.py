"""Import a local LeRobot-format dataset (v2.0/v2.1 or v3.0) into an fvla_rl episode store.

This is how LIBERO or Open X-Embodiment conversions published in the LeRobot format are brought
into fvla_rl. The dataset must already be on disk (nothing is downloaded).

Layouts read (``meta/info.json`` ``codebase_version`` decides)::

    v2.0 / v2.1   meta/info.json, meta/episodes.jsonl, meta/tasks.jsonl
                  data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet       one per episode
                  videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4
    v3.0          meta/info.json, meta/tasks.parquet, meta/episodes/chunk-XXX/file-XXX.parquet
                  data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet              many episodes
                  videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4    many episodes

(the actual templates are read from ``info.json``'s ``data_path`` / ``video_path``).

Per frame, ``observation.state`` becomes ``proprio``, ``action`` becomes ``action``, and two
camera features (``dtype`` ``"video"``: decoded from mp4 with OpenCV; ``dtype`` ``"image"``: PNG/JPEG
bytes inside the parquet) become the two views of ``pixels`` (view 0 third-person, view 1 wrist),
center-cropped to a square and resized to the store's resolution. ``next.done``/``next.reward``/
``next.success`` are used when present; otherwise a demonstration is taken as successful (reward 1
and success on its last frame) unless ``demo_success=False``.

Each imported episode is recorded with ``source=f"lerobot:{dataset_name}"`` and
``seed=episode_index`` (the LeRobot episode index); re-running the import into the same store skips
the (source, seed) pairs it already holds, so an interrupted import resumes where it stopped.

Command line::

    python -m fvla_rl.data.lerobot ROOT STORE [--views KEY0 KEY1] [--resolution R] [--max-episodes N]
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import re
import shutil
import subprocess
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from fvla_rl import keys
from fvla_rl.data.store import EpisodeStore, StoreError, StoreMeta, format_summary

SUPPORTED_VERSIONS = ("v2.0", "v2.1", "v3.0")
INFO = "meta/info.json"
STATE_KEY = "observation.state"
ACTION_KEY = "action"
IMAGE_PREFIX = "observation.images."
WRIST_WORDS = ("wrist", "hand")
# LeRobot's optional per-frame RL columns
NEXT_DONE, NEXT_REWARD, NEXT_SUCCESS = "next.done", "next.reward", "next.success"

V21_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
V30_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V30_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"

TASK_NAME_MAX = 48
AV1_CODECS = ("av1", "av01", "libaom-av1", "libsvtav1", "libdav1d")
REENCODE_HINT = (
    "re-encode the videos to H.264 first, e.g. `ffmpeg -i in.mp4 -c:v libx264 -pix_fmt yuv420p out.mp4` "
    "(a static ffmpeg ships with `pip install imageio-ffmpeg`: "
    "`python -c 'import imageio_ffmpeg; print(imageio_ffmpeg.get_ffmpeg_exe())'`), or install ffmpeg "
    "so the importer can decode them itself"
)


class LeRobotFormatError(ValueError):
    """A LeRobot dataset that is missing files, malformed, or not importable as asked."""


# ---------------------------------------------------------------------------------------- metadata
@dataclass
class _Episode:
    index: int
    length: int
    tasks: list[str]
    # v3.0 only
    data_file: tuple[int, int] | None = None
    video: dict[str, tuple[int, int, float, float]] | None = None  # key -> (chunk, file, from_ts, to_ts)


@dataclass
class _Dataset:
    root: Path
    name: str
    version: str
    info: dict
    fps: float
    tasks: dict[int, str]
    episodes: list[_Episode]

    @property
    def features(self) -> dict:
        return self.info.get("features", {})

    @property
    def camera_keys(self) -> list[str]:
        return [k for k, ft in self.features.items() if ft.get("dtype") in ("video", "image")]

    def is_video(self, key: str) -> bool:
        return self.features[key].get("dtype") == "video"

    def video_fps(self, key: str) -> float:
        vinfo = self.features[key].get("info") or self.features[key].get("video_info") or {}
        return float(vinfo.get("video.fps", self.fps))

    def video_hints(self, key: str) -> dict:
        """Codec and (width, height) of a video feature as ``info.json`` states them (may be absent)."""
        ft = self.features[key]
        vinfo = ft.get("info") or ft.get("video_info") or {}
        size = None
        if vinfo.get("video.width") and vinfo.get("video.height"):
            size = (int(vinfo["video.width"]), int(vinfo["video.height"]))
        elif len(ft.get("shape") or []) == 3:
            names = list(ft.get("names") or ["height", "width", "channels"])
            if names[:2] == ["height", "width"]:
                size = (int(ft["shape"][1]), int(ft["shape"][0]))
        return {"codec": vinfo.get("video.codec"), "size": size}

    @property
    def v3(self) -> bool:
        return self.version.startswith("v3")

    def data_path(self, ep: _Episode) -> Path:
        if self.v3:
            chunk, file = ep.data_file
            rel = self.info.get("data_path") or V30_DATA_PATH
            return self.root / rel.format(chunk_index=chunk, file_index=file)
        rel = self.info.get("data_path") or V21_DATA_PATH
        return self.root / rel.format(episode_chunk=ep.index // self.chunks_size, episode_index=ep.index)

    def video_path(self, ep: _Episode, key: str) -> Path:
        if self.v3:
            chunk, file, _, _ = ep.video[key]
            rel = self.info.get("video_path") or V30_VIDEO_PATH
            return self.root / rel.format(video_key=key, chunk_index=chunk, file_index=file)
        rel = self.info.get("video_path") or V21_VIDEO_PATH
        return self.root / rel.format(
            episode_chunk=ep.index // self.chunks_size, video_key=key, episode_index=ep.index
        )

    @property
    def chunks_size(self) -> int:
        return int(self.info.get("chunks_size") or 1000)


def _read_jsonl(path: Path) -> list[dict]:
    if not path.exists():
        raise LeRobotFormatError(f"missing metadata file {path}")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise LeRobotFormatError(f"{path}:{n} is not valid JSON ({exc})") from exc
    return rows


def _read_parquet(path: Path, columns: list[str] | None = None):
    import pyarrow.parquet as pq

    if not path.exists():
        raise LeRobotFormatError(f"missing parquet file {path}")
    try:
        return pq.read_table(path, columns=columns)
    except Exception as exc:  # noqa: BLE001 - pyarrow raises several types
        raise LeRobotFormatError(f"cannot read parquet file {path} ({type(exc).__name__}: {exc})") from exc


def _v3_tasks(root: Path) -> dict[int, str]:
    """``meta/tasks.parquet``: a ``task_index`` column, the task string as the (pandas) index or a column."""
    path = root / "meta/tasks.parquet"
    table = _read_parquet(path)
    names = table.column_names
    string_col = None
    pandas_meta = (table.schema.metadata or {}).get(b"pandas")
    if pandas_meta:
        for c in json.loads(pandas_meta).get("index_columns", []):
            if isinstance(c, str) and c in names:
                string_col = c
    if string_col is None:
        string_col = "task" if "task" in names else "__index_level_0__" if "__index_level_0__" in names else None
    if string_col is None or "task_index" not in names:
        raise LeRobotFormatError(
            f"{path} has columns {names}; expected `task_index` and the task string (`task` or the index)."
        )
    idx = table.column("task_index").to_pylist()
    txt = table.column(string_col).to_pylist()
    return {int(i): str(t) for i, t in zip(idx, txt)}


def _load_dataset(root: Path, dataset_name: str | None) -> _Dataset:
    root = Path(root).expanduser()
    info_path = root / INFO
    if not info_path.exists():
        hint = "the directory does not exist" if not root.exists() else f"found: {sorted(p.name for p in root.iterdir())[:10]}"
        raise LeRobotFormatError(
            f"{root} is not a LeRobot dataset: no {INFO} ({hint}). Point ROOT at the dataset's top directory "
            "(the one holding meta/, data/ and videos/)."
        )
    try:
        info = json.loads(info_path.read_text())
    except json.JSONDecodeError as exc:
        raise LeRobotFormatError(f"{info_path} is not valid JSON ({exc})") from exc
    version = str(info.get("codebase_version", "unknown"))
    if version not in SUPPORTED_VERSIONS:
        raise LeRobotFormatError(
            f"{info_path} has codebase_version {version!r}; supported: {', '.join(SUPPORTED_VERSIONS)}. "
            "Convert older datasets with LeRobot's conversion scripts (e.g. convert_dataset_v21_to_v30)."
        )
    if "fps" not in info:
        raise LeRobotFormatError(f"{info_path} has no `fps`")
    fps = float(info["fps"])
    name = dataset_name or root.resolve().name

    if version.startswith("v3"):
        tasks = _v3_tasks(root)
        files = sorted((root / "meta/episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise LeRobotFormatError(f"missing episode metadata: no parquet file under {root / 'meta/episodes'}")
        rows: list[dict] = []
        for f in files:
            import pyarrow.parquet as pq

            cols = [c for c in pq.read_schema(f).names if not c.startswith("stats/")]
            rows.extend(_read_parquet(f, cols).to_pylist())
        video_keys = [k for k, ft in info.get("features", {}).items() if ft.get("dtype") == "video"]
        episodes = []
        for r in rows:
            try:
                video = {
                    k: (
                        int(r[f"videos/{k}/chunk_index"]),
                        int(r[f"videos/{k}/file_index"]),
                        float(r[f"videos/{k}/from_timestamp"]),
                        float(r[f"videos/{k}/to_timestamp"]),
                    )
                    for k in video_keys
                }
                length = r.get("length")
                if length is None:
                    length = int(r["dataset_to_index"]) - int(r["dataset_from_index"])
                episodes.append(
                    _Episode(
                        index=int(r["episode_index"]),
                        length=int(length),
                        tasks=list(r.get("tasks") or []),
                        data_file=(int(r["data/chunk_index"]), int(r["data/file_index"])),
                        video=video,
                    )
                )
            except KeyError as exc:
                raise LeRobotFormatError(
                    f"episode metadata under {root / 'meta/episodes'} lacks the column {exc.args[0]!r}"
                ) from exc
    else:
        tasks = {int(r["task_index"]): str(r["task"]) for r in _read_jsonl(root / "meta/tasks.jsonl")}
        episodes = [
            _Episode(index=int(r["episode_index"]), length=int(r["length"]), tasks=list(r.get("tasks") or []))
            for r in _read_jsonl(root / "meta/episodes.jsonl")
        ]
    episodes.sort(key=lambda e: e.index)
    return _Dataset(root, name, version, info, fps, tasks, episodes)


# ------------------------------------------------------------------------------------------- views
def _resolve_views(ds: _Dataset, views: Sequence[str] | None) -> tuple[str, str]:
    cams = ds.camera_keys
    if views is not None:
        if len(views) != 2:
            raise LeRobotFormatError(f"views must name two camera keys (view 0, view 1), got {list(views)}")
        out = []
        for v in views:
            key = v if v in cams else IMAGE_PREFIX + v if IMAGE_PREFIX + v in cams else None
            if key is None:
                raise LeRobotFormatError(
                    f"view {v!r} is not a camera of the dataset at {ds.root}; available: {cams or 'none'}"
                )
            out.append(key)
        return out[0], out[1]
    if not cams:
        raise LeRobotFormatError(
            f"the dataset at {ds.root} has no image or video feature (features: {list(ds.features)})"
        )
    if len(cams) == 1:
        return cams[0], cams[0]
    wrist = next((k for k in cams if any(w in k.lower() for w in WRIST_WORDS)), None)
    if wrist is None:
        warnings.warn(
            f"no camera key contains {' or '.join(WRIST_WORDS)} among {cams}; using {cams[0]!r} as view 0 "
            f"(third-person) and {cams[1]!r} as view 1 (wrist). Pass views=(...) to choose.",
            stacklevel=3,
        )
        return cams[0], cams[1]
    base = next(k for k in cams if k != wrist)
    return base, wrist


# ------------------------------------------------------------------------------------------ frames
def to_square(frame: np.ndarray, resolution: int) -> np.ndarray:
    """``[H, W, 3]`` -> ``[R, R, 3]``: center-crop to a square, then resize (INTER_AREA when shrinking)."""
    import cv2

    h, w = frame.shape[:2]
    if h != w:
        s = min(h, w)
        y, x = (h - s) // 2, (w - s) // 2
        frame = frame[y : y + s, x : x + s]
    s = frame.shape[0]
    if s != resolution:
        interp = cv2.INTER_AREA if s > resolution else cv2.INTER_LINEAR
        frame = cv2.resize(frame, (resolution, resolution), interpolation=interp)
    return np.ascontiguousarray(frame)


@functools.lru_cache(maxsize=1)
def _ffmpeg_exe() -> str | None:
    """An ffmpeg executable: ``ffmpeg`` on PATH, else imageio-ffmpeg's static binary, else None."""
    exe = shutil.which("ffmpeg")
    if exe:
        return exe
    try:
        import imageio_ffmpeg

        return imageio_ffmpeg.get_ffmpeg_exe()
    except Exception:  # noqa: BLE001 - optional fallback
        return None


def _fourcc(cap) -> str:
    import cv2

    code = int(cap.get(cv2.CAP_PROP_FOURCC))
    return code.to_bytes(4, "little").decode("ascii", "replace").strip("\x00") or "?"


class _VideoDecoder:
    """Decodes runs of frames from mp4 files, RGB ``[N, H, W, 3]`` uint8.

    OpenCV first: one capture per file stays open and is read forward, so the episodes of a v3.0
    file (concatenated in order) are decoded once without seeking. Files OpenCV's bundled FFmpeg
    cannot decode (AV1) go through an ``ffmpeg`` executable when one is available.
    """

    MAX_OPEN = 4

    def __init__(self) -> None:
        self._caps: dict[Path, list] = {}  # path -> [capture, next frame index]
        self._ffmpeg_only: dict[Path, tuple[int, int]] = {}  # path -> (width, height)

    def close(self) -> None:
        for cap, _ in self._caps.values():
            cap.release()
        self._caps.clear()

    def _open(self, path: Path):
        import cv2

        if not path.exists():
            raise LeRobotFormatError(f"missing video file {path}")
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise LeRobotFormatError(f"OpenCV cannot open video file {path}")
        return cap

    def read(
        self, path: Path, start: int, count: int | None, fps: float, *, codec: str | None = None,
        size: tuple[int, int] | None = None,
    ) -> np.ndarray:
        """Frames ``start .. start+count-1`` (or to the end when ``count`` is None); may return fewer.

        ``codec``/``size`` (width, height) are hints from ``info.json``: AV1 files go straight to
        ffmpeg when one is available (OpenCV would only fail on them, noisily)."""
        import cv2

        if (
            path not in self._ffmpeg_only and codec and codec.lower() in AV1_CODECS and size and min(size) > 0
            and _ffmpeg_exe() is not None
        ):
            if not path.exists():
                raise LeRobotFormatError(f"missing video file {path}")
            self._ffmpeg_only[path] = size
        if path in self._ffmpeg_only:
            return self._read_ffmpeg(path, start, count, fps)
        entry = self._caps.pop(path, None)
        if entry is not None and entry[1] > start:  # behind us: reopen and read forward again
            entry[0].release()
            entry = None
        while len(self._caps) >= self.MAX_OPEN:  # keep the most recently used captures
            old = next(iter(self._caps))
            self._caps.pop(old)[0].release()
        if entry is None:
            entry = [self._open(path), 0]
        self._caps[path] = entry
        cap = entry[0]
        if entry[1] == 0:
            ok, first = cap.read()
            if not ok:  # opens but decodes nothing: a codec this OpenCV build lacks (AV1)
                fourcc = _fourcc(cap)
                w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
                n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
                self._caps.pop(path)[0].release()
                if n <= 0:
                    return np.zeros((0, max(h, 1), max(w, 1), 3), np.uint8)
                if _ffmpeg_exe() is None or w <= 0 or h <= 0:
                    raise LeRobotFormatError(
                        f"OpenCV {cv2.__version__} cannot decode {path} (codec {fourcc!r}; its bundled FFmpeg "
                        f"has no software AV1 decoder) and no ffmpeg executable was found: {REENCODE_HINT}."
                    )
                self._ffmpeg_only[path] = (w, h)
                return self._read_ffmpeg(path, start, count, fps)
            entry[1] = 1
            pending = [first] if start == 0 else []
        else:
            pending = []
        while entry[1] < start:  # skip forward (grab decodes without converting)
            if not cap.grab():
                return np.zeros((0, 1, 1, 3), np.uint8)
            entry[1] += 1
        frames = [cv2.cvtColor(f, cv2.COLOR_BGR2RGB) for f in pending]
        while count is None or len(frames) < count:
            ok, f = cap.read()
            if not ok:
                break
            entry[1] += 1
            frames.append(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))
        if count is None:  # read to the end: this capture is spent
            self._caps.pop(path)[0].release()
        if not frames:
            return np.zeros((0, 1, 1, 3), np.uint8)
        return np.stack(frames)

    def _read_ffmpeg(self, path: Path, start: int, count: int | None, fps: float) -> np.ndarray:
        w, h = self._ffmpeg_only[path]
        cmd = [_ffmpeg_exe(), "-hide_banner", "-loglevel", "error", "-nostdin"]
        if start > 0:  # half a frame early: frames with pts >= start/fps - 0.5/fps are kept
            cmd += ["-ss", f"{(start - 0.5) / fps:.6f}"]
        cmd += ["-i", str(path)]
        if count is not None:
            cmd += ["-frames:v", str(count)]
        cmd += ["-f", "rawvideo", "-pix_fmt", "rgb24", "-"]
        res = subprocess.run(cmd, capture_output=True, check=False)
        if res.returncode != 0:
            raise LeRobotFormatError(
                f"ffmpeg failed to decode {path}: {res.stderr.decode(errors='replace').strip()[-500:]}"
            )
        n = len(res.stdout) // (w * h * 3)
        return np.frombuffer(res.stdout, np.uint8, count=n * w * h * 3).reshape(n, h, w, 3)


def _decode_images(ds: _Dataset, table, key: str, data_file: Path) -> np.ndarray:
    """A ``dtype: image`` column (structs ``{bytes, path}``) -> RGB ``[L, H, W, 3]``."""
    import cv2

    col = table.column(key).combine_chunks()
    out = []
    for i, cell in enumerate(col.to_pylist()):
        data = cell.get("bytes") if isinstance(cell, dict) else cell
        if data is None and isinstance(cell, dict) and cell.get("path"):
            p = Path(cell["path"])
            p = p if p.is_absolute() else ds.root / p
            if not p.exists():
                raise LeRobotFormatError(f"missing image file {p} (row {i} of {data_file}, column {key})")
            data = p.read_bytes()
        if data is None:
            raise LeRobotFormatError(f"row {i} of {data_file} has no image in column {key}")
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise LeRobotFormatError(f"cannot decode the image in row {i} of {data_file}, column {key}")
        out.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    return np.stack(out)


# ------------------------------------------------------------------------------------------ parquet
def _vector(table, name: str, path: Path) -> np.ndarray:
    """A numeric column (scalars or fixed-length lists) -> ``[L, D]`` float32."""
    import pyarrow as pa

    if name not in table.column_names:
        raise LeRobotFormatError(f"{path} has no column {name!r} (columns: {table.column_names})")
    col = table.column(name).combine_chunks()
    if col.null_count:
        raise LeRobotFormatError(f"column {name!r} of {path} has {col.null_count} missing values")
    t = col.type
    if pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t):
        flat = col.flatten().to_numpy(zero_copy_only=False)
        if len(col) and flat.size % len(col):
            raise LeRobotFormatError(f"column {name!r} of {path} has rows of different lengths")
        arr = flat.reshape(len(col), -1)
    else:
        arr = col.to_numpy(zero_copy_only=False).reshape(len(col), 1)
    return arr.astype(np.float32)


def _flag(table, name: str, path: Path) -> np.ndarray | None:
    if name not in table.column_names:
        return None
    return _vector(table, name, path).reshape(-1)


class _DataFiles:
    """Caches the most recently read data parquet (a v3.0 file holds many episodes)."""

    def __init__(self) -> None:
        self._path: Path | None = None
        self._table = None
        self._episode_col: np.ndarray | None = None

    def episode_rows(self, ds: _Dataset, ep: _Episode):
        path = ds.data_path(ep)
        if path != self._path:
            self._table = _read_parquet(path)
            self._path = path
            self._episode_col = (
                self._table.column("episode_index").to_numpy() if "episode_index" in self._table.column_names else None
            )
        table = self._table
        if ds.v3 or self._episode_col is not None and (self._episode_col != ep.index).any():
            if self._episode_col is None:
                raise LeRobotFormatError(f"{path} has no `episode_index` column")
            rows = np.flatnonzero(self._episode_col == ep.index)
            if not len(rows):
                raise LeRobotFormatError(f"{path} holds no rows of episode {ep.index}")
            table = table.take(rows)
        if "frame_index" in table.column_names:
            order = np.argsort(table.column("frame_index").to_numpy(), kind="stable")
            if (order != np.arange(len(order))).any():
                table = table.take(order)
        return path, table


# ------------------------------------------------------------------------------------------ import
def task_name(text: str) -> str:
    """A short identifier for a task string: a lower-case slug, hashed when truncated."""
    slug = re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_") or "task"
    if len(slug) > TASK_NAME_MAX:
        digest = hashlib.sha1(text.encode()).hexdigest()[:7]
        slug = slug[: TASK_NAME_MAX - 8].rstrip("_") + "_" + digest
    return slug


def _store_task_name(store: EpisodeStore, text: str) -> str:
    name = task_name(text)
    known = store.meta.instructions.get(name)
    if known is not None and known != text:  # slug collision with a different instruction
        name = f"{name[: TASK_NAME_MAX - 8]}_{hashlib.sha1(text.encode()).hexdigest()[:7]}"
    return name


def _episode_task(ds: _Dataset, ep: _Episode, table, path: Path) -> str:
    if "task_index" in table.column_names and len(table):
        ti = int(table.column("task_index")[0].as_py())
        if ti in ds.tasks:
            return ds.tasks[ti]
        if not ep.tasks:
            raise LeRobotFormatError(f"{path} uses task_index {ti}, which the dataset's task table lacks")
    if ep.tasks:
        return str(ep.tasks[0])
    raise LeRobotFormatError(f"episode {ep.index} of {ds.root} has no task (no task_index column, no `tasks`)")


def _camera_frames(ds: _Dataset, ep: _Episode, key: str, table, data_path: Path, decoder: _VideoDecoder) -> np.ndarray:
    L = table.num_rows
    if not ds.is_video(key):
        if key not in table.column_names:
            raise LeRobotFormatError(f"{data_path} has no column {key!r} for the image feature")
        return _decode_images(ds, table, key, data_path)
    path = ds.video_path(ep, key)
    fps = ds.video_fps(key)
    hints = ds.video_hints(key)
    if ds.v3:
        _, _, t0, t1 = ep.video[key]
        start = int(round(t0 * fps))
        expected = int(round((t1 - t0) * fps))
        if expected != L:
            raise LeRobotFormatError(
                f"frame count mismatch for episode {ep.index}, camera {key}: the video segment "
                f"{t0:.3f}s..{t1:.3f}s of {path} spans {expected} frames but the parquet {data_path} has {L} rows"
            )
        frames = decoder.read(path, start, L, fps, **hints)
        if len(frames) != L:
            raise LeRobotFormatError(
                f"frame count mismatch for episode {ep.index}, camera {key}: decoded {len(frames)} frames from "
                f"{path} (from frame {start}) but the parquet {data_path} has {L} rows"
            )
        return frames
    frames = decoder.read(path, 0, None, fps, **hints)
    if len(frames) != L:
        raise LeRobotFormatError(
            f"frame count mismatch for episode {ep.index}, camera {key}: {path} has {len(frames)} frames but "
            f"the parquet {data_path} has {L} rows"
        )
    return frames


def _build_episode(
    ds: _Dataset,
    ep: _Episode,
    views: tuple[str, str],
    resolution: int,
    state_key: str,
    action_key: str,
    demo_success: bool,
    data_files: _DataFiles,
    decoder: _VideoDecoder,
):
    from tensordict import TensorDict

    data_path, table = data_files.episode_rows(ds, ep)
    L = table.num_rows
    if L == 0:
        raise LeRobotFormatError(f"episode {ep.index} has no rows in {data_path}")
    action = _vector(table, action_key, data_path)
    cams = {
        k: np.stack([to_square(f, resolution) for f in _camera_frames(ds, ep, k, table, data_path, decoder)])
        for k in dict.fromkeys(views)  # a single camera is decoded once and fills both views
    }
    pixels = np.stack([cams[k] for k in views], axis=1)  # [L, 2, R, R, 3]
    last = np.zeros((L, 1), bool)
    last[-1] = True
    success_col = _flag(table, NEXT_SUCCESS, data_path)
    reward_col = _flag(table, NEXT_REWARD, data_path)
    if success_col is not None:
        success = success_col.reshape(L, 1) > 0.5
    else:
        success = last & demo_success
    reward = reward_col.reshape(L, 1) if reward_col is not None else success.astype(np.float32)
    terminated = last & success[-1:]
    data = {
        keys.PIXELS: torch.from_numpy(np.ascontiguousarray(pixels.transpose(0, 1, 4, 2, 3))),
        keys.ACTION: torch.from_numpy(action),
        keys.NEXT: TensorDict(
            {
                keys.DONE: torch.from_numpy(last.copy()),
                keys.TERMINATED: torch.from_numpy(terminated),
                keys.TRUNCATED: torch.from_numpy(last & ~terminated),
                keys.SUCCESS: torch.from_numpy(success),
                keys.REWARD: torch.from_numpy(reward.astype(np.float32)),
            },
            batch_size=[L],
        ),
    }
    if state_key in table.column_names:
        data[keys.PROPRIO] = torch.from_numpy(_vector(table, state_key, data_path))
    instruction = _episode_task(ds, ep, table, data_path)
    return TensorDict(data, batch_size=[L]), instruction


def source_tag(dataset_name: str) -> str:
    """The ``source`` of imported episodes (one per dataset; the episode index is the ``seed``)."""
    return f"lerobot:{dataset_name}"


def import_lerobot(
    root: str | Path,
    store_path: str | Path,
    *,
    views: tuple[str, str] | None = None,
    resolution: int = 128,
    max_episodes: int | None = None,
    control_mode: str = "lerobot",
    progress: bool = True,
    state_key: str = STATE_KEY,
    action_key: str = ACTION_KEY,
    dataset_name: str | None = None,
    max_frames: int | None = None,
    demo_success: bool = True,
) -> EpisodeStore:
    """Import the LeRobot dataset at ``root`` into the episode store at ``store_path``.

    Creates the store (capacity: the dataset's frame count, or ``max_frames``) or appends to an
    existing compatible one (same ``resolution`` and ``control_mode``), skipping episodes it already
    holds (matched by ``source=f"lerobot:{dataset_name}"`` and ``seed=episode_index``,
    ``dataset_name`` defaulting to the root directory's name). ``views`` = (view 0 key, view 1 key), full feature keys
    or their suffix after ``observation.images.``; by default the first camera whose key contains
    "wrist" or "hand" is view 1 and another camera view 0; a single camera fills both views.
    ``max_episodes`` limits the import to the dataset's first N episodes (by episode_index).
    Raises :class:`LeRobotFormatError` for malformed or incomplete datasets.
    """
    from tqdm.auto import tqdm

    if resolution <= 0:
        raise ValueError(f"resolution must be positive, got {resolution}")
    ds = _load_dataset(Path(root), dataset_name)
    view_keys = _resolve_views(ds, views)
    if action_key not in ds.features:
        raise LeRobotFormatError(
            f"the dataset at {ds.root} has no {action_key!r} feature (features: {list(ds.features)})"
        )
    if state_key not in ds.features:
        warnings.warn(f"the dataset at {ds.root} has no {state_key!r} feature: episodes get no proprio", stacklevel=2)
    selected = ds.episodes if max_episodes is None else ds.episodes[: max(0, max_episodes)]

    capacity = max_frames or max(int(ds.info.get("total_frames") or 0), sum(e.length for e in ds.episodes), 1)
    meta = StoreMeta(
        resolution=resolution,
        control_mode=control_mode,
        control_freq=ds.fps,
        max_frames=capacity,
        provenance={
            "lerobot": {
                "root": str(ds.root.resolve()),
                "dataset": ds.name,
                "codebase_version": ds.version,
                "robot_type": ds.info.get("robot_type"),
                "views": list(view_keys),
                "state_key": state_key,
                "action_key": action_key,
            }
        },
    )
    store = EpisodeStore.create(store_path, meta, exist_ok=True)
    source = source_tag(ds.name)
    done = {e.seed for e in store.meta.episodes if e.source == source}
    todo = [e for e in selected if e.index not in done]

    data_files, decoder = _DataFiles(), _VideoDecoder()
    try:
        bar = tqdm(todo, desc=f"import {ds.name}", unit="ep", disable=not progress)
        for ep in bar:
            episode, instruction = _build_episode(
                ds, ep, view_keys, resolution, state_key, action_key, demo_success, data_files, decoder
            )
            store.append_episode(
                episode,
                task=_store_task_name(store, instruction),
                instruction=instruction,
                seed=ep.index,
                source=source,
            )
    finally:
        decoder.close()
    return store


# --------------------------------------------------------------------------------------------- CLI
def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(
        prog="python -m fvla_rl.data.lerobot",
        description="Import a local LeRobot dataset (v2.0/v2.1/v3.0) into an fvla_rl episode store.",
    )
    p.add_argument("root", help="dataset directory (holds meta/info.json)")
    p.add_argument("store", help="episode store directory (created, or appended to and resumed)")
    p.add_argument("--views", nargs=2, metavar=("VIEW0", "VIEW1"), default=None,
                   help="camera keys for view 0 (third-person) and view 1 (wrist)")
    p.add_argument("--resolution", type=int, default=128)
    p.add_argument("--max-episodes", type=int, default=None, help="import only the first N episodes")
    p.add_argument("--control-mode", default="lerobot")
    p.add_argument("--state-key", default=STATE_KEY)
    p.add_argument("--action-key", default=ACTION_KEY)
    p.add_argument("--name", default=None, help="dataset name in episode sources (default: ROOT's name)")
    p.add_argument("--max-frames", type=int, default=None, help="store capacity when creating it")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        store = import_lerobot(
            args.root,
            args.store,
            views=tuple(args.views) if args.views else None,
            resolution=args.resolution,
            max_episodes=args.max_episodes,
            control_mode=args.control_mode,
            progress=not args.no_progress,
            state_key=args.state_key,
            action_key=args.action_key,
            dataset_name=args.name,
            max_frames=args.max_frames,
        )
    except (LeRobotFormatError, StoreError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(format_summary(store.summary()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
