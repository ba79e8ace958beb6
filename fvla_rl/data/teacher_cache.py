"""Teacher-embedding cache: M_f of every window the store's latent cache holds, so `align` trains without
the frozen teacher in the loop (``teacher_cache=true``; docs/stages/align.md "Teacher-embedding cache").

The teacher is frozen and reads the latent cache's ``clip_tokens``, so a window's M_f
(``teacher_embedding [N_a, D]``) is a pure function of the teacher and that cache entry. It is computed
once per window and stored in the format of :class:`fvla_rl.data.latents.WindowCache`::

    <store>/teacher_cache/<fingerprint>/meta.json         fingerprint, dtype, shapes, shards, info (teacher, latents)
    <store>/teacher_cache/<fingerprint>/ids.pt            window ids [W]: the latent cache's, in its order
    <store>/teacher_cache/<fingerprint>/shard-00000.pt    {"teacher_embedding": [w, N_a, D]}
    <store>/teacher_cache/<fingerprint>.lock              flock of the one builder (readers never touch it)

The fingerprint (:func:`teacher_cache_fingerprint`) hashes the teacher's (its weights file digest, config and
``target_tokens``: :meth:`fvla_rl.models.teacher.Teacher.fingerprint`), the latent cache's fingerprint and a
digest of the latent cache's ``meta.json`` (dtype, shapes, stride, windows, store frames): a retrained teacher
or a rebuilt latent cache opens another directory, never stale embeddings. ``info["stride"]`` is the latent
cache's, so :class:`~fvla_rl.data.latents.CachedClipSampler` reads this cache exactly as it reads the latent
one and draws the same windows. Nothing here imports a model: the teacher is passed in.
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path
from typing import Callable

import torch

from fvla_rl import keys
from fvla_rl.atomic import locked
from fvla_rl.data.latents import CacheError, LatentCache, WindowCache

log = logging.getLogger(__name__)

ROOT = "teacher_cache"


class TeacherCache(WindowCache):
    """``teacher_embedding [w, N_a, D]`` of the latent cache's windows, keyed by :func:`teacher_cache_fingerprint`."""

    KIND = "teacher-embedding cache"
    REBUILD = "rerun `fvla align` with teacher_cache=true, which builds it again"

    def writer_lock(self):
        """Exclusive ``flock`` of the one builder; a second builder of the same fingerprint waits, then reuses."""
        self.root.mkdir(parents=True, exist_ok=True)
        return locked(self.root / f"{self.fingerprint}.lock", wait=True)


def latents_digest(latents: LatentCache) -> str:
    """Digest of the latent cache's ``meta.json``: it changes whenever that cache is rebuilt differently."""
    return hashlib.sha256(json.dumps(latents.meta, sort_keys=True).encode()).hexdigest()[:20]


def teacher_cache_fingerprint(teacher, latents: LatentCache) -> str:
    """The teacher's fingerprint (weights, config, target_tokens) + the latent cache's fingerprint and meta digest."""
    return hashlib.sha256(
        json.dumps([teacher.fingerprint(), latents.fingerprint, latents_digest(latents)]).encode()
    ).hexdigest()[:20]


def teacher_cache_root(latents: LatentCache) -> Path:
    """``<store>/teacher_cache``, beside the store's ``latents/`` directory."""
    return latents.root.parent / ROOT


def open_teacher_cache(teacher, latents: LatentCache, dtype: torch.dtype = torch.float16) -> TeacherCache:
    return TeacherCache(teacher_cache_root(latents), teacher_cache_fingerprint(teacher, latents), dtype)


def build_teacher_cache(
    teacher: Callable[[torch.Tensor], torch.Tensor],
    latents: LatentCache,
    dtype: torch.dtype = torch.float16,
    batch_size: int = 64,
    device: str | torch.device = "cpu",
    progress: bool = False,
) -> tuple[TeacherCache, bool]:
    """M_f of every window of ``latents`` into ``<store>/teacher_cache/<fingerprint>/``; returns ``(cache, built)``.

    ``teacher``: ``clip_tokens [B, N, C] -> [B, N_a, D]`` with a ``fingerprint()`` (the frozen
    :class:`~fvla_rl.models.teacher.Teacher`, already on ``device``); it reads the tokens exactly as the
    training loop would give them (the latent cache's values as float32). A complete cache of that
    fingerprint in ``dtype`` is reused; a damaged one, or one of another dtype, is rebuilt.
    """
    cache = open_teacher_cache(teacher, latents, dtype)
    with cache.writer_lock():
        if cache.exists:
            try:
                have = cache.meta["dtype"]
                len(cache)  # reads ids.pt
                if have == str(dtype).removeprefix("torch."):
                    return cache, False
                why = f"it holds {have} embeddings, {dtype} were asked for"
            except CacheError as e:
                why = str(e)
            log.warning("rebuilding the teacher-embedding cache %s: %s", cache.path, why)
        ids = latents.ids()
        info = {
            "stride": latents.info.get("stride"),
            "store_frames": latents.info.get("store_frames"),
            "teacher": teacher.fingerprint(),
            "latents": latents.fingerprint,
            "latents_meta": latents_digest(latents),
        }

        def embedded():
            from tqdm.auto import tqdm

            with (
                tqdm(
                    total=ids.numel(), desc="teacher cache", unit="clip", disable=not progress, dynamic_ncols=True
                ) as bar,
                torch.no_grad(),
            ):
                for i in range(0, ids.numel(), batch_size):
                    chunk = ids[i : i + batch_size]
                    tokens = latents.get(chunk, [keys.CLIP_TOKENS])[keys.CLIP_TOKENS].to(device)
                    yield chunk, {keys.TEACHER_EMBEDDING: teacher(tokens)}
                    bar.update(int(chunk.numel()))

        cache.write(embedded(), info=info, total=ids.numel())
    return cache, True
