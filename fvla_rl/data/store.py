"""The episode store: memory-mapped frame columns on disk plus a JSON metadata file.

Layout of a store directory::

    <store>/meta.json      metadata and the commit point (see below)
    <store>/frames/        one memmap file per column, ``<key>.memmap`` ``[max_frames, *shape]`` (sparse)
    <store>/writer.lock    the writer's ``flock`` (holds its pid); readers never touch it
    <store>/latents/       latent caches of tokenizers (fvla_rl.models), keyed by fingerprint
    <store>/teacher_cache/ teacher embeddings of the latent-cache windows (fvla_rl.data.teacher_cache)

Rows are frames in the per-step layout of :mod:`fvla_rl.keys`; an episode is a contiguous run of
rows with one ``episode`` id. One writer at a time (an exclusive lock; a second writer is refused
with the holder's pid): it reserves the disk blocks of an episode's rows, writes them after the
last committed frame, flushes them, then rewrites ``meta.json`` atomically (temporary file, fsync,
rename). ``meta.json`` is the commit point and the only metadata file: the frame layout (columns,
shapes, dtypes, capacity) is derived from its ``row_schema`` and ``max_frames``. Rows past its
``num_frames`` are leftovers of an interrupted write, invisible to readers and overwritten by the
next append. So a crash at any moment leaves whole episodes only, and a store that always opens.
The optional ``privileged_state`` column (collected stores) comes with its per-task layout in
``meta.json`` (``privileged_state``; null when the frames have none, e.g. imported data): read it with
:meth:`EpisodeStore.privileged_layout` / :meth:`EpisodeStore.privileged_state`.

Opening checks every frame file against the committed rows (missing or truncated files are an
error naming them) and the ``episode``/``step`` columns against the episode table. Readers open the
store read-only in any process, without a lock, and create, grow or write no file; they get
:meth:`EpisodeStore.column` (one column as a tensor), :meth:`EpisodeStore.episode`, and
``store.storage`` / ``store.buffer`` (a TorchRL ``TensorStorage`` / ``TensorDictReplayBuffer``).
Failure modes and what is guaranteed after each: docs/data-engine.md.
"""

from __future__ import annotations

import copy
import datetime as _dt
import errno
import json
import math
import mmap
import os
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from fvla_rl import keys
from fvla_rl.atomic import LockHeld, atomic_write, atomic_write_bytes, lock_file

FORMAT_VERSION = 1
META = "meta.json"
FRAMES = "frames"
LOCK = "writer.lock"
MB = 1e6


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
    # task -> seeds whose demo succeeded within collect's min_demo_steps frames (solved at or near reset): refused as
    # demonstrations. Kept apart from failed_seeds because the plan worked; the scene showed nothing to imitate.
    refused_seeds: dict[str, list[int]] = field(default_factory=dict)
    row_schema: dict[str, list] = field(default_factory=dict)  # key -> [shape, dtype]
    # None: the frames carry no privileged state (e.g. imported LeRobot data). Else {"dim": S, "tasks":
    # {task: {field: [start, stop)}}}, each field a pose (p xyz, q wxyz) (fvla_rl.envs.privileged).
    privileged_state: dict | None = None
    # How the frames were rendered, beside `resolution`: {"lite_wrist_camera": bool, "render_backend": "sapien_cpu" |
    # "sapien_cuda"} (fvla_rl.envs.maniskill.render_settings), so that evaluation sees the scene through the same
    # pixels. None: not recorded (imported data, or stores collected before it was); meta.json without it still opens.
    render: dict | None = None
    # What each proprio entry is: {field: [start, stop)}, e.g. ManiSkill's {"qpos": [0, 9], "qvel": [9, 18], "goal_pos":
    # [18, 21]} (fvla_rl.envs.maniskill.PROPRIO_FIELDS). None: not recorded (imported data, older stores).
    proprio_fields: dict | None = None
    # Steps each demo goes on after its first success (`fvla collect settle_steps`, fvla_rl.envs.demos). None: not
    # recorded (imported data, stores collected before it was: their demos end at the first success).
    settle_steps: int | None = None
    provenance: dict = field(default_factory=dict)
    format_version: int = FORMAT_VERSION

    def validate(self) -> None:
        """Settings a store cannot be created with (checked before anything is written)."""
        if not isinstance(self.resolution, int) or self.resolution <= 0:
            raise StoreError(f"resolution must be a positive number of pixels, got {self.resolution!r}.")
        if not isinstance(self.max_frames, int) or self.max_frames <= 0:
            raise StoreError(f"max_frames (the store's capacity) must be a positive integer, got {self.max_frames!r}.")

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


