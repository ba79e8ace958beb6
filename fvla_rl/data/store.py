"""The episode store: a TorchRL ``LazyMemmapStorage`` on disk plus a JSON metadata file.

Layout of a store directory::

    <store>/meta.json      metadata and the commit point (see below)
    <store>/frames/        the LazyMemmapStorage (one memmap file per key, sparse on disk)
    <store>/latents/       latent caches of tokenizers (fvla_rl.models), keyed by fingerprint

Rows are frames in the per-step layout of :mod:`fvla_rl.keys`; an episode is a contiguous run of
rows with one ``episode`` id. The optional ``privileged_state`` column (collected stores) comes with
its per-task layout in ``meta.json`` (``privileged_state``; null when the frames have none, e.g.
imported data): read it with :meth:`EpisodeStore.privileged_layout` / :meth:`EpisodeStore.privileged_state`. The writer is a single process (the collect driver): it writes an
episode's rows after the last committed frame, then rewrites ``meta.json`` atomically (write to a
temporary file, then rename). ``meta.json`` is the commit point: rows past its ``num_frames`` are
leftovers of an interrupted write, invisible to readers and overwritten by the next append. So a
Ctrl-C or a killed process at any moment leaves whole episodes only.

Readers (training, inspection) open the store read-only in any process; the storage is exposed as
``store.storage`` and ``store.buffer`` (a ``TensorDictReplayBuffer``) for TorchRL samplers.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from fvla_rl import keys

FORMAT_VERSION = 1
META = "meta.json"
FRAMES = "frames"


class StoreError(RuntimeError):
    """A store that is missing, corrupted or incompatible with what is written into it."""


@dataclass
class EpisodeRecord:
    id: int
    task: str
    start: int
    length: int
    seed: int | None = None
    worker: int | None = None
    source: str = "unknown"
    success: bool = False


@dataclass
class RunningStats:
    """Streaming per-dimension statistics (count, sum, sum of squares, min, max)."""

    count: int = 0
    sum: list[float] = field(default_factory=list)
    sumsq: list[float] = field(default_factory=list)
    min: list[float] = field(default_factory=list)
    max: list[float] = field(default_factory=list)

    def update(self, x: torch.Tensor) -> None:
        x = x.detach().double().reshape(-1, x.shape[-1])
        if not self.count:
            d = x.shape[-1]
            self.sum, self.sumsq = [0.0] * d, [0.0] * d
            self.min, self.max = [float("inf")] * d, [float("-inf")] * d
        self.count += x.shape[0]
        self.sum = (torch.tensor(self.sum, dtype=torch.float64) + x.sum(0)).tolist()
        self.sumsq = (torch.tensor(self.sumsq, dtype=torch.float64) + (x * x).sum(0)).tolist()
        self.min = torch.minimum(torch.tensor(self.min, dtype=torch.float64), x.min(0).values).tolist()
        self.max = torch.maximum(torch.tensor(self.max, dtype=torch.float64), x.max(0).values).tolist()

    @property
    def mean(self) -> torch.Tensor:
        return torch.tensor(self.sum, dtype=torch.float64) / max(self.count, 1)

    @property
    def std(self) -> torch.Tensor:
        var = torch.tensor(self.sumsq, dtype=torch.float64) / max(self.count, 1) - self.mean**2
        return var.clamp_min(0).sqrt()

    def summary(self) -> dict[str, list[float]]:
        return {
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
            "min": list(self.min),
            "max": list(self.max),
        }


@dataclass
class StoreMeta:
    """Everything a reader needs to interpret the rows; written to ``meta.json``."""

    resolution: int
    control_mode: str
    control_freq: float | None = None
    views: list[str] = field(default_factory=lambda: list(keys.VIEWS))
    max_frames: int = 100_000
    tasks: list[str] = field(default_factory=list)
    instructions: dict[str, str] = field(default_factory=dict)
    num_frames: int = 0
    episodes: list[EpisodeRecord] = field(default_factory=list)
    action_stats: RunningStats = field(default_factory=RunningStats)
    proprio_stats: RunningStats = field(default_factory=RunningStats)
    failed_seeds: dict[str, list[int]] = field(default_factory=dict)  # task -> seeds that gave no episode
    row_schema: dict[str, list] = field(default_factory=dict)  # key -> [shape, dtype]
    # None: the frames carry no privileged state (e.g. imported LeRobot data). Else {"dim": S, "tasks":
    # {task: {field: [start, stop)}}}, each field a pose (p xyz, q wxyz) (fvla_rl.envs.privileged).
    privileged_state: dict | None = None
    provenance: dict = field(default_factory=dict)
    format_version: int = FORMAT_VERSION

    def to_json(self) -> dict:
        d = asdict(self)
        d["action_stats_summary"] = self.action_stats.summary() if self.action_stats.count else None
        d["proprio_stats_summary"] = self.proprio_stats.summary() if self.proprio_stats.count else None
        return d

    @classmethod
    def from_json(cls, d: dict) -> StoreMeta:
        d = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        d["episodes"] = [EpisodeRecord(**e) for e in d.get("episodes", [])]
        d["action_stats"] = RunningStats(**d.get("action_stats", {}))
        d["proprio_stats"] = RunningStats(**d.get("proprio_stats", {}))
        return cls(**d)


def package_versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in ("fvla_rl", "torch", "torchrl", "tensordict", "mani_skill", "sapien", "numpy", "ray"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            pass
    return out


def _row_schema(row) -> dict[str, list]:
    return {
        "/".join(k) if isinstance(k, tuple) else k: [list(v.shape), str(v.dtype).replace("torch.", "")]
        for k, v in row.items(include_nested=True, leaves_only=True)
    }


class EpisodeStore:
    """An appendable, persistent store of whole episodes. Use :meth:`create` or :meth:`open`."""

    def __init__(self, path: Path, meta: StoreMeta, storage, writable: bool):
        self.path, self.meta, self.storage, self.writable = path, meta, storage, writable
        self._buffer = None

    # ------------------------------------------------------------------ opening
    @classmethod
    def create(cls, path: str | os.PathLike, meta: StoreMeta, *, exist_ok: bool = False) -> EpisodeStore:
        """Create a new store, or open an existing one when ``exist_ok`` and it is compatible."""
        path = Path(path)
        if (path / META).exists():
            if not exist_ok:
                raise StoreError(f"a store already exists at {path}; open it, or choose another path.")
            store = cls.open(path, writable=True)
            store._check_compatible(meta)
            return store
        if path.exists() and any(path.iterdir()):
            raise StoreError(
                f"{path} exists, is not empty and has no {META}: refusing to write a store into it. "
                "Choose an empty or new directory."
            )
        path.mkdir(parents=True, exist_ok=True)
        meta.provenance.setdefault("created", _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
        meta.provenance.setdefault("versions", package_versions())
        store = cls(path, meta, cls._make_storage(path, meta.max_frames), writable=True)
        store._commit()
        return store

    @classmethod
    def open(cls, path: str | os.PathLike, *, writable: bool = False) -> EpisodeStore:
        """Open an existing store; raises :class:`StoreError` saying what is wrong and what to do."""
        path = Path(path)
        meta_file = path / META
        if not meta_file.exists():
            hint = (
                f"the directory exists but has no {META}" if path.exists() else "the directory does not exist"
            )
            raise StoreError(
                f"no episode store at {path} ({hint}). Create one with `fvla collect store={path}` "
                "or import a dataset with `fvla import-lerobot`."
            )
        try:
            meta = StoreMeta.from_json(json.loads(meta_file.read_text()))
        except (json.JSONDecodeError, TypeError, KeyError) as exc:
            raise StoreError(
                f"{meta_file} is corrupted ({type(exc).__name__}: {exc}). The frames may be intact; "
                "restore meta.json from a backup, or re-collect into a new store."
            ) from exc
        if meta.format_version != FORMAT_VERSION:
            raise StoreError(f"{path} has store format {meta.format_version}, this fvla_rl reads {FORMAT_VERSION}.")
        total = sum(e.length for e in meta.episodes)
        if total != meta.num_frames:
            raise StoreError(
                f"{meta_file} is inconsistent: episodes hold {total} frames but num_frames is {meta.num_frames}. "
                "Restore meta.json or re-collect."
            )
        storage = cls._make_storage(path, meta.max_frames)
        if meta.num_frames:
            frames = path / FRAMES
            try:
                storage.loads(frames)
            except Exception as exc:  # noqa: BLE001
                raise StoreError(
                    f"the frames of {path} cannot be loaded ({type(exc).__name__}: {exc}); "
                    "the store is corrupted: re-collect into a new store."
                ) from exc
            have = min(int(v.shape[0]) for v in storage._storage.values(True, True))
            if have < meta.num_frames:
                raise StoreError(f"{frames} holds {have} rows but meta.json commits {meta.num_frames}: corrupted store.")
            # meta.json is the commit point: rows written after it are an interrupted append.
            storage._len = meta.num_frames
        return cls(path, meta, storage, writable=writable)

    @staticmethod
    def _make_storage(path: Path, max_frames: int):
        from torchrl.data import LazyMemmapStorage

        return LazyMemmapStorage(max_frames, scratch_dir=path / FRAMES, existsok=True)

    def _check_compatible(self, meta: StoreMeta) -> None:
        for name in ("resolution", "control_mode"):
            mine, theirs = getattr(self.meta, name), getattr(meta, name)
            if mine != theirs:
                raise StoreError(
                    f"the store at {self.path} has {name}={mine!r} but {theirs!r} was requested: "
                    "use a new store path for a different setting."
                )

    # ------------------------------------------------------------------ writing
    def task_id(self, task: str, instruction: str | None = None) -> int:
        if task not in self.meta.tasks:
            self._require_writable()
            self.meta.tasks.append(task)
        if instruction is not None:
            self.meta.instructions.setdefault(task, instruction)
        return self.meta.tasks.index(task)

    def append_episode(
        self,
        episode,
        *,
        task: str,
        instruction: str | None = None,
        seed: int | None = None,
        worker: int | None = None,
        source: str = "unknown",
        privileged_layout: dict[str, list[int]] | None = None,
    ) -> EpisodeRecord:
        """Write one whole episode (a TensorDict ``[L]`` in the per-step layout) and commit it.

        An episode with ``privileged_state`` needs the task's ``privileged_layout`` (field -> [start, stop))
        once per task; it is kept in the metadata.
        """
        self._require_writable()
        length = int(episode.batch_size[0]) if episode.batch_dims else 0
        if episode.batch_dims != 1 or length == 0:
            raise StoreError(f"an episode must be a TensorDict of batch size [L>0], got {episode.batch_size}.")
        start = self.meta.num_frames
        if start + length > self.meta.max_frames:
            raise StoreError(
                f"the store at {self.path} is full: {start} + {length} frames exceed max_frames="
                f"{self.meta.max_frames}. Collect into a new store with a larger `store_max_frames`."
            )
        ep_id = self.meta.episodes[-1].id + 1 if self.meta.episodes else 0
        tid = self.task_id(task, instruction)
        rows = episode.clone(False).exclude(keys.INSTRUCTION, (keys.NEXT, keys.INSTRUCTION))
        rows.set(keys.EPISODE, torch.full((length,), ep_id, dtype=torch.int64))
        rows.set(keys.TASK_ID, torch.full((length,), tid, dtype=torch.int64))
        if keys.STEP not in rows.keys():
            rows.set(keys.STEP, torch.arange(length, dtype=torch.int64))
        schema = _row_schema(rows[0])
        if not self.meta.row_schema:
            self.meta.row_schema = schema
        elif schema != self.meta.row_schema:
            diff = {k: (self.meta.row_schema.get(k), schema.get(k)) for k in set(schema) | set(self.meta.row_schema)
                    if self.meta.row_schema.get(k) != schema.get(k)}
            raise StoreError(f"episode layout differs from the store's (key: (store, episode)): {diff}")
        self._record_privileged_layout(rows, task, privileged_layout)
        self.storage.set(torch.arange(start, start + length), rows)
        success = bool(rows[keys.NEXT, keys.SUCCESS].any()) if (keys.NEXT, keys.SUCCESS) in rows.keys(True) else False
        rec = EpisodeRecord(ep_id, task, start, length, seed, worker, source, success)
        self.meta.episodes.append(rec)
        self.meta.num_frames = start + length
        self.meta.action_stats.update(rows[keys.ACTION])
        if keys.PROPRIO in rows.keys():
            self.meta.proprio_stats.update(rows[keys.PROPRIO])
        self._commit()
        return rec

    def _record_privileged_layout(self, rows, task: str, layout: dict[str, list[int]] | None) -> None:
        if keys.PRIVILEGED_STATE not in rows.keys():
            if layout is not None:
                raise StoreError(f"a privileged_layout was given for {task} but the episode has no {keys.PRIVILEGED_STATE!r}.")
            return
        dim = int(rows[keys.PRIVILEGED_STATE].shape[-1])
        known = (self.meta.privileged_state or {}).get("tasks", {}).get(task)
        layout = layout or known
        if layout is None:
            raise StoreError(f"the episode of {task} has {keys.PRIVILEGED_STATE!r} but no privileged_layout was given: "
                             "pass privileged_layout=fvla_rl.envs.privileged.state_layout(task).")
        layout = {k: [int(a), int(b)] for k, (a, b) in layout.items()}
        if known is not None and known != layout:
            raise StoreError(f"the privileged_layout of {task} differs from the store's: {layout} vs {known}.")
        if any(not 0 <= a < b <= dim for a, b in layout.values()):
            raise StoreError(f"the privileged_layout of {task} {layout} does not fit a {dim}-float state.")
        self.meta.privileged_state = self.meta.privileged_state or {"dim": dim, "tasks": {}}
        self.meta.privileged_state["tasks"][task] = layout

    def mark_failed(self, task: str, seed: int) -> None:
        """Remember a seed that produced no episode (planner/conversion failure) so reruns skip it."""
        self._require_writable()
        self.meta.failed_seeds.setdefault(task, []).append(int(seed))
        self._commit()

    def commit(self) -> None:
        """Persist metadata changes (provenance); episodes commit themselves."""
        self._require_writable()
        self._commit()

    def _commit(self) -> None:
        if self.meta.num_frames:
            self.storage.dumps(self.path / FRAMES)  # refresh the memmap metadata in place (no copy)
        tmp = self.path / (META + ".tmp")
        tmp.write_text(json.dumps(self.meta.to_json(), indent=1))
        os.replace(tmp, self.path / META)
        self._buffer = None

    def _require_writable(self) -> None:
        if not self.writable:
            raise StoreError(f"the store at {self.path} was opened read-only; open it with writable=True.")

    # ------------------------------------------------------------------ reading
    def __len__(self) -> int:
        return len(self.meta.episodes)

    @property
    def num_frames(self) -> int:
        return self.meta.num_frames

    def episode(self, index: int):
        """Rows of the ``index``-th episode, as a TensorDict ``[L]`` (memory-mapped)."""
        rec = self.meta.episodes[index]
        return self.storage[rec.start : rec.start + rec.length]

    def episode_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(start, length) per episode, int64 tensors ``[E]``."""
        starts = torch.tensor([e.start for e in self.meta.episodes], dtype=torch.int64)
        lengths = torch.tensor([e.length for e in self.meta.episodes], dtype=torch.int64)
        return starts, lengths

    def privileged_layout(self) -> dict[str, dict[str, list[int]]]:
        """Task -> field -> ``[start, stop)`` in ``privileged_state``; a :class:`StoreError` if none is recorded."""
        if self.meta.privileged_state is None:
            raise StoreError(
                f"the store at {self.path} has no {keys.PRIVILEGED_STATE!r} (meta.json: privileged_state is null; "
                "imported datasets carry none, nor do stores collected before it was recorded). "
                f"Collect a store with `fvla collect store=...` (ManiSkill records it with every frame)."
            )
        return self.meta.privileged_state["tasks"]

    def privileged_state(self, rows: torch.Tensor) -> torch.Tensor:
        """``privileged_state`` of storage rows ``[W]`` as float32 ``[W, S]`` (StoreError if the store has none)."""
        self.privileged_layout()
        return self.storage._storage[keys.PRIVILEGED_STATE][rows].as_subclass(torch.Tensor).clone()

    def seeds_done(self) -> set[tuple[str, int]]:
        return {(e.task, e.seed) for e in self.meta.episodes if e.seed is not None}

    @property
    def buffer(self):
        """A ``TensorDictReplayBuffer`` over the committed rows (uniform frame sampler)."""
        if self._buffer is None:
            from torchrl.data import TensorDictReplayBuffer

            self._buffer = TensorDictReplayBuffer(storage=self.storage, batch_size=1)
        return self._buffer

    def normalization(self) -> dict[str, dict[str, list[float]]]:
        return {
            keys.ACTION: self.meta.action_stats.summary(),
            keys.PROPRIO: self.meta.proprio_stats.summary(),
        }

    def summary(self) -> dict:
        """Episodes, frames, success and size per task."""
        per_task: dict[str, dict] = {}
        for e in self.meta.episodes:
            t = per_task.setdefault(e.task, {"episodes": 0, "frames": 0, "success": 0, "sources": set()})
            t["episodes"] += 1
            t["frames"] += e.length
            t["success"] += int(e.success)
            t["sources"].add(e.source)
        for t in per_task.values():
            t["sources"] = sorted(t["sources"])
            t["mean_length"] = t["frames"] / max(t["episodes"], 1)
        disk = sum(f.stat().st_blocks * 512 for f in (self.path / FRAMES).rglob("*") if f.is_file()) if (
            self.path / FRAMES).exists() else 0
        return {
            "path": str(self.path),
            "episodes": len(self.meta.episodes),
            "frames": self.meta.num_frames,
            "resolution": self.meta.resolution,
            "control_mode": self.meta.control_mode,
            "control_freq": self.meta.control_freq,
            "max_frames": self.meta.max_frames,
            "disk_bytes": disk,
            "tasks": per_task,
        }


