"""Latent cache of the frozen tokenizer (design "latent cache"), its episode-store side, and the
on-disk window cache it shares with the teacher-embedding cache (:mod:`fvla_rl.data.teacher_cache`).

Because the VAE is frozen, the tokens of each clip window are computed once and stored on disk
next to the episode store; pretraining then reads ``clip_tokens [B, N, C]`` and
``recon_target [B, N_t, C]`` instead of pixels. The cache directory is keyed by
:func:`cache_fingerprint` (the tokenizer's fingerprint - weights, clip length, target frame - and
the frame-index strategy): a changed tokenizer opens another, empty, cache.

Layout (:class:`WindowCache`)::

    <store>/latents/latents-<fingerprint>/meta.json          fingerprint, dtype, shapes, shards (rows, bytes), info
    <store>/latents/latents-<fingerprint>/ids.pt             window ids, int64 [W]
    <store>/latents/latents-<fingerprint>/shard-00000.pt     {"clip_tokens": [w, N, C], "recon_target": [w, N_t, C]}

A window id is the storage row of the window's first frame. :func:`build_store_cache` tokenizes
the starts ``window_starts(store, stride=cache_stride)``: every ``cache_stride``-th frame of each
episode from its first, the last frames included (``ceil(length / cache_stride)`` starts per episode;
frames past the end are padded as :mod:`fvla_rl.data.clips` pads them). Its ``info`` in ``meta.json``
records the stride, the store's frame count and the tokenizer's source. :class:`CachedClipSampler`
snaps the sampler's starts down to that grid. Shards are loaded with ``mmap=True``, so a lookup reads
only the rows it needs. Nothing here imports a model: the tokenizer is passed in.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import shutil
from pathlib import Path
from typing import Iterable, Sequence

import torch

from fvla_rl import keys
from fvla_rl.atomic import atomic_write, atomic_write_json, fsync_dir
from fvla_rl.data.clips import ClipSampler, frame_offsets, window_starts
from fvla_rl.data.store import EpisodeStore

log = logging.getLogger(__name__)


class CacheError(RuntimeError):
    """A window cache on disk that is damaged (missing or truncated files, shapes that disagree with its meta)."""


class WindowCache:
    """Named tensors of clip windows on disk, keyed by a fingerprint; window ids are caller-defined int64s.

    The one on-disk format of :class:`LatentCache` (tokens of the frozen tokenizer) and
    :class:`fvla_rl.data.teacher_cache.TeacherCache` (M_f of the frozen teacher)::

        <root>/<PREFIX><fingerprint>/meta.json        fingerprint, dtype, shapes {key: [...]},
                                                      shards [{file, rows, bytes}], windows, info
        <root>/<PREFIX><fingerprint>/ids.pt           window ids, int64 [W]
        <root>/<PREFIX><fingerprint>/shard-00000.pt   {key: [w, *shape]} for every key of ``shapes``

    A build writes ``<dir>.partial/`` (every file atomically) and renames it into place last, so a
    kill at any instant leaves no cache or a complete one; a rerun starts the build again. Opening
    (:attr:`meta`) checks every file named by ``meta.json`` against its recorded size, loading a shard
    checks its shapes, and a damaged cache is a :class:`CacheError` that says to delete and rebuild it.
    Readers never write.
    """

    PREFIX = ""
    KIND = "window cache"
    REBUILD = "rebuild it"  # what a damaged-cache error tells the user to do after deleting it

    def __init__(self, root: str | Path, fingerprint: str, dtype: torch.dtype = torch.float16):
        self.root, self.fingerprint, self.dtype = Path(root), fingerprint, dtype
        self.path = self.root / f"{self.PREFIX}{fingerprint}"
        self._index: dict[int, tuple[int, int]] | None = None
        self._shards: dict[int, dict[str, torch.Tensor]] = {}
        self._meta: dict | None = None

    @property
    def exists(self) -> bool:
        """A cache of this fingerprint is on disk (complete, or damaged: :attr:`meta` then says so)."""
        meta = self.path / "meta.json"
        if not meta.exists():
            return False
        try:
            return json.loads(meta.read_text()).get("fingerprint") == self.fingerprint
        except (OSError, json.JSONDecodeError, AttributeError):
            return True

    def damaged(self, why: str) -> CacheError:
        return CacheError(
            f"the {self.KIND} at {self.path} is damaged ({why}): delete it (`rm -r {self.path}`) and {self.REBUILD}."
        )

    @property
    def meta(self) -> dict:
        """``meta.json`` (fingerprint, dtype, shapes, shards, windows, the builder's ``info``), checked against the
        files."""
        if self._meta is None:
            if not self.exists:
                raise FileNotFoundError(f"no {self.KIND} {self.fingerprint} at {self.path}: build it first")
            try:
                meta = json.loads((self.path / "meta.json").read_text())
                shards, windows = meta["shards"], int(meta["windows"])
            except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
                raise self.damaged(f"meta.json unreadable: {e}") from None
            for f in [{"file": "ids.pt"}, *shards]:
                path = self.path / f["file"]
                if not path.is_file():
                    raise self.damaged(f"{f['file']} is missing")
                if "bytes" in f and path.stat().st_size != f["bytes"]:
                    raise self.damaged(f"{f['file']} has {path.stat().st_size} bytes, meta.json records {f['bytes']}")
            if sum(s["rows"] for s in shards) != windows:
                raise self.damaged(
                    f"its shards hold {sum(s['rows'] for s in shards)} rows, meta.json records {windows} windows"
                )
            self._meta = meta
        return self._meta

    @property
    def info(self) -> dict:
        return self.meta.get("info", {})

    def __len__(self) -> int:
        return len(self.index)

    def write(
        self,
        batches: Iterable[tuple[torch.Tensor, dict[str, torch.Tensor]]],
        shard_size: int = 4096,
        info: dict | None = None,
        total: int | None = None,
    ) -> int:
        """Write ``(window_ids [B], {key: [B, ...]})`` batches as this cache (replacing any old one); returns the window
        count.

        ``total`` (the number of windows to come, when known) lets the first batch check the free disk space.
        """
        tmp = self.path.with_name(self.path.name + ".partial")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        all_ids, buf, shards, shapes, pending = [], {}, [], {}, 0

        def flush():
            if not pending:
                return
            shard = {k: torch.cat(v).to(self.dtype).contiguous() for k, v in buf.items()}
            name = f"shard-{len(shards):05d}.pt"
            atomic_write(tmp / name, lambda f: torch.save(shard, f))
            shards.append(
                {"file": name, "rows": next(iter(shard.values())).shape[0], "bytes": (tmp / name).stat().st_size}
            )
            buf.clear()

        for ids, tensors in batches:
            if not shapes:
                shapes = {k: list(v.shape[1:]) for k, v in tensors.items()}
                if total is not None:
                    _check_free_space(
                        tmp, total * sum(math.prod(s) for s in shapes.values()) * self.dtype.itemsize, self
                    )
            for k, v in tensors.items():
                buf.setdefault(k, []).append(v.detach().cpu())
            all_ids.append(torch.as_tensor(ids, dtype=torch.int64).reshape(-1))
            pending += all_ids[-1].numel()
            if pending >= shard_size:
                flush()
                pending = 0
        flush()
        ids = torch.cat(all_ids) if all_ids else torch.zeros(0, dtype=torch.int64)
        if ids.unique().numel() != ids.numel():
            raise ValueError(f"window ids passed to {type(self).__name__} must be unique")
        atomic_write(tmp / "ids.pt", lambda f: torch.save(ids, f))
        meta = {
            "fingerprint": self.fingerprint,
            "dtype": str(self.dtype).removeprefix("torch."),
            "shards": shards,
            "shapes": shapes,
            "windows": int(ids.numel()),
            "info": info or {},
        }
        atomic_write_json(tmp / "meta.json", meta)
        shutil.rmtree(self.path, ignore_errors=True)
        tmp.rename(self.path)  # the commit point: a cache is either complete or absent
        fsync_dir(self.root)
        self._index, self._shards, self._meta = None, {}, None
        return int(ids.numel())

    @property
    def index(self) -> dict[int, tuple[int, int]]:
        if self._index is None:
            meta = self.meta
            try:
                ids = torch.load(self.path / "ids.pt").tolist()
            except Exception as e:  # a corrupt zip/pickle raises several types
                raise self.damaged(f"ids.pt unreadable: {e}") from None
            if len(ids) != meta["windows"]:
                raise self.damaged(f"ids.pt holds {len(ids)} ids, meta.json records {meta['windows']} windows")
            rows = [(s, r) for s, shard in enumerate(meta["shards"]) for r in range(shard["rows"])]
            self._index = dict(zip(ids, rows))
            self._files = [shard["file"] for shard in meta["shards"]]
        return self._index

    def _shard(self, s: int) -> dict[str, torch.Tensor]:
        if s not in self._shards:
            meta = self.meta
            try:
                shard = torch.load(self.path / self._files[s], mmap=True)
            except Exception as e:
                raise self.damaged(f"{self._files[s]} unreadable: {e}") from None
            for key, shape in meta["shapes"].items():
                t = shard.get(key) if isinstance(shard, dict) else None
                want = [meta["shards"][s]["rows"], *shape]
                if t is None or list(t.shape) != want:
                    raise self.damaged(
                        f"{self._files[s]}: {key} is {None if t is None else list(t.shape)}, meta.json records {want}"
                    )
            self._shards[s] = shard
        return self._shards[s]

    def __contains__(self, wid: int) -> bool:
        return int(wid) in self.index

    def missing(self, window_ids: torch.Tensor) -> list[int]:
        """The ids of ``window_ids`` that are not in the cache."""
        idx = self.index
        return [w for w in torch.as_tensor(window_ids).reshape(-1).tolist() if w not in idx]

    def get(self, window_ids: torch.Tensor, fields: Sequence[str] | None = None):
        """``window_ids [B]`` -> TensorDict of the stored ``fields`` (None: all, e.g. ``clip_tokens [B, N, C]``), as
        float32."""
        from tensordict import TensorDict

        idx = self.index
        try:
            locs = [idx[int(w)] for w in torch.as_tensor(window_ids).reshape(-1).tolist()]
        except KeyError as e:
            stride = f" (built with cache_stride={self.info['stride']})" if "stride" in self.info else ""
            raise KeyError(f"window id {e.args[0]} is not in the {self.KIND} {self.path}{stride}") from None
        out = {
            key: torch.stack([self._shard(s)[key][r] for s, r in locs]).float()
            for key in (fields or self.meta["shapes"])
        }
        return TensorDict(out, batch_size=[len(locs)])

    def ids(self) -> torch.Tensor:
        """Every window id of the cache, in storage order ``[W]``."""
        return torch.tensor(list(self.index), dtype=torch.int64)


def _check_free_space(path: Path, needed: int, cache: WindowCache) -> None:
    free = shutil.disk_usage(path).free
    if free < needed * 1.05:
        raise CacheError(
            f"disk full: the {cache.KIND} {cache.path} needs {needed / 2**20:.1f} MiB, {free / 2**20:.1f} MiB are free "
            f"at {path}; free some space and rerun."
        )


class LatentCache(WindowCache):
    """Tokens of clip windows (``clip_tokens [w, N, C]``, ``recon_target [w, N_t, C]``), keyed by a tokenizer
    fingerprint."""

    PREFIX = "latents-"
    KIND = "latent cache"
    REBUILD = "rebuild it with `fvla tokenizer`"

    def build(
        self,
        batches: Iterable[tuple[torch.Tensor, torch.Tensor]],
        tokenizer,
        shard_size: int = 4096,
        info: dict | None = None,
        total: int | None = None,
    ) -> int:
        """Tokenize ``(window_ids [B], clip_pixels [B, T, V, 3, R, R] uint8)`` batches and write the cache.

        Returns the number of windows written. The cache's fingerprint must be the tokenizer's, optionally
        followed by a suffix (e.g. the frame-strategy hash of :func:`cache_fingerprint`). ``info`` (JSON)
        is kept in ``meta.json``.
        """
        if not self.fingerprint.startswith(tokenizer.fingerprint()):
            raise ValueError(
                "the tokenizer's fingerprint differs from this cache's: open LatentCache(root, tokenizer.fingerprint())"
            )

        def tokenized():
            for ids, clip_pixels in batches:
                tokens, target = tokenizer(clip_pixels)
                yield ids, {keys.CLIP_TOKENS: tokens, keys.RECON_TARGET: target}

        return self.write(tokenized(), shard_size, info, total)


def cache_fingerprint(tokenizer, frame_offsets: torch.Tensor | Sequence[int]) -> str:
    """Tokenizer fingerprint + the sampler's frame-index strategy (both change what a window's tokens are)."""
    offsets = "-".join(str(int(o)) for o in torch.as_tensor(frame_offsets).tolist())
    return f"{tokenizer.fingerprint()}-{hashlib.sha256(offsets.encode()).hexdigest()[:8]}"


def rebuild_command(store: EpisodeStore, stride: int) -> str:
    return f"fvla tokenizer store={store.path} cache_stride={stride}"


def build_store_cache(
    store: EpisodeStore,
    sampler: ClipSampler,
    tokenizer,
    stride: int = 1,
    batch_size: int = 32,
    root: str | Path | None = None,
    dtype: torch.dtype = torch.float16,
    info: dict | None = None,
    progress: bool = False,
) -> tuple[LatentCache, bool]:
    """Tokenize the windows ``window_starts(store, stride=stride)`` into ``<store>/latents/latents-<fingerprint>``.

    Pixels come from ``sampler.gather`` (a pixel-returning :class:`~fvla_rl.data.clips.ClipSampler`; its
    frame strategy is part of the fingerprint). An existing cache of that fingerprint is reused only
    if it holds every one of those windows in ``dtype`` (a stride-1 cache serves stride 2 or 4);
    otherwise (a finer stride, a grown store, another dtype) it is rebuilt. Returns ``(cache, built)``.
    ``info`` is stored in ``meta.json`` with ``stride`` and ``store_frames`` (and the tokenizer's
    ``weights_fingerprint`` when it has one, for :func:`prune_replaced_caches`).
    """
    cache = LatentCache(
        Path(root) if root is not None else Path(store.path) / "latents",
        cache_fingerprint(tokenizer, sampler.offsets),
        dtype,
    )
    rows = window_starts(store, stride=stride)
    if cache.exists:
        try:
            have, missing = getattr(torch, cache.meta["dtype"]), cache.missing(rows)
        except CacheError as e:  # the builder replaces a damaged cache; readers refuse it
            why = str(e)
        else:
            if not missing and have == dtype:
                return cache, False
            why = (
                f"it holds {have} tokens, {dtype} were asked for"
                if not missing
                else f"it was built with cache_stride={cache.info.get('stride')} over {cache.info.get('store_frames')} "
                f"frames and lacks {len(missing)} of the {rows.numel()} windows of stride {stride}"
            )
        log.warning("rebuilding the latent cache %s: %s", cache.path, why)
    info = {
        "stride": stride,
        "store_frames": store.num_frames,
        **(
            {"weights_fingerprint": tokenizer.weights_fingerprint()}
            if hasattr(tokenizer, "weights_fingerprint")
            else {}
        ),
        **(info or {}),
    }

    def batches():
        from tqdm.auto import tqdm

        with tqdm(
            total=rows.numel(), desc="latent cache", unit="clip", disable=not progress, dynamic_ncols=True
        ) as bar:
            for i in range(0, rows.numel(), batch_size):
                ids = rows[i : i + batch_size]
                yield ids, sampler.gather(ids)[keys.CLIP_PIXELS]
                bar.update(int(ids.numel()))

    cache.build(batches(), tokenizer, info=info, total=rows.numel())
    return cache, True


def prune_replaced_caches(cache: LatentCache) -> list[Path]:
    """Delete the caches under ``cache.root`` built from the same tokenizer directory by other weights.

    Those weights were overwritten (a refit), so nothing can use their caches again. Caches of other
    tokenizer directories, and of these weights with other options (frame strategy, target frame),
    stay: they are still valid. The directory and weights come from each cache's ``info``
    (``tokenizer_dir``, ``weights_fingerprint``); caches without them are kept.
    """
    mine = cache.info
    if not mine.get("tokenizer_dir") or not mine.get("weights_fingerprint"):
        return []
    removed = []
    for p in sorted(cache.root.glob("latents-*")):
        try:
            other = json.loads((p / "meta.json").read_text()).get("info", {})
        except (OSError, json.JSONDecodeError):
            continue
        if (
            p != cache.path
            and other.get("tokenizer_dir") == mine["tokenizer_dir"]
            and other.get("weights_fingerprint") not in (None, mine["weights_fingerprint"])
        ):
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
    return removed


class CachedClipSampler:
    """Clip batches with ``clip_tokens`` / ``recon_target`` from a :class:`LatentCache` instead of pixels.

    Window starts drawn by ``sampler`` (build it with ``pixels=False``; its ``episodes`` selection
    holds) are snapped down to their episode's ``stride`` grid, so every window is in the cache;
    chunk, masks, proprio and instruction come from the store for the snapped start. ``stride``
    defaults to the stride the cache was built with (``info["stride"]``). The sampler checks up front
    that the cache holds every window it can draw, and says how to rebuild it when not.
    """

    def __init__(self, sampler: ClipSampler, cache: LatentCache, store: EpisodeStore, stride: int | None = None):
        built = cache.info.get("stride")
        stride = stride if stride is not None else built
        if stride is None:
            raise ValueError(
                f"the latent cache {cache.path} does not record its stride: "
                "pass stride= (the cache_stride it was built with)."
            )
        self.sampler, self.cache, self.stride = sampler, cache, int(stride)
        self._episode_start = store.episode_start_by_id()
        self._episode = store.column(keys.EPISODE)
        grid = window_starts(store, sampler.episodes, self.stride)
        missing = cache.missing(grid)
        if missing:
            raise KeyError(
                f"the latent cache {cache.path} was built with cache_stride={built} over "
                f"{cache.info.get('store_frames', '?')} frames and lacks {len(missing)} of the {grid.numel()} windows "
                f"this sampler draws (stride {self.stride}, {len(sampler.episodes)} episodes; "
                f"first missing window id {missing[0]}): "
                f"the stride is finer or the store grew since. Rebuild it: `{rebuild_command(store, self.stride)}`."
            )

    def snap(self, starts: torch.Tensor) -> torch.Tensor:
        ep_start = self._episode_start[self._episode[starts]]
        return ep_start + (starts - ep_start) // self.stride * self.stride

    def sample(self, n: int | None = None):
        starts = self.snap(self.sampler.sample_starts(n))
        td = self.sampler.gather(starts)
        return td.update(self.cache.get(starts))

    def __iter__(self):
        while True:
            yield self.sample()


def store_latent_cache(
    store: EpisodeStore, tokenizer, horizon: int, frames: int | None, tokenizer_dir: str | None = None
) -> LatentCache:
    """The store's latent cache of ``tokenizer`` for this frame strategy; refuses, with the command that builds it, when
    absent. ``tokenizer_dir``: where ``tokenizer`` was loaded from; when it is not the store's own fitted one (another
    store's, in a mixture), the command caches this store with it instead of fitting a new one."""
    root = Path(store.path) / "latents"
    cache = LatentCache(root, cache_fingerprint(tokenizer, frame_offsets(horizon, frames)))
    if not cache.exists:
        own = (
            tokenizer_dir is None
            or Path(tokenizer_dir).resolve() == (Path(store.path) / "tokenizer" / "compact").resolve()
        )
        # preset=wan2.2 is the stage's "load pretrained_path, fit nothing" path; it loads a fitted compact VAE too
        reuse = "" if own else f" preset=wan2.2 pretrained_path={tokenizer_dir}"
        encoding = tokenizer.encoding
        raise FileNotFoundError(
            f"no latent cache of this tokenizer (horizon {horizon}, frames {frames}, encoding {encoding}) under "
            f"{root}: build it with `fvla tokenizer store={store.path}{reuse} horizon={horizon}"
            + (f" frames={frames}" if frames else "")
            + (f" encoding={encoding}" if encoding != "clip" else "")
            + "`, or train with tokens=pixels (VAE in the loop)."
        )
    return cache


