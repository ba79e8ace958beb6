"""Latent cache of the frozen tokenizer (design "latent cache"), and its episode-store side.

Because the VAE is frozen, the tokens of each clip window are computed once and stored on disk
next to the episode store; pretraining then reads ``clip_tokens [B, N, C]`` and
``recon_target [B, N_t, C]`` instead of pixels. The cache directory is keyed by
:func:`cache_fingerprint` (the tokenizer's fingerprint - weights, clip length, target frame - and
the frame-index strategy): a changed tokenizer opens another, empty, cache.

Layout::

    <store>/latents/latents-<fingerprint>/meta.json          fingerprint, dtype, shapes, shards, info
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
import shutil
from pathlib import Path
from typing import Iterable, Sequence

import torch

from fvla_rl import keys
from fvla_rl.data.clips import ClipSampler, window_starts
from fvla_rl.data.store import EpisodeStore

log = logging.getLogger(__name__)


class LatentCache:
    """Tokens of clip windows on disk, keyed by a tokenizer fingerprint. Window ids are caller-defined int64s."""

    def __init__(self, root: str | Path, fingerprint: str, dtype: torch.dtype = torch.float16):
        self.root, self.fingerprint, self.dtype = Path(root), fingerprint, dtype
        self.path = self.root / f"latents-{fingerprint}"
        self._index: dict[int, tuple[int, int]] | None = None
        self._shards: dict[int, dict[str, torch.Tensor]] = {}
        self._meta: dict | None = None

    @property
    def exists(self) -> bool:
        meta = self.path / "meta.json"
        return meta.exists() and json.loads(meta.read_text()).get("fingerprint") == self.fingerprint

    @property
    def meta(self) -> dict:
        """``meta.json``: fingerprint, dtype, shapes, shards, windows and the builder's ``info``."""
        if self._meta is None:
            if not self.exists:
                raise FileNotFoundError(f"no latent cache for tokenizer {self.fingerprint} at {self.path}: build it first")
            self._meta = json.loads((self.path / "meta.json").read_text())
        return self._meta

    @property
    def info(self) -> dict:
        return self.meta.get("info", {})

    def __len__(self) -> int:
        return len(self.index)

    def build(self, batches: Iterable[tuple[torch.Tensor, torch.Tensor]], tokenizer, shard_size: int = 4096,
              info: dict | None = None) -> int:
        """Tokenize ``(window_ids [B], clip_pixels [B, T, V, 3, R, R] uint8)`` batches and write the cache.

        Returns the number of windows written. The cache's fingerprint must be the tokenizer's, optionally
        followed by a suffix (e.g. the frame-strategy hash of :func:`cache_fingerprint`). ``info`` (JSON)
        is kept in ``meta.json``.
        """
        if not self.fingerprint.startswith(tokenizer.fingerprint()):
            raise ValueError("the tokenizer's fingerprint differs from this cache's: open LatentCache(root, tokenizer.fingerprint())")
        tmp = self.path.with_name(self.path.name + ".partial")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        all_ids, buf, shards, shapes = [], {keys.CLIP_TOKENS: [], keys.RECON_TARGET: []}, [], {}

        def flush():
            if not buf[keys.CLIP_TOKENS]:
                return
            shard = {k: torch.cat(v).to(self.dtype).contiguous() for k, v in buf.items()}
            name = f"shard-{len(shards):05d}.pt"
            torch.save(shard, tmp / name)
            shards.append({"file": name, "rows": shard[keys.CLIP_TOKENS].shape[0]})
            for v in buf.values():
                v.clear()

        pending = 0
        for ids, clip_pixels in batches:
            tokens, target = tokenizer(clip_pixels)
            shapes = {keys.CLIP_TOKENS: list(tokens.shape[1:]), keys.RECON_TARGET: list(target.shape[1:])}
            all_ids.append(torch.as_tensor(ids, dtype=torch.int64).reshape(-1))
            buf[keys.CLIP_TOKENS].append(tokens.cpu())
            buf[keys.RECON_TARGET].append(target.cpu())
            pending += tokens.shape[0]
            if pending >= shard_size:
                flush()
                pending = 0
        flush()
        ids = torch.cat(all_ids) if all_ids else torch.zeros(0, dtype=torch.int64)
        if ids.unique().numel() != ids.numel():
            raise ValueError("window ids passed to LatentCache.build must be unique")
        torch.save(ids, tmp / "ids.pt")
        meta = {"fingerprint": self.fingerprint, "dtype": str(self.dtype).removeprefix("torch."), "shards": shards,
                "shapes": shapes, "windows": int(ids.numel()), "info": info or {}}
        (tmp / "meta.json").write_text(json.dumps(meta, indent=1))
        shutil.rmtree(self.path, ignore_errors=True)
        tmp.rename(self.path)  # a cache is either complete or absent
        self._index, self._shards, self._meta = None, {}, None
        return int(ids.numel())

    @property
    def index(self) -> dict[int, tuple[int, int]]:
        if self._index is None:
            meta = self.meta
            ids = torch.load(self.path / "ids.pt").tolist()
            rows = [(s, r) for s, shard in enumerate(meta["shards"]) for r in range(shard["rows"])]
            self._index = dict(zip(ids, rows))
            self._files = [shard["file"] for shard in meta["shards"]]
        return self._index

    def _shard(self, s: int) -> dict[str, torch.Tensor]:
        if s not in self._shards:
            self._shards[s] = torch.load(self.path / self._files[s], mmap=True)
        return self._shards[s]

    def __contains__(self, wid: int) -> bool:
        return int(wid) in self.index

    def missing(self, window_ids: torch.Tensor) -> list[int]:
        """The ids of ``window_ids`` that are not in the cache."""
        idx = self.index
        return [w for w in torch.as_tensor(window_ids).reshape(-1).tolist() if w not in idx]

    def get(self, window_ids: torch.Tensor):
        """``window_ids [B]`` -> TensorDict with ``clip_tokens [B, N, C]`` and ``recon_target [B, N_t, C]`` (float32)."""
        from tensordict import TensorDict

        idx = self.index
        try:
            locs = [idx[int(w)] for w in torch.as_tensor(window_ids).reshape(-1).tolist()]
        except KeyError as e:
            stride = f" (built with cache_stride={self.info['stride']})" if "stride" in self.info else ""
            raise KeyError(f"window id {e.args[0]} is not in the latent cache {self.path}{stride}") from None
        out = {}
        for key in (keys.CLIP_TOKENS, keys.RECON_TARGET):
            out[key] = torch.stack([self._shard(s)[key][r] for s, r in locs]).float()
        return TensorDict(out, batch_size=[len(locs)])


