"""Clip sampling throughput: ``[B, 17]`` windows of two views from the episode store.

Compares, in one run and on the same episodes:

1. ``ClipSampler`` (uniform starts over every frame + gathers from the memory-mapped store): windows/s;
2. a raw storage gather of the same number of frames (random windows taken straight from the
   memmap tensors with ``index_select``, no sampler, no chunk/mask logic; also with advanced
   indexing ``t[idx]``, which is what a naive gather does) - target ratio sampler/raw >= 0.8;
3. reading the same kind of windows with h5py from ManiSkill-format ``.h5`` trajectory files
   (``traj_i/obs/sensor_data/<cam>/rgb`` gzip-5 as ManiSkill's ``RecordEpisode`` writes them, and
   ``traj_i/actions``).

Episodes are synthetic (random pixels, 100 frames each): the figures measure data movement only.

    python -m fvla_rl.benchmarks.clips [--quick] [--batch 256] [--resolution 64] [--episodes 80]

Last line: ``ratio sampler/raw = X.XX, sampler/h5py = Y.Y``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def build_store(path: Path, episodes: int, length: int, resolution: int):
    from tensordict import TensorDict

    from fvla_rl import keys
    from fvla_rl.data.store import EpisodeStore, StoreMeta

    store = EpisodeStore.create(
        path, StoreMeta(resolution=resolution, control_mode="pd_ee_delta_pose", max_frames=episodes * length)
    )
    g = torch.Generator().manual_seed(0)
    for i in range(episodes):
        done = torch.zeros(length, 1, dtype=torch.bool)
        done[-1] = True
        ep = TensorDict(
            {
                keys.PIXELS: torch.randint(
                    0, 255, (length, 2, 3, resolution, resolution), dtype=torch.uint8, generator=g
                ),
                keys.PROPRIO: torch.randn(length, 18, generator=g),
                keys.ACTION: torch.randn(length, 7, generator=g),
                keys.NEXT: TensorDict({keys.DONE: done, keys.SUCCESS: done.clone()}, [length]),
            },
            [length],
        )
        store.append_episode(ep, task="PickCube-v1", seed=i)
    return EpisodeStore.open(path)


def write_h5(store, path: Path) -> None:
    import h5py

    from fvla_rl import keys

    with h5py.File(path, "w") as f:
        for i in range(len(store)):
            ep = store.episode(i)
            g = f.create_group(f"traj_{i}")
            pix = ep[keys.PIXELS].permute(0, 1, 3, 4, 2).numpy()  # [L, V, R, R, 3] as ManiSkill stores rgb
            for v, cam in enumerate(keys.VIEWS):
                g.create_dataset(f"obs/sensor_data/{cam}/rgb", data=pix[:, v], compression="gzip", compression_opts=5)
            g.create_dataset("actions", data=ep[keys.ACTION].numpy())


def h5_windows_per_s(path: Path, batch: int, horizon: int, chunk: int, rounds: int, lengths) -> float:
    import h5py

    from fvla_rl import keys

    rng = np.random.default_rng(0)
    with h5py.File(path, "r") as f:
        trajs = [f[f"traj_{i}"] for i in range(len(lengths))]
        t0 = time.perf_counter()
        for _ in range(rounds):
            for _ in range(batch):
                i = int(rng.integers(len(lengths)))
                s = int(rng.integers(lengths[i] - horizon + 1))
                g = trajs[i]
                np.stack([g[f"obs/sensor_data/{cam}/rgb"][s : s + horizon] for cam in keys.VIEWS], 1)
                g["actions"][s : s + chunk]
        return rounds * batch / (time.perf_counter() - t0)


def main(argv=None) -> None:
    from fvla_rl import keys
    from fvla_rl.benchmarks.common import print_table
    from fvla_rl.data.clips import ClipSampler

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--horizon", type=int, default=17)
    p.add_argument("--resolution", type=int, default=64)
    p.add_argument("--episodes", type=int, default=80)
    p.add_argument("--rounds", type=int, default=20)
    p.add_argument("--quick", action="store_true")
    a = p.parse_args(argv)
    if a.quick:
        a.episodes, a.rounds = 30, 5
    length = 100
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as d:
        store = build_store(Path(d) / "store", a.episodes, length, a.resolution)
        sampler = ClipSampler(store, batch_size=a.batch, horizon=a.horizon, generator=torch.Generator().manual_seed(0))
        sampler.sample()  # warm the page cache
        t0 = time.perf_counter()
        for _ in range(a.rounds):
            b = sampler.sample()
        sampler_wps = a.rounds * a.batch / (time.perf_counter() - t0)
        assert b[keys.CLIP_PIXELS].shape[:2] == (a.batch, a.horizon)

        pixels, actions = store.column(keys.PIXELS), store.column(keys.ACTION)
        n = store.num_frames

        def raw(gather) -> float:
            t0 = time.perf_counter()
            for _ in range(a.rounds):
                starts = torch.randint(0, n - a.horizon, (a.batch,))
                gather(pixels, (starts[:, None] + torch.arange(a.horizon)).reshape(-1))
                gather(actions, (starts[:, None] + torch.arange(16)).reshape(-1))
            return a.rounds * a.batch / (time.perf_counter() - t0)

        raw_wps = raw(lambda t, i: torch.index_select(t, 0, i))
        fancy_wps = raw(lambda t, i: t[i])

        h5 = Path(d) / "trajectory.h5"
        write_h5(store, h5)
        h5_rounds = max(1, a.rounds // 5)
        h5_wps = h5_windows_per_s(h5, a.batch, a.horizon, 16, h5_rounds, [length] * a.episodes)
    print_table(
        f"clip sampling, [{a.batch}, {a.horizon}] windows of two {a.resolution}x{a.resolution} views",
        [
            ("ClipSampler (uniform starts + memmap store)", sampler_wps, "windows/s"),
            ("raw storage gather, same frames (index_select)", raw_wps, "windows/s"),
            ("raw storage gather, same frames (advanced indexing)", fancy_wps, "windows/s"),
            ("h5py from ManiSkill .h5 (gzip-5)", h5_wps, "windows/s"),
        ],
    )
    print(f"ratio sampler/raw = {sampler_wps / raw_wps:.2f} (target >= 0.8), sampler/h5py = {sampler_wps / h5_wps:.1f}")


if __name__ == "__main__":
    main()