def _column_key(name: str) -> str | tuple[str, ...]:
    parts = tuple(name.split("/"))
    return parts[0] if len(parts) == 1 else parts


def _key_name(key) -> str:
    return "/".join(key) if isinstance(key, tuple) else key


@dataclass(frozen=True)
class _Column:
    """One key of the row schema and its memmap file ``frames/<key>.memmap`` (``[max_frames, *shape]``)."""

    key: str | tuple[str, ...]
    file: Path
    shape: tuple[int, ...]
    dtype: torch.dtype

    @property
    def row_bytes(self) -> int:
        return math.prod(self.shape) * torch.empty((), dtype=self.dtype).element_size()


def _disk_full(path: Path, needed: int, committed: int) -> StoreError:
    free = shutil.disk_usage(path).free
    return StoreError(
        f"disk full: {needed / MB:.1f} MB needed at {path}, {free / MB:.1f} MB free. The {committed} committed "
        "episodes are intact; free some space (or write into a store on a larger disk) and rerun."
    )


class StoreFullError(StoreError):
    """An append that does not fit the store's capacity (fixed when the store is created)."""


class EpisodeStore:
    """An appendable, persistent store of whole episodes. Use :meth:`create` or :meth:`open`.

    A writable store holds the store's writer lock until :meth:`close` (or the process ends).
    """

    def __init__(self, path: Path, meta: StoreMeta, lock=None):
        self.path, self.meta = path, meta
        self._lock = lock  # open lock file while this object is the store's writer
        self._frames = None  # TensorDict of plain tensors over the memmap files ([max_frames] for the writer)
        self._mmaps: dict[str, mmap.mmap] = {}
        self._storage = None
        self._buffer = None

    @property
    def writable(self) -> bool:
        return self._lock is not None

    # ------------------------------------------------------------------ opening
    @classmethod
    def create(cls, path: str | os.PathLike, meta: StoreMeta, *, exist_ok: bool = False) -> EpisodeStore:
        """Create a new store, or open an existing one when ``exist_ok`` and it is compatible.

        An existing store that holds nothing yet (no episode, no failed seed) takes the requested
        settings, so a command corrected after a failed first run is not refused.
        """
        path = Path(path)
        meta.validate()
        _refuse_file(path)
        if (path / META).exists():
            if not exist_ok:
                raise StoreError(f"a store already exists at {path}; open it, or choose another path.")
            store = cls.open(path, writable=True)
            try:
                store._check_compatible(meta)
            except BaseException:
                store.close()
                raise
            return store
        if path.exists() and any(p.name != LOCK for p in path.iterdir()):
            raise StoreError(
                f"{path} exists, is not empty and has no {META}: refusing to write a store into it. "
                "Choose an empty or new directory."
            )
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(f"cannot create the store directory {path} ({exc.strerror}).") from exc
        lock = _acquire_writer_lock(path)
        if (path / META).exists():  # another process created it meanwhile
            lock.close()
            return cls.create(path, meta, exist_ok=exist_ok)
        meta.provenance.setdefault("created", _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
        meta.provenance.setdefault("versions", package_versions())
        store = cls(path, meta, lock)
        store._commit()
        return store

    @classmethod
    def open(cls, path: str | os.PathLike, *, writable: bool = False) -> EpisodeStore:
        """Open an existing store; raises :class:`StoreError` saying what is wrong and what to do.

        Checks that every frame file holds the committed rows and that the ``episode``/``step``
        columns agree with ``meta.json``. A read-only open creates, grows or writes no file.
        """
        path = Path(path)
        _refuse_file(path)
        meta_file = path / META
        if not meta_file.exists():
            hint = f"the directory exists but has no {META}" if path.exists() else "the directory does not exist"
            raise StoreError(
                f"no episode store at {path} ({hint}). Create one with `fvla collect store={path}` "
                "or import a dataset with `fvla import-lerobot`."
            )
        lock = _acquire_writer_lock(path) if writable else None
        try:
            store = cls(path, _read_meta(meta_file), lock)
            store._attach_frames()
            store._check_rows()
        except BaseException:
            if lock is not None:
                lock.close()
            raise
        return store

    def close(self) -> None:
        """Release the writer lock (the store stays readable)."""
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    def __enter__(self) -> EpisodeStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _check_compatible(self, meta: StoreMeta) -> None:
        if (
            not self.meta.episodes
            and not self.meta.failed_seeds
            and not self.meta.refused_seeds
            and not self.meta.num_frames
        ):
            for name in ("resolution", "control_mode", "max_frames", "views"):
                setattr(self.meta, name, getattr(meta, name))
            self.meta.row_schema = {}
            self._frames = None
            self._commit()
            return
        for name in ("resolution", "control_mode"):
            mine, theirs = getattr(self.meta, name), getattr(meta, name)
            if mine != theirs:
                raise StoreError(
                    f"the store at {self.path} has {name}={mine!r} but {theirs!r} was requested: "
                    "use a new store path for a different setting."
                )

    # ------------------------------------------------------------------ frame files
    def _columns(self) -> list[_Column]:
        cols = []
        for name, (shape, dtype) in self.meta.row_schema.items():
            tdtype = getattr(torch, dtype, None)
            if not isinstance(tdtype, torch.dtype):
                raise StoreError(f"{self.path / META} gives column {name!r} an unknown dtype {dtype!r}.")
            cols.append(_Column(_column_key(name), self.path / FRAMES / f"{name}.memmap", tuple(shape), tdtype))
        return cols

    def _attach_frames(self) -> None:
        """Map every column's file; the writer maps the whole capacity, a reader the committed rows only.

        The frame layout comes from ``meta.json`` (``row_schema``, ``max_frames``) alone, so no other
        metadata file has to survive a crash.
        """
        n, cap = self.meta.num_frames, self.meta.max_frames
        cols = self._columns()
        if n and not cols:
            raise StoreError(f"{self.path / META} commits {n} frames but has no row_schema: corrupted meta.json.")
        problems = []
        if n and not (self.path / FRAMES).is_dir():
            problems.append(f"the directory {FRAMES}/ is missing")
        for c in cols if not problems else ():
            name = c.file.relative_to(self.path)
            if not c.file.exists():
                if n:
                    problems.append(f"{name} is missing")
                continue
            rows = c.file.stat().st_size // c.row_bytes
            if rows < n:
                problems.append(f"{name} holds {rows} whole rows but meta.json commits {n} (truncated)")
        if problems:
            raise StoreError(
                f"the frames of {self.path} are damaged: " + "; ".join(problems) + ". Every committed frame is "
                "needed: restore these files from a backup, or re-collect into a new store (the other frame "
                "files and meta.json are untouched)."
            )
        if not cols or (not n and not self.writable):
            self._frames = None
        else:
            self._frames = self._map(cols, cap if self.writable else n)
        self._storage = self._buffer = None

    def _map(self, cols: list[_Column], rows: int):
        from tensordict import TensorDict

        self._mmaps = {}
        data = {}
        for c in cols:
            if self.writable:
                want = rows * c.row_bytes
                if not c.file.exists():
                    # sparse: blocks are reserved per episode by _reserve
                    atomic_write(c.file, lambda f: f.truncate(want))
                elif c.file.stat().st_size < want:  # committed rows are intact (checked): extend the tail
                    os.truncate(c.file, want)
            if rows == 0:
                data[c.key] = torch.empty((0, *c.shape), dtype=c.dtype)
                continue
            with open(c.file, "r+b" if self.writable else "rb") as f:
                # ACCESS_COPY: a reader's mapping is private, so nothing it does reaches the file
                mm = mmap.mmap(
                    f.fileno(), rows * c.row_bytes, access=mmap.ACCESS_WRITE if self.writable else mmap.ACCESS_COPY
                )
            self._mmaps[_key_name(c.key)] = mm
            data[c.key] = torch.frombuffer(mm, dtype=c.dtype).view(rows, *c.shape)
        return TensorDict(data, batch_size=[rows])

    def _check_rows(self) -> None:
        """The ``episode``/``step`` columns must spell out meta.json's episode table."""
        n = self.meta.num_frames
        if not n:
            return
        starts, lengths = self.episode_bounds()
        ids = torch.tensor([e.id for e in self.meta.episodes], dtype=torch.int64)
        want_ep = torch.repeat_interleave(ids, lengths)
        want_step = torch.arange(n) - torch.repeat_interleave(starts, lengths)
        have_ep, have_step = self.column(keys.EPISODE), self.column(keys.STEP)
        bad = (have_ep != want_ep) | (have_step != want_step)
        if bad.any():
            r = int(bad.nonzero()[0])
            raise StoreError(
                f"meta.json of {self.path} disagrees with its frames: row {r} should be step {int(want_step[r])} of "
                f"episode {int(want_ep[r])}, the frames hold step {int(have_step[r])} of episode {int(have_ep[r])} "
                f"({int(bad.sum())} of {n} committed rows disagree). meta.json was edited or comes from another "
                "store; the frames are untouched: restore the store's own meta.json from a backup."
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

        On any error the store and this object are as before the call.
        An episode with ``privileged_state`` needs the task's ``privileged_layout`` (field -> [start, stop))
        once per task; it is kept in the metadata.
        """
        self._require_writable()
        length = int(episode.batch_size[0]) if episode.batch_dims else 0
        if episode.batch_dims != 1 or length == 0:
            raise StoreError(f"an episode must be a TensorDict of batch size [L>0], got {episode.batch_size}.")
        start = self.meta.num_frames
        if start + length > self.meta.max_frames:
            raise StoreFullError(
                f"the store at {self.path} is full: {start} + {length} frames exceed its capacity of "
                f"{self.meta.max_frames} frames, which is fixed when a store is created. Write into a new store "
                "created with a larger capacity."
            )
        rows = episode.clone(False).exclude(keys.INSTRUCTION, (keys.NEXT, keys.INSTRUCTION))
        if keys.STEP not in rows.keys():
            rows.set(keys.STEP, torch.arange(length, dtype=torch.int64))
        elif not torch.equal(rows[keys.STEP].reshape(-1).long(), torch.arange(length)):
            raise StoreError(f"an episode's `{keys.STEP}` must count 0..{length - 1} (a whole episode).")
        before = copy.deepcopy(self.meta)
        try:
            ep_id = self.meta.episodes[-1].id + 1 if self.meta.episodes else 0
            tid = self.task_id(task, instruction)
            rows.set(keys.EPISODE, torch.full((length,), ep_id, dtype=torch.int64))
            rows.set(keys.TASK_ID, torch.full((length,), tid, dtype=torch.int64))
            schema = _row_schema(rows[0])
            if not self.meta.row_schema or self._frames is None:
                self.meta.row_schema = schema
                self._attach_frames()  # creates the frame files of a store's first episode
            elif schema != self.meta.row_schema:
                diff = {
                    k: (self.meta.row_schema.get(k), schema.get(k))
                    for k in set(schema) | set(self.meta.row_schema)
                    if self.meta.row_schema.get(k) != schema.get(k)
                }
                raise StoreError(f"episode layout differs from the store's (key: (store, episode)): {diff}")
            self._record_privileged_layout(rows, task, privileged_layout)
            self._reserve(start, length)
            self._frames[start : start + length] = rows
            self._flush(start, length)
            success = (
                bool(rows[keys.NEXT, keys.SUCCESS].any()) if (keys.NEXT, keys.SUCCESS) in rows.keys(True) else False
            )
            rec = EpisodeRecord(ep_id, task, start, length, seed, worker, source, success)
            self.meta.episodes.append(rec)
            self.meta.num_frames = start + length
            self.meta.action_stats.update(rows[keys.ACTION])
            if keys.PROPRIO in rows.keys():
                self.meta.proprio_stats.update(rows[keys.PROPRIO])
            self._commit()
        except BaseException:
            self.meta = before
            self._storage = self._buffer = None
            raise
        return rec

    def _reserve(self, start: int, length: int) -> None:
        """Allocate the disk blocks of rows ``start..start+length`` before writing them through the memmap.

        A memmap page written on a full filesystem kills the process with SIGBUS; with the blocks
        allocated first, a full disk is an error here and the committed episodes stay intact.
        """
        cols = self._columns()
        frames = self.path / FRAMES
        needed = length * sum(c.row_bytes for c in cols) + 2 * len(json.dumps(self.meta.to_json()))
        if shutil.disk_usage(frames).free < needed:
            raise _disk_full(frames, needed, len(self.meta.episodes))
        for c in cols:
            with open(c.file, "r+b") as f:
                try:
                    os.posix_fallocate(f.fileno(), start * c.row_bytes, length * c.row_bytes)
                except OSError as exc:
                    if exc.errno == errno.ENOSPC:
                        raise _disk_full(frames, needed, len(self.meta.episodes)) from exc
                    if exc.errno not in (errno.EOPNOTSUPP, errno.EINVAL):  # no fallocate: free-space check only
                        raise

    def _flush(self, start: int, length: int) -> None:
        for c in self._columns():
            mm = self._mmaps[_key_name(c.key)]
            lo = start * c.row_bytes // mmap.PAGESIZE * mmap.PAGESIZE
            mm.flush(lo, (start + length) * c.row_bytes - lo)

    def _record_privileged_layout(self, rows, task: str, layout: dict[str, list[int]] | None) -> None:
        if keys.PRIVILEGED_STATE not in rows.keys():
            if layout is not None:
                raise StoreError(
                    f"a privileged_layout was given for {task} but the episode has no {keys.PRIVILEGED_STATE!r}."
                )
            return
        dim = int(rows[keys.PRIVILEGED_STATE].shape[-1])
        known = (self.meta.privileged_state or {}).get("tasks", {}).get(task)
        layout = layout or known
        if layout is None:
            raise StoreError(
                f"the episode of {task} has {keys.PRIVILEGED_STATE!r} but no privileged_layout was given: "
                "pass privileged_layout=fvla_rl.envs.privileged.state_layout(task)."
            )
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

    def mark_refused(self, task: str, seed: int) -> None:
        """Remember a seed whose episode was refused as a demonstration (too short) so reruns skip it too: with
        reconfigured resets a seed replays the same demo, so retrying it would refuse it again."""
        self._require_writable()
        self.meta.refused_seeds.setdefault(task, []).append(int(seed))
        self._commit()

    def commit(self) -> None:
        """Persist metadata changes (provenance); episodes commit themselves."""
        self._require_writable()
        self._commit()

    def _commit(self) -> None:
        """``meta.json`` is the commit point and the only metadata file a commit writes."""
        try:
            atomic_write_bytes(self.path / META, json.dumps(self.meta.to_json(), indent=1).encode())
        except OSError as exc:
            if exc.errno == errno.ENOSPC:
                raise _disk_full(self.path, len(json.dumps(self.meta.to_json())), len(self.meta.episodes)) from exc
            raise StoreError(f"cannot commit {self.path / META} ({exc.strerror}).") from exc
        self._storage = self._buffer = None

    def _require_writable(self) -> None:
        if not self.writable:
            raise StoreError(f"the store at {self.path} was opened read-only; open it with writable=True.")

    # ------------------------------------------------------------------ reading
    def __len__(self) -> int:
        return len(self.meta.episodes)

    @property
    def num_frames(self) -> int:
        return self.meta.num_frames

    def _rows(self):
        """The committed rows as one TensorDict ``[num_frames]`` of plain-tensor views."""
        if self._frames is None:
            raise StoreError(f"the store at {self.path} holds no frames yet.")
        return self._frames[: self.meta.num_frames]

    def column(self, key: str) -> torch.Tensor:
        """The committed rows ``[num_frames, ...]`` of one column: a plain-tensor view of the memmap (do not write)."""
        name = _key_name(key)
        if name not in self.meta.row_schema:
            raise StoreError(
                f"the store at {self.path} has no column {name!r}"
                + (f"; its columns: {sorted(self.meta.row_schema)}." if self.meta.row_schema else " (no frames yet).")
            )
        if self._frames is None:
            shape, dtype = self.meta.row_schema[name]
            return torch.empty((0, *shape), dtype=getattr(torch, dtype))
        return self._frames.get(key)[: self.meta.num_frames]

    def episode(self, index: int):
        """Rows of the ``index``-th episode, as a TensorDict ``[L]`` (memory-mapped)."""
        rec = self.meta.episodes[index]
        return self._rows()[rec.start : rec.start + rec.length]

    def episode_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(start, length) per episode, int64 tensors ``[E]``."""
        starts = torch.tensor([e.start for e in self.meta.episodes], dtype=torch.int64)
        lengths = torch.tensor([e.length for e in self.meta.episodes], dtype=torch.int64)
        return starts, lengths

    def episode_start_by_id(self) -> torch.Tensor:
        """The first storage row of each episode, indexed by episode id: int64 ``[max id + 1]`` (0 for an id no
        episode has). A frame's row is ``episode_start_by_id()[episode] + step``."""
        starts = torch.zeros(max((e.id for e in self.meta.episodes), default=-1) + 1, dtype=torch.int64)
        for e in self.meta.episodes:
            starts[e.id] = e.start
        return starts

    # columns that name where an episode sits, not what it holds: the order episodes arrived in decides them
    _PLACEMENT = (keys.EPISODE, keys.TASK_ID)

    def digest(self) -> dict[str, str]:
        """A content fingerprint: per column (and ``"all"``) the first 16 hex digits of a SHA-256 over the episodes'
        rows, the episodes taken in (task, seed, source) order with their length and success. Two stores that hold the
        same demos with the same bytes have the same digest, whatever order their workers committed them in (episode
        ids and task ids are left out: they record that order). Another digest on the same seeds says which column
        differs: the pixels of a renderer that rounds otherwise, the states of another physics build."""
        import hashlib

        columns = sorted(c for c in self.meta.row_schema if c not in self._PLACEMENT)
        hashes = {c: hashlib.sha256() for c in columns}
        episodes = hashlib.sha256()
        order = sorted(self.meta.episodes, key=lambda e: (e.task, -1 if e.seed is None else e.seed, e.source, e.id))
        data = {c: self.column(_column_key(c)).numpy() for c in columns} if self.meta.num_frames else {}
        for e in order:
            episodes.update(f"{e.task}|{e.seed}|{e.source}|{e.length}|{int(e.success)};".encode())
            for c, rows in data.items():
                hashes[c].update(rows[e.start : e.start + e.length].tobytes())
        combined = hashlib.sha256(episodes.digest())
        for c in columns:
            combined.update(c.encode() + hashes[c].digest())
        return {"episodes": episodes.hexdigest()[:16], **{c: h.hexdigest()[:16] for c, h in hashes.items()}} | {
            "all": combined.hexdigest()[:16]
        }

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
        return self.column(keys.PRIVILEGED_STATE)[rows].clone()

    def seeds_done(self) -> set[tuple[str, int]]:
        return {(e.task, e.seed) for e in self.meta.episodes if e.seed is not None}

    @property
    def storage(self):
        """A TorchRL ``TensorStorage`` over the committed rows (for TorchRL samplers and buffers)."""
        if self._storage is None:
            from torchrl.data import TensorStorage

            self._storage = TensorStorage(self._rows()) if self.meta.num_frames else TensorStorage(None, max_size=1)
        return self._storage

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
        disk = (
            sum(f.stat().st_blocks * 512 for f in (self.path / FRAMES).rglob("*") if f.is_file())
            if (self.path / FRAMES).exists()
            else 0
        )
        return {
            "path": str(self.path),
            "episodes": len(self.meta.episodes),
            "frames": self.meta.num_frames,
            "resolution": self.meta.resolution,
            "control_mode": self.meta.control_mode,
            "control_freq": self.meta.control_freq,
            "max_frames": self.meta.max_frames,
            "render": self.meta.render,
            "disk_bytes": disk,
            "tasks": per_task,
            "failed_seeds": sum(len(s) for s in self.meta.failed_seeds.values()),
            "refused_seeds": sum(len(s) for s in self.meta.refused_seeds.values()),
        }


def _refuse_file(path: Path) -> None:
    if path.exists() and not path.is_dir():
        raise StoreError(f"{path} is a file, not a store directory: choose a directory path for the store.")


def _read_meta(meta_file: Path) -> StoreMeta:
    try:
        meta = StoreMeta.from_json(json.loads(meta_file.read_text()))
    except (json.JSONDecodeError, TypeError, KeyError, ValueError) as exc:
        raise StoreError(
            f"{meta_file} is corrupted ({type(exc).__name__}: {exc}). The frames may be intact; "
            "restore meta.json from a backup, or re-collect into a new store."
        ) from exc
    if meta.format_version != FORMAT_VERSION:
        raise StoreError(
            f"{meta_file.parent} has store format {meta.format_version}, this fvla_rl reads {FORMAT_VERSION}."
        )
    end = 0
    for e in meta.episodes:
        if e.start != end or e.length <= 0:
            raise StoreError(
                f"{meta_file} is inconsistent: episode {e.id} starts at {e.start} (length {e.length}) but the "
                f"previous episodes end at {end}. Restore meta.json or re-collect."
            )
        end += e.length
    if end != meta.num_frames:
        raise StoreError(
            f"{meta_file} is inconsistent: episodes hold {end} frames but num_frames is {meta.num_frames}. "
            "Restore meta.json or re-collect."
        )
    if meta.num_frames > meta.max_frames:
        raise StoreError(f"{meta_file} is inconsistent: num_frames {meta.num_frames} > max_frames {meta.max_frames}.")
    return meta


def _acquire_writer_lock(path: Path):
    """Exclusive ``flock`` on ``<store>/writer.lock``, holding the writer's pid; the writability check too."""
    lock = path / LOCK
    try:
        return lock_file(lock, note=f"{os.getpid()}\n")
    except LockHeld as held:
        raise StoreError(
            f"the store at {path} is being written by process {held.holder or 'unknown'} (lock {lock}): a store has "
            "one writer at a time. Wait for that process to finish (or stop it), or write into another store; readers "
            "need no lock."
        ) from None
    except OSError as exc:
        raise StoreError(
            f"the store at {path} cannot be written ({exc.strerror}): open it read-only to read it, or copy it "
            "to a writable location to add to it."
        ) from exc


def format_summary(summary: dict) -> str:
    lines = [
        f"store {summary['path']}: {summary['episodes']} episodes, {summary['frames']} frames, "
        f"{summary['resolution']}x{summary['resolution']} x2 views, control {summary['control_mode']}"
        + (f" @ {summary['control_freq']:g} Hz" if summary.get("control_freq") else "")
        + f", {summary['disk_bytes'] / 2**20:.1f} MiB on disk (capacity {summary['max_frames']} frames)",
        "render: "
        + (
            f"{summary['render']['render_backend']}, lite wrist camera "
            f"{'on' if summary['render']['lite_wrist_camera'] else 'off'}"
            if summary.get("render")
            else "not recorded"
        ),
        f"{'task':<22}{'episodes':>9}{'frames':>9}{'mean len':>10}{'success':>9}  source",
    ]
    for task, t in sorted(summary["tasks"].items()):
        lines.append(
            f"{task:<22}{t['episodes']:>9}{t['frames']:>9}{t['mean_length']:>10.1f}"
            f"{t['success'] / max(t['episodes'], 1):>9.0%}  {','.join(t['sources'])}"
        )
    if summary.get("failed_seeds") or summary.get("refused_seeds"):
        lines.append(
            f"seeds without an episode: {summary.get('failed_seeds', 0)} failed (planner or conversion), "
            f"{summary.get('refused_seeds', 0)} refused (solved within their first frames, meta.json refused_seeds)"
        )
    return "\n".join(lines)


def as_numpy_video(pixels: torch.Tensor) -> np.ndarray:
    """``[L, V, 3, R, R]`` uint8 -> ``[L, R, V*R, 3]`` (views side by side), RGB."""
    L, V, C, R, _ = pixels.shape
    return pixels.permute(0, 3, 1, 4, 2).reshape(L, R, V * R, C).contiguous().numpy()
