"""The importer: a LeRobot dataset's episodes -> an fvla_rl episode store (see the package docstring)."""

from __future__ import annotations

import argparse
import hashlib
import re
import sys
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from fvla_rl import keys
from fvla_rl.data.lerobot.layout import Dataset, Episode, LeRobotFormatError, load_dataset, read_parquet
from fvla_rl.data.lerobot.video import VideoDecoder, decode_images, to_square
from fvla_rl.data.store import EpisodeStore, StoreError, StoreFullError, StoreMeta, format_summary

STATE_KEY = "observation.state"
ACTION_KEY = "action"
IMAGE_PREFIX = "observation.images."
WRIST_WORDS = ("wrist", "hand")
# LeRobot's optional per-frame RL columns
NEXT_DONE, NEXT_REWARD, NEXT_SUCCESS = "next.done", "next.reward", "next.success"
TASK_NAME_MAX = 48


def _resolve_views(ds: Dataset, views: Sequence[str] | None) -> tuple[str, str]:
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

    def episode_rows(self, ds: Dataset, ep: Episode):
        path = ds.data_path(ep)
        if path != self._path:
            self._table = read_parquet(path)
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


def _episode_task(ds: Dataset, ep: Episode, table, path: Path) -> str:
    if "task_index" in table.column_names and len(table):
        ti = int(table.column("task_index")[0].as_py())
        if ti in ds.tasks:
            return ds.tasks[ti]
        if not ep.tasks:
            raise LeRobotFormatError(f"{path} uses task_index {ti}, which the dataset's task table lacks")
    if ep.tasks:
        return str(ep.tasks[0])
    raise LeRobotFormatError(f"episode {ep.index} of {ds.root} has no task (no task_index column, no `tasks`)")


def _camera_frames(ds: Dataset, ep: Episode, key: str, table, data_path: Path, decoder: VideoDecoder) -> np.ndarray:
    L = table.num_rows
    if not ds.is_video(key):
        if key not in table.column_names:
            raise LeRobotFormatError(f"{data_path} has no column {key!r} for the image feature")
        return decode_images(ds, table, key, data_path)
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
    ds: Dataset,
    ep: Episode,
    views: tuple[str, str],
    resolution: int,
    state_key: str,
    action_key: str,
    demo_success: bool,
    data_files: _DataFiles,
    decoder: VideoDecoder,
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
    ds = load_dataset(Path(root), dataset_name)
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

    data_files, decoder = _DataFiles(), VideoDecoder()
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
    except StoreFullError as exc:
        raise StoreFullError(
            f"{exc} With `fvla import-lerobot`: import into a new store path with `--max-frames N` (Python: "
            f"max_frames=N); this dataset has {sum(e.length for e in ds.episodes)} frames."
        ) from exc
    finally:
        decoder.close()
        store.close()
    return store


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1 (argparse turns the ValueError into ``error: argument --x: ...``, exit 2)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(
        prog="python -m fvla_rl.data.lerobot",
        description="Import a local LeRobot dataset (v2.0/v2.1/v3.0) into an fvla_rl episode store.",
    )
    p.add_argument("root", help="dataset directory (holds meta/info.json)")
    p.add_argument("store", help="episode store directory (created, or appended to and resumed)")
    p.add_argument(
        "--views",
        nargs=2,
        metavar=("VIEW0", "VIEW1"),
        default=None,
        help="camera keys for view 0 (third-person) and view 1 (wrist)",
    )
    p.add_argument("--resolution", type=positive_int, default=128, help="square frame size in pixels (default 128)")
    p.add_argument("--max-episodes", type=positive_int, default=None, help="import only the first N episodes")
    p.add_argument("--control-mode", default="lerobot")
    p.add_argument("--state-key", default=STATE_KEY)
    p.add_argument("--action-key", default=ACTION_KEY)
    p.add_argument("--name", default=None, help="dataset name in episode sources (default: ROOT's name)")
    p.add_argument("--max-frames", type=positive_int, default=None, help="store capacity when creating it")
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
