"""Clip sampling: ``[B, T]`` windows of both views plus the action chunk FutureVLA trains on.

A window starts at frame ``t`` of an episode and spans ``horizon`` consecutive frames
``t .. t+horizon-1``; it never crosses an episode boundary (episodes shorter than the horizon are
never sampled). From the window, the *frame-index strategy* picks the frames given to the
tokenizer (paper, appendix Tab. 16, for a 17-frame horizon)::

    frames=2   -> 1, 1, 17, 17, 17        (two frames, padded to 5 by repetition: 4N+1)
    frames=5   -> 1, 6, 10, 14, 17
    frames=9   -> 1, 3, 5, ..., 17
    frames=17  -> 1 .. 17                 (default: all frames)

(1-based, as in the paper.) For other horizons (9/13/21, Fig. 5) the same number of frames is
spread with first and last kept (rounded ``linspace``); the paper gives no table for those.

The action chunk is the ``chunk`` (16) actions starting at the window's first frame, ``t .. t+15``;
steps past the episode end are zero-padded and ``action_mask`` is False there (this happens when the
horizon is shorter than the chunk, e.g. horizon 9).

Why 4N+1: the Wan 3D-VAE encodes the first frame alone and then every 4 frames into one latent
frame, so a clip must have 1 + 4N frames (diffusers silently drops the rest).

Built on TorchRL's ``SliceSampler`` (trajectory key = ``episode``, ``strict_length=True``,
``cache_values=True``): it draws the window starts (over an in-memory copy of the episode column);
the gathers of the selected frames and of the chunk are index arithmetic on the memory-mapped
storage (uint8 stays uint8). A sampler sees the episodes committed when it was built.
"""

from __future__ import annotations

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
HORIZONS = (9, 13, 17, 21)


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


def gather_frames(frames: torch.Tensor, starts: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """``frames[starts[:, None] + offsets]`` as ``[B, len(offsets), ...]``, fast on uint8 memmaps.

    Tensor advanced indexing of ``[N, V, 3, R, R]`` uint8 runs element by element (~600 windows/s for
    [256, 17] at 64x64 here); a window of consecutive frames is one contiguous block, so copying
    slices into a preallocated batch is ~20x faster, and ``index_select`` ~8x for arbitrary offsets
    (docs/benchmarks.md).
    """
    frames = frames.as_subclass(torch.Tensor)  # plain tensor view of the memmap (no copy)
    n = len(offsets)
    if torch.equal(offsets, torch.arange(int(offsets[0]), int(offsets[0]) + n)):
        out = torch.empty((starts.shape[0], n, *frames.shape[1:]), dtype=frames.dtype)
        for i, s in enumerate((starts + int(offsets[0])).tolist()):
            out[i].copy_(frames[s : s + n])
        return out
    idx = (starts[:, None] + offsets).reshape(-1)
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
        generator: a ``torch.Generator`` for reproducible draws.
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
    ):
        from torchrl.data import LazyTensorStorage, SliceSampler

        self.offsets = torch.tensor(frame_offsets(horizon, frames))
        self.store, self.batch_size, self.horizon, self.chunk, self.pixels = store, batch_size, horizon, chunk, pixels
        if not len(store):
            raise StoreError(f"the store at {store.path} has no episodes: collect or import some first.")
        starts, lengths = store.episode_bounds()
        if int(lengths.max()) < horizon:
            raise StoreError(
                f"no episode of {store.path} is at least {horizon} frames long (longest: {int(lengths.max())}); "
                "use a shorter horizon or longer episodes."
            )
        self._ends = starts + lengths  # indexed by episode id (ids are 0..E-1 in store order)
        self._sampler = SliceSampler(
            slice_len=horizon, traj_key=keys.EPISODE, strict_length=True, cache_values=True
        )
        # SliceSampler indexes its storage's rows while building indices (to read trajectory ends):
        # on the frame store that would read every sampled frame's pixels once more. It samples over
        # an in-memory copy of the episode column instead (8 bytes per frame), measured 2x faster
        # end to end (docs/benchmarks.md).
        self._data = store.storage._storage
        n = store.num_frames
        self._index_storage = LazyTensorStorage(n)
        self._index_storage.set(torch.arange(n), TensorDict({keys.EPISODE: self._data[keys.EPISODE][:n].clone()}, [n]))
        self._generator = generator
        self._instructions = [store.meta.instructions.get(t, t) for t in store.meta.tasks]

    def sample_starts(self) -> torch.Tensor:
        """Storage indices ``[B]`` of window starts."""
        if self._generator is not None:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(int(torch.randint(2**62, (1,), generator=self._generator)))
                idx, _ = self._sampler.sample(self._index_storage, self.batch_size * self.horizon)
        else:
            idx, _ = self._sampler.sample(self._index_storage, self.batch_size * self.horizon)
        idx = idx[0] if isinstance(idx, tuple) else idx
        return torch.as_tensor(idx).reshape(self.batch_size, self.horizon)[:, 0]

    def gather(self, starts: torch.Tensor) -> TensorDict:
        """The clip batch of the windows starting at storage rows ``starts`` ``[B]``."""
        data = self._data
        B = starts.shape[0]
        episode = data[keys.EPISODE][starts]
        end = self._ends[episode]
        chunk_idx = starts[:, None] + torch.arange(self.chunk)
        mask = chunk_idx < end[:, None]
        chunk_idx = torch.minimum(chunk_idx, (end - 1)[:, None])
        actions = data[keys.ACTION][chunk_idx.reshape(-1)].reshape(B, self.chunk, -1)
        actions = actions * mask[..., None]
        task_id = data[keys.TASK_ID][starts]
        out = TensorDict(
            {
                keys.ACTION_CHUNK: actions,
                keys.ACTION_MASK: mask,
                keys.TASK_ID: task_id,
                keys.EPISODE: episode,
                keys.STEP: data[keys.STEP][starts],
            },
            batch_size=[B],
        )
        if keys.PROPRIO in data.keys():
            out.set(keys.PROPRIO, data[keys.PROPRIO][starts])
        if self.pixels:
            clip = gather_frames(data[keys.PIXELS], starts, self.offsets)
            out.set(keys.CLIP_PIXELS, clip)
            out.set(keys.PIXELS, clip[:, 0])
        out.set(keys.INSTRUCTION, NonTensorStack(*[self._instructions[i] for i in task_id.tolist()], batch_size=[B]))
        return out

    def sample(self) -> TensorDict:
        return self.gather(self.sample_starts())

    def __iter__(self):
        while True:
            yield self.sample()