def make_clip_source(
    store: EpisodeStore,
    tokenizer,
    episodes,
    batch_size: int,
    horizon: int,
    frames: int | None,
    tokens: str = "cache",
    generator: torch.Generator | None = None,
    pixels: bool = False,
    cache: WindowCache | None = None,
    tokenizer_dir: str | None = None,
    stride: int | None = None,
):
    """Clip batches of ``episodes`` for a training stage: ``tokens="cache"`` reads ``clip_tokens`` /
    ``recon_target`` from the store's latent cache of ``tokenizer`` (refusing, with the command that builds
    it, when there is none), or what ``cache`` holds instead (e.g. a
    :class:`~fvla_rl.data.teacher_cache.TeacherCache`: ``teacher_embedding``, same windows);
    ``tokens="pixels"`` returns ``clip_pixels`` for a tokenizer in the loop; ``tokens="none"`` neither (e.g.
    the student of the wo/ JVPM baseline). ``pixels=True`` also gathers the frames (the student's current views).
    ``tokenizer_dir``: see :func:`store_latent_cache`. ``stride``: windows start every ``stride`` frames of each episode
    (None: the cache's stride with ``tokens="cache"``, every frame otherwise); a cache must hold that grid. The same
    stride and generator give the same windows whatever ``tokens`` is (the w/ and wo/ JVPM students')."""
    if tokens == "cache":
        cache = cache if cache is not None else store_latent_cache(store, tokenizer, horizon, frames, tokenizer_dir)
        stride = stride or cache.info.get("stride") or 1
    sampler = ClipSampler(
        store,
        batch_size=batch_size,
        horizon=horizon,
        frames=frames,
        pixels=pixels or tokens == "pixels",
        generator=generator,
        episodes=episodes,
        stride=stride or 1,
        clip_pixels=tokens == "pixels",
    )
    if tokens in ("pixels", "none"):
        return sampler
    return CachedClipSampler(sampler, cache, store, stride)
