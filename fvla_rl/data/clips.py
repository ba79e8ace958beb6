"""Clip sampling: ``[B, T]`` windows of both views plus the action chunk FutureVLA trains on.

A window starts at frame ``t`` of an episode and spans ``horizon`` frames ``t .. t+horizon-1``. Every
frame of every selected episode is a start, the last ones included (a closed-loop policy sees the
scenes near task completion last, so the student must train on them); frames past the episode's end
are its last frame repeated (the scene after the end is static) and ``clip_mask`` is False there::

    episode of 7 frames f0..f6, horizon 5, start t = 4 (a window at the end):

    clip_pixels   f4  f5  f6  f6  f6        padded with the last frame
    clip_mask      T   T   T   F   F
    action_chunk  a4  a5  a6   0   0 ...    zero past the end, action_mask False there

Windows never cross an episode boundary, and an episode shorter than the horizon yields windows too.
From the window, the *frame-index strategy* picks the frames given to the tokenizer (paper, appendix
Tab. 16, for a 17-frame horizon)::

    frames=2   -> 1, 1, 17, 17, 17        (two frames, padded to 5 by repetition: 4N+1)
    frames=5   -> 1, 6, 10, 14, 17
    frames=9   -> 1, 3, 5, ..., 17
    frames=17  -> 1 .. 17                 (default: all frames)

(1-based, as in the paper.) For other horizons (9/13/21, Fig. 5) the same number of frames is
spread with first and last kept (rounded ``linspace``); the paper gives no table for those.
``clip_mask`` follows the selected frames (``[B, len(strategy)]``).

The action chunk is the ``chunk`` (16) actions starting at the window's first frame, ``t .. t+15``;
steps past the episode end are zero-padded and ``action_mask`` is False there.

Why 4N+1: the Wan 3D-VAE encodes the first frame alone and then every 4 frames into one latent
frame, so a clip must have 1 + 4N frames (diffusers silently drops the rest).

Weighting: a start is drawn uniformly over the frames of the selected episodes (an episode is drawn
in proportion to its length; every frame of the selection is equally likely to start a window).
TorchRL's ``SliceSampler`` draws an episode uniformly first (short episodes' frames oversampled) and,
with ``strict_length``, never starts in the last ``horizon-1`` frames, so the draw here is its own:
one ``torch.randint`` over the selection's rows, reproducible with a ``torch.Generator``. The gathers
of the selected frames and of the chunk are index arithmetic on the memory-mapped storage (uint8
stays uint8). A sampler sees the episodes committed when it was built.

Held-out episodes: :func:`split_episodes` is the one train / held-out split (by episode id); pass
``episodes=train`` to a sampler so held-out episodes never reach a batch.
"""

from __future__ import annotations

from fractions import Fraction
from typing import Sequence

import torch
from tensordict import NonTensorStack, TensorDict

from fvla_rl import keys
from fvla_rl.data.store import EpisodeStore, StoreError

PAPER_FRAME_INDICES: dict[int, tuple[int, ...]] = {
    2: (1, 1, 17, 17, 17),
    5: (1, 6, 10, 14, 17),
    9: (1, 3, 5, 7, 9, 11, 13, 15, 17),
    17: tuple(range(1, 18)),
}