def cache_fingerprint(tokenizer, frame_offsets: torch.Tensor | Sequence[int]) -> str:
    """Tokenizer fingerprint + the sampler's frame-index strategy (both change what a window's tokens are)."""
    offsets = "-".join(str(int(o)) for o in torch.as_tensor(frame_offsets).tolist())
    return f"{tokenizer.fingerprint()}-{hashlib.sha256(offsets.encode()).hexdigest()[:8]}"


def rebuild_command(store: EpisodeStore, stride: int) -> str:
    return f"fvla tokenizer store={store.path} cache_stride={stride}"


def build_store_cache(store: EpisodeStore, sampler: ClipSampler, tokenizer, stride: int = 1, batch_size: int = 32,
                      root: str | Path | None = None, dtype: torch.dtype = torch.float16, info: dict | None = None,
                      progress: bool = False) -> tuple[LatentCache, bool]:
    """Tokenize the windows ``window_starts(store, stride=stride)`` into ``<store>/latents/latents-<fingerprint>``.

    Pixels come from ``sampler.gather`` (a pixel-returning :class:`~fvla_rl.data.clips.ClipSampler`; its
    frame strategy is part of the fingerprint). An existing cache of that fingerprint is reused only
    if it holds every one of those windows in ``dtype`` (a stride-1 cache serves stride 2 or 4);
    otherwise (a finer stride, a grown store, another dtype) it is rebuilt. Returns ``(cache, built)``.
    ``info`` is stored in ``meta.json`` with ``stride`` and ``store_frames`` (and the tokenizer's
    ``weights_fingerprint`` when it has one, for :func:`prune_replaced_caches`).
    """
    cache = LatentCache(Path(root) if root is not None else Path(store.path) / "latents", cache_fingerprint(tokenizer, sampler.offsets), dtype)
    rows = window_starts(store, stride=stride)
    if cache.exists:
        have = getattr(torch, cache.meta["dtype"])
        missing = cache.missing(rows)
        if not missing and have == dtype:
            return cache, False
        log.warning("rebuilding the latent cache %s: %s", cache.path,
                    f"it holds {have} tokens, {dtype} were asked for" if not missing else
                    f"it was built with cache_stride={cache.info.get('stride')} over {cache.info.get('store_frames')} "
                    f"frames and lacks {len(missing)} of the {rows.numel()} windows of stride {stride}")
    info = {"stride": stride, "store_frames": store.num_frames, **({"weights_fingerprint": tokenizer.weights_fingerprint()}
            if hasattr(tokenizer, "weights_fingerprint") else {}), **(info or {})}

    def batches():
        from tqdm.auto import tqdm

        with tqdm(total=rows.numel(), desc="latent cache", unit="clip", disable=not progress, dynamic_ncols=True) as bar:
            for i in range(0, rows.numel(), batch_size):
                ids = rows[i : i + batch_size]
                yield ids, sampler.gather(ids)[keys.CLIP_PIXELS]
                bar.update(int(ids.numel()))

    cache.build(batches(), tokenizer, info=info)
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
        if p != cache.path and other.get("tokenizer_dir") == mine["tokenizer_dir"] and \
                other.get("weights_fingerprint") not in (None, mine["weights_fingerprint"]):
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
            raise ValueError(f"the latent cache {cache.path} does not record its stride: pass stride= (the cache_stride it was built with).")
        self.sampler, self.cache, self.stride = sampler, cache, int(stride)
        self._episode_start = torch.zeros(max(e.id for e in store.meta.episodes) + 1, dtype=torch.int64)
        for e in store.meta.episodes:
            self._episode_start[e.id] = e.start
        self._episode = store.column(keys.EPISODE)
        grid = window_starts(store, sampler.episodes, self.stride)
        missing = cache.missing(grid)
        if missing:
            raise KeyError(
                f"the latent cache {cache.path} was built with cache_stride={built} over "
                f"{cache.info.get('store_frames', '?')} frames and lacks {len(missing)} of the {grid.numel()} windows this "
                f"sampler draws (stride {self.stride}, {len(sampler.episodes)} episodes; first missing window id {missing[0]}): "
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


def make_clip_source(store: EpisodeStore, tokenizer, episodes, batch_size: int, horizon: int, frames: int | None,
                     tokens: str = "cache", generator: torch.Generator | None = None, pixels: bool = False,
                     tokenizer_dir: str | None = None):
    """Clip batches of ``episodes`` for a training stage: ``tokens="cache"`` reads ``clip_tokens`` /
    ``recon_target`` from the store's latent cache of ``tokenizer`` (refusing, with the command that builds
    it, when there is none); ``tokens="pixels"`` returns ``clip_pixels`` for a tokenizer in the loop;
    ``tokens="none"`` neither (e.g. the student of the wo/ JVPM baseline). ``pixels=True`` also gathers the
    frames (the student's current views). ``tokenizer_dir``: where ``tokenizer`` was loaded from; when it is
    not the store's own fitted one (another store's, in a mixture), the refusal gives the command that caches
    this store with it instead of fitting a new one."""
    sampler = ClipSampler(store, batch_size=batch_size, horizon=horizon, frames=frames, pixels=pixels or tokens == "pixels",
                          generator=generator, episodes=episodes)
    if tokens in ("pixels", "none"):
        return sampler
    root = Path(store.path) / "latents"
    cache = LatentCache(root, cache_fingerprint(tokenizer, sampler.offsets))
    if not cache.exists:
        own = tokenizer_dir is None or Path(tokenizer_dir).resolve() == (Path(store.path) / "tokenizer" / "compact").resolve()
        # preset=wan2.2 is the stage's "load pretrained_path, fit nothing" path; it loads a fitted compact VAE too
        reuse = "" if own else f" preset=wan2.2 pretrained_path={tokenizer_dir}"
        raise FileNotFoundError(f"no latent cache of this tokenizer (horizon {horizon}, frames {frames}) under {root}: build it "
                                f"with `fvla tokenizer store={store.path}{reuse} horizon={horizon}"
                                + (f" frames={frames}" if frames else "") + "`, or train with tokens=pixels (VAE in the loop).")
    return CachedClipSampler(sampler, cache, store)