def format_summary(summary: dict) -> str:
    lines = [
        f"store {summary['path']}: {summary['episodes']} episodes, {summary['frames']} frames, "
        f"{summary['resolution']}x{summary['resolution']} x2 views, control {summary['control_mode']}"
        + (f" @ {summary['control_freq']:g} Hz" if summary.get("control_freq") else "")
        + f", {summary['disk_bytes'] / 2**20:.1f} MiB on disk (capacity {summary['max_frames']} frames)",
        f"{'task':<22}{'episodes':>9}{'frames':>9}{'mean len':>10}{'success':>9}  source",
    ]
    for task, t in sorted(summary["tasks"].items()):
        lines.append(
            f"{task:<22}{t['episodes']:>9}{t['frames']:>9}{t['mean_length']:>10.1f}"
            f"{t['success'] / max(t['episodes'], 1):>9.0%}  {','.join(t['sources'])}"
        )
    return "\n".join(lines)


def as_numpy_video(pixels: torch.Tensor) -> np.ndarray:
    """``[L, V, 3, R, R]`` uint8 -> ``[L, R, V*R, 3]`` (views side by side), RGB."""
    L, V, C, R, _ = pixels.shape
    return pixels.permute(0, 3, 1, 4, 2).reshape(L, R, V * R, C).contiguous().numpy()