def check_4n1(n: int, what: str = "clip length") -> None:
    if n < 1 or (n - 1) % 4:
        near = sorted({max(1, 4 * ((n - 1) // 4) + 1), 4 * ((n - 1) // 4 + 1) + 1})
        raise ValueError(
            f"{what} T={n} is not of the form 4N+1 (the Wan 3D-VAE encodes frame 1 alone, then 4 frames per "
            f"latent frame); use e.g. {' or '.join(map(str, near))}."
        )


def frame_offsets(horizon: int = 17, frames: int | None = None) -> list[int]:
    """0-based offsets into a ``horizon``-frame window for a frame-index strategy."""
    check_4n1(horizon, "horizon")
    if frames is None or frames == horizon:
        return list(range(horizon))
    if frames not in PAPER_FRAME_INDICES:
        raise ValueError(f"frames must be one of {sorted(PAPER_FRAME_INDICES)} (paper Tab. 16), got {frames}.")
    if frames > horizon:
        raise ValueError(f"cannot pick {frames} frames from a {horizon}-frame window.")
    if horizon == 17:
        return [i - 1 for i in PAPER_FRAME_INDICES[frames]]
    if frames == 2:
        return [0, 0, horizon - 1, horizon - 1, horizon - 1]
    return torch.linspace(0, horizon - 1, frames).round().long().tolist()


def split_episodes(store: EpisodeStore, holdout_fraction: float = 0.1) -> tuple[list[int], list[int]]:
    """The train / held-out split of ``store``'s episodes: ``(train ids, held-out ids)``, deterministic.

    Among the first ``n`` episodes in store order, exactly ``floor(n * holdout_fraction)`` are held
    out, evenly spread (``0.1``: every tenth, ids 9, 19, ...), so episodes collected task by task
    are held out from every task, and appending episodes never moves an episode from held-out to
    train or back. A store too small for that to hold one out (fewer than ``1 / holdout_fraction``
    episodes, at least two) holds out its last episode; a one-episode store has none held out.
    """
    if not 0.0 <= holdout_fraction < 1.0:
        raise ValueError(f"holdout_fraction must be in [0, 1), got {holdout_fraction}.")
    ids = [e.id for e in store.meta.episodes]
    f = Fraction(holdout_fraction).limit_denominator(10**6)  # exact: 0.29 * 100 must be 29, not 28.99..
    held = [ep for i, ep in enumerate(ids) if (i + 1) * f // 1 > i * f // 1]
    if not held and len(ids) >= 2 and holdout_fraction > 0:
        held = ids[-1:]
    held_set = set(held)
    return [ep for ep in ids if ep not in held_set], held


def _episode_records(store: EpisodeStore, episodes: Sequence[int] | None):
    if episodes is None:
        return list(store.meta.episodes)
    by_id = {e.id: e for e in store.meta.episodes}
    unknown = [int(e) for e in episodes if int(e) not in by_id]
    if unknown:
        raise StoreError(
            f"episode ids {unknown[:10]} are not in the store at {store.path} (it has {len(by_id)} episodes, ids "
            f"{min(by_id, default=None)}..{max(by_id, default=None)}); "
            "pass ids from split_episodes(store) or store.meta.episodes."
        )
    if len(set(map(int, episodes))) != len(episodes):
        raise ValueError("episodes lists an episode id more than once; pass each id once.")
    return [by_id[int(e)] for e in episodes]


def window_starts(store: EpisodeStore, episodes: Sequence[int] | None = None, stride: int = 1) -> torch.Tensor:
    """Storage rows ``[W]`` of the window starts ``episode start + k*stride`` (``k*stride < length``), episode by
    episode.

    Stride 1 is every frame of the selected episodes (``episodes``: ids; None = all); the latent
    cache of ``cache_stride`` s covers ``ceil(length / s)`` starts per episode.
    """
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}.")
    rows = [torch.arange(e.start, e.start + e.length, stride) for e in _episode_records(store, episodes)]
    return torch.cat(rows) if rows else torch.zeros(0, dtype=torch.int64)


def gather_frames(
    frames: torch.Tensor, starts: torch.Tensor, offsets: torch.Tensor, ends: torch.Tensor
) -> torch.Tensor:
    """``frames[min(starts[:, None] + offsets, ends[:, None] - 1)]`` as ``[B, len(offsets), ...]``, fast on uint8
    memmaps.

    ``ends [B]`` is each window's episode end (exclusive): frames past it repeat the last frame.
    Tensor advanced indexing of ``[N, V, 3, R, R]`` uint8 runs element by element (~600 windows/s for
    [256, 17] at 64x64 here); a window of consecutive frames is one contiguous block, so copying
    slices into a preallocated batch is ~20x faster, and ``index_select`` ~8x for arbitrary offsets
    (docs/benchmarks.md).
    """
    frames = frames.as_subclass(torch.Tensor)  # plain tensor view of the memmap (no copy)
    n = len(offsets)
    if torch.equal(offsets, torch.arange(int(offsets[0]), int(offsets[0]) + n)):
        out = torch.empty((starts.shape[0], n, *frames.shape[1:]), dtype=frames.dtype)
        for i, (s, e) in enumerate(zip((starts + int(offsets[0])).tolist(), ends.tolist())):
            k = max(0, min(n, e - s))
            out[i, :k].copy_(frames[s : s + k])
            if k < n:
                out[i, k:] = frames[e - 1]
        return out
    idx = torch.minimum(starts[:, None] + offsets, (ends - 1)[:, None]).reshape(-1)
    return torch.index_select(frames, 0, idx).reshape(starts.shape[0], n, *frames.shape[1:])


class ClipSampler:
    """Draws clip batches from an :class:`EpisodeStore` (layout in :mod:`fvla_rl.keys`).

    Args:
        store: the episode store.
        batch_size: number of windows B.
        horizon: window length in frames (4N+1; 17 in the paper).
        frames: frame-index strategy (2, 5, 9 or 17; ``None`` = every frame of the window).
        chunk: action-chunk length H.
        pixels: if False, skip the pixel gather (e.g. when a latent cache provides tokens).
        generator: a ``torch.Generator`` for reproducible draws (None: torch's global RNG).
        episodes: the episode ids to draw windows from (None: all), e.g. the train ids of
            :func:`split_episodes`, so held-out episodes never reach a batch.
        stride: windows start every ``stride`` frames of each episode from its first (:func:`window_starts`), drawn
            uniformly: the starts a latent cache of that ``cache_stride`` holds, so that students with and without
            the teacher draw the same windows from the same generator.
        clip_pixels: with ``pixels``, also gather the window's frames (``clip_pixels``, a tokenizer in the loop);
            False gathers the current frame alone (``pixels``, what a student reads).
    """

    def __init__(
        self,
        store: EpisodeStore,
        batch_size: int = 256,
        horizon: int = 17,
        frames: int | None = None,
        chunk: int = 16,
        pixels: bool = True,
        generator: torch.Generator | None = None,
        episodes: Sequence[int] | None = None,
        stride: int = 1,
        clip_pixels: bool = True,
    ):
        self.offsets = torch.tensor(frame_offsets(horizon, frames))
        self.store, self.batch_size, self.horizon, self.chunk, self.pixels = store, batch_size, horizon, chunk, pixels
        if not len(store):
            raise StoreError(f"the store at {store.path} has no episodes: collect or import some first.")
        if episodes is not None and not len(episodes):
            raise ValueError("episodes is empty: pass at least one episode id (or None for every episode).")
        self.episodes = [e.id for e in _episode_records(store, episodes)]
        self.stride, self.clip_pixels = stride, clip_pixels
        self.starts = window_starts(store, self.episodes, stride)  # the draw is uniform over these starts
        ends = torch.zeros(max(e.id for e in store.meta.episodes) + 1, dtype=torch.int64)
        for e in store.meta.episodes:
            ends[e.id] = e.start + e.length
        self._ends = ends  # indexed by episode id
        self._cols = {k: store.column(k) for k in (keys.EPISODE, keys.ACTION, keys.TASK_ID, keys.STEP)}
        self._proprio = store.column(keys.PROPRIO) if keys.PROPRIO in store.meta.row_schema else None
        self._pixels = store.column(keys.PIXELS) if pixels else None
        self._generator = generator
        self._instructions = [store.meta.instructions.get(t, t) for t in store.meta.tasks]

    def sample_starts(self, n: int | None = None) -> torch.Tensor:
        """Storage rows ``[n]`` (default ``[B]``) of window starts, uniform over the frames of the selected episodes."""
        return self.starts[
            torch.randint(self.starts.numel(), (self.batch_size if n is None else n,), generator=self._generator)
        ]

    def gather(self, starts: torch.Tensor) -> TensorDict:
        """The clip batch of the windows starting at storage rows ``starts`` ``[B]``."""
        cols = self._cols
        B = starts.shape[0]
        episode = cols[keys.EPISODE][starts]
        end = self._ends[episode]
        chunk_idx = starts[:, None] + torch.arange(self.chunk)
        mask = chunk_idx < end[:, None]
        chunk_idx = torch.minimum(chunk_idx, (end - 1)[:, None])
        actions = cols[keys.ACTION][chunk_idx.reshape(-1)].reshape(B, self.chunk, -1)
        actions = actions * mask[..., None]
        task_id = cols[keys.TASK_ID][starts]
        out = TensorDict(
            {
                keys.ACTION_CHUNK: actions,
                keys.ACTION_MASK: mask,
                keys.CLIP_MASK: starts[:, None] + self.offsets < end[:, None],
                keys.TASK_ID: task_id,
                keys.EPISODE: episode,
                keys.STEP: cols[keys.STEP][starts],
            },
            batch_size=[B],
        )
        if self._proprio is not None:
            out.set(keys.PROPRIO, self._proprio[starts])
        if self._pixels is not None and self.clip_pixels:
            clip = gather_frames(self._pixels, starts, self.offsets, end)
            out.set(keys.CLIP_PIXELS, clip)
            out.set(keys.PIXELS, clip[:, 0])
        elif self._pixels is not None:
            out.set(keys.PIXELS, self._pixels.as_subclass(torch.Tensor)[starts])
        out.set(keys.INSTRUCTION, NonTensorStack(*[self._instructions[i] for i in task_id.tolist()], batch_size=[B]))
        return out

    def sample(self, n: int | None = None) -> TensorDict:
        """A batch of ``n`` windows (default: ``batch_size``)."""
        return self.gather(self.sample_starts(n))

    def __iter__(self):
        while True:
            yield self.sample()
