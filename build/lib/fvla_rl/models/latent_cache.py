"""Latent cache for the frozen tokenizer (design "latent cache"; issue section 2).

Because the VAE is frozen, the tokens of each clip window are computed once and stored on disk
next to the episode store; pretraining then reads ``clip_tokens [B, N, C]`` and
``recon_target [B, N_t, C]`` instead of pixels. The cache directory is keyed by the tokenizer's
:meth:`~fvla_rl.models.tokenizer.VideoTokenizer.fingerprint`: a changed tokenizer (other weights,
clip length or target frame) opens an empty cache, and :meth:`LatentCache.prune_stale` deletes the
others.

Layout::

    <root>/latents-<fingerprint>/meta.json          fingerprint, shapes, dtype, shard list
    <root>/latents-<fingerprint>/ids.pt             window ids, int64 [W]
    <root>/latents-<fingerprint>/shard-00000.pt     {"clip_tokens": [w, N, C], "recon_target": [w, N_t, C]}

Window ids are caller-defined int64s; :func:`window_id` packs (episode, start step) into one.
Shards are loaded with ``mmap=True``, so a lookup reads only the rows it needs.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Callable, Iterable, Sequence

import torch

from fvla_rl import keys

_STEP_BITS = 24


def window_id(episode: torch.Tensor | int, start: torch.Tensor | int):
    """Pack (episode id, first frame step) into one int64 id (steps < 2**24)."""
    return (torch.as_tensor(episode, dtype=torch.int64) << _STEP_BITS) | torch.as_tensor(start, dtype=torch.int64)


def enumerate_windows(episode_lengths: Sequence[int], clip_frames: int, stride: int, episode_ids: Sequence[int] | None = None) -> torch.Tensor:
    """Window ids of every clip start ``0, stride, 2*stride, ...`` that fits in its episode: ``[W]`` int64."""
    ids = []
    for i, length in enumerate(episode_lengths):
        ep = i if episode_ids is None else episode_ids[i]
        starts = torch.arange(0, max(length - clip_frames + 1, 0), stride)
        ids.append(window_id(ep, starts))
    return torch.cat(ids) if ids else torch.zeros(0, dtype=torch.int64)


class LatentCache:
    """Tokens of clip windows on disk, keyed by the tokenizer fingerprint."""

    def __init__(self, root: str | Path, fingerprint: str, dtype: torch.dtype = torch.float16):
        self.root, self.fingerprint, self.dtype = Path(root), fingerprint, dtype
        self.path = self.root / f"latents-{fingerprint}"
        self._index: dict[int, tuple[int, int]] | None = None
        self._shards: dict[int, dict[str, torch.Tensor]] = {}

    @property
    def exists(self) -> bool:
        meta = self.path / "meta.json"
        return meta.exists() and json.loads(meta.read_text()).get("fingerprint") == self.fingerprint

    def __len__(self) -> int:
        return len(self.index)

    def build(self, batches: Iterable[tuple[torch.Tensor, torch.Tensor]], tokenizer, shard_size: int = 4096) -> int:
        """Tokenize ``(window_ids [B], clip_pixels [B, T, V, 3, R, R] uint8)`` batches and write the cache.

        Returns the number of windows written. The cache's fingerprint must be the tokenizer's, optionally
        followed by a suffix (e.g. the frame-strategy hash of :func:`cache_fingerprint`).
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
        meta = {"fingerprint": self.fingerprint, "dtype": str(self.dtype).removeprefix("torch."), "shards": shards, "shapes": shapes, "windows": int(ids.numel())}
        (tmp / "meta.json").write_text(json.dumps(meta, indent=1))
        shutil.rmtree(self.path, ignore_errors=True)
        tmp.rename(self.path)  # a cache is either complete or absent
        self._index, self._shards = None, {}
        return int(ids.numel())

    @property
    def index(self) -> dict[int, tuple[int, int]]:
        if self._index is None:
            if not self.exists:
                raise FileNotFoundError(f"no latent cache for tokenizer {self.fingerprint} at {self.path}: build it first")
            meta = json.loads((self.path / "meta.json").read_text())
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

    def get(self, window_ids: torch.Tensor):
        """``window_ids [B]`` -> TensorDict with ``clip_tokens [B, N, C]`` and ``recon_target [B, N_t, C]`` (float32)."""
        from tensordict import TensorDict

        idx = self.index
        try:
            locs = [idx[int(w)] for w in torch.as_tensor(window_ids).reshape(-1).tolist()]
        except KeyError as e:
            raise KeyError(f"window id {e.args[0]} is not in the latent cache {self.path}") from None
        out = {}
        for key in (keys.CLIP_TOKENS, keys.RECON_TARGET):
            out[key] = torch.stack([self._shard(s)[key][r] for s, r in locs]).float()
        return TensorDict(out, batch_size=[len(locs)])

    def prune_stale(self) -> list[Path]:
        """Delete caches of other tokenizer fingerprints under ``root``; returns what was removed."""
        removed = []
        for p in self.root.glob("latents-*"):
            if p != self.path:
                shutil.rmtree(p, ignore_errors=True)
                removed.append(p)
        return removed


# --- episode-store integration (fvla_rl.data.store.EpisodeStore, fvla_rl.data.clips.ClipSampler)


def cache_fingerprint(tokenizer, frame_offsets: torch.Tensor | Sequence[int]) -> str:
    """Tokenizer fingerprint + the sampler's frame-index strategy (both change what a window's tokens are)."""
    offsets = "-".join(str(int(o)) for o in torch.as_tensor(frame_offsets).tolist())
    import hashlib

    return f"{tokenizer.fingerprint()}-{hashlib.sha256(offsets.encode()).hexdigest()[:8]}"


def store_window_starts(store, horizon: int, stride: int) -> torch.Tensor:
    """Storage rows ``[W]`` of the windows ``episode_start + k*stride`` that fit inside their episode."""
    starts, lengths = store.episode_bounds()
    rows = [s + torch.arange(0, max(int(n) - horizon + 1, 0), stride) for s, n in zip(starts.tolist(), lengths.tolist())]
    return torch.cat(rows) if rows else torch.zeros(0, dtype=torch.int64)


def build_store_cache(store, sampler, tokenizer, stride: int = 1, batch_size: int = 32, root: str | Path | None = None, dtype: torch.dtype = torch.float16, on_batch: Callable[[int], None] | None = None) -> LatentCache:
    """Tokenize every ``stride``-th window of ``store`` (pixels from ``sampler.gather``, a pixel-returning
    :class:`~fvla_rl.data.clips.ClipSampler`) into ``<store>/latents/latents-<fingerprint>``; no-op if it exists.
    Window ids are the windows' first storage rows. ``on_batch(n)`` is called with the number of windows of
    each batch once it is tokenized (the tokenizer stage's progress bar; the total is
    ``store_window_starts(store, sampler.horizon, stride).numel()``).
    """
    cache = LatentCache(Path(root) if root is not None else Path(store.path) / "latents", cache_fingerprint(tokenizer, sampler.offsets), dtype)
    if cache.exists:
        return cache
    rows = store_window_starts(store, sampler.horizon, stride)

    def batches():
        for i in range(0, rows.numel(), batch_size):
            ids = rows[i : i + batch_size]
            yield ids, sampler.gather(ids)[keys.CLIP_PIXELS]
            if on_batch is not None:
                on_batch(int(ids.numel()))

    cache.build(batches(), tokenizer)
    return cache


class CachedClipSampler:
    """Clip batches with ``clip_tokens`` / ``recon_target`` from a :class:`LatentCache` instead of pixels.

    Window starts drawn by ``sampler`` (build it with ``pixels=False``) are snapped down to their
    episode's ``stride`` grid, so every window is in the cache; chunk, mask, proprio and instruction
    come from the store for the snapped start.
    """

    def __init__(self, sampler, cache: LatentCache, store, stride: int = 1):
        self.sampler, self.cache, self.stride = sampler, cache, stride
        self._episode_start, _ = store.episode_bounds()
        self._episode = store.storage._storage[keys.EPISODE]

    def snap(self, starts: torch.Tensor) -> torch.Tensor:
        ep_start = self._episode_start[self._episode[starts]]
        return ep_start + (starts - ep_start) // self.stride * self.stride

    def sample(self):
        starts = self.snap(self.sampler.sample_starts())
        td = self.sampler.gather(starts)
        return td.update(self.cache.get(starts))

    def __iter__(self):
        while True:
            yield self.sample()
