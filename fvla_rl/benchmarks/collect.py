"""Collection throughput: a raw env.step loop in one process vs collection through 1 and 2 workers.

All three render both views of the same task at the same resolution with random actions; the
collection paths go through :class:`fvla_rl.collectors.pool.WorkerPool` (Ray actors), run
TorchRL rollouts in the workers and write every episode into an episode store on disk. Env start-up
is excluded (one pool of 2 warm workers; the 1-worker figure uses only its first worker), so the
figures are steady-state.

    python -m fvla_rl.benchmarks.collect [--quick] [--task PickCube] [--resolution 64] [--episodes 6]

Last line: ``ratio 2w/1w = X.XX, overhead 1w vs raw = Y%``.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np


def raw_loop(task: str, resolution: int, steps: int) -> float:
    """frames/s of ``gym_env.step`` with random actions (ManiSkill CPU env, two cameras)."""
    from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

    from fvla_rl.envs.maniskill import make_gym_env

    env = CPUGymWrapper(make_gym_env(task, resolution=resolution))
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(5):  # warm-up
        env.step(rng.uniform(-1, 1, env.action_space.shape))
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        if term or trunc:
            env.reset()
    fps = steps / (time.perf_counter() - t0)
    env.close()
    return fps


def pool_throughput(task: str, resolution: int, episodes: int, max_steps: int) -> tuple[float, float]:
    """frames/s of rollouts into an episode store through 1, then 2 Ray workers (one warm pool)."""
    from fvla_rl.collectors.policies import random_policy
    from fvla_rl.collectors.pool import WorkerPool
    from fvla_rl.data.store import EpisodeStore, StoreMeta

    pool = WorkerPool(2, dict(resolution=resolution))
    try:
        list(pool.run([(task, 1000 + i, random_policy, None, 5) for i in range(2)], "rollout"))  # start-up
        fps = []
        for parallel in (1, 2):
            with tempfile.TemporaryDirectory() as d:
                store = EpisodeStore.create(d + "/s", StoreMeta(resolution=resolution, control_mode="pd_ee_delta_pose"))
                jobs = [(task, i, random_policy, None, max_steps) for i in range(episodes)]
                t0, frames = time.perf_counter(), 0
                for res in pool.run(jobs, "rollout", parallel=parallel):
                    store.append_episode(
                        res.episode,
                        task=res.task,
                        seed=res.seed,
                        worker=res.worker,
                        source="random",
                        privileged_layout=res.info["privileged_layout"],
                    )
                    frames += res.info["length"]
                fps.append(frames / (time.perf_counter() - t0))
        return fps[0], fps[1]
    finally:
        pool.shutdown()


def main(argv=None) -> None:
    from fvla_rl.benchmarks.common import print_table

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="PickCube")
    p.add_argument("--resolution", type=int, default=64)
    p.add_argument("--episodes", type=int, default=8, help="episodes per pool measurement")
    p.add_argument("--steps", type=int, default=50, help="steps per episode")
    p.add_argument("--quick", action="store_true", help="< 60 s: 2 episodes of 20 steps")
    a = p.parse_args(argv)
    if a.quick:
        a.episodes, a.steps = 4, 15
    raw = raw_loop(a.task, a.resolution, a.episodes * a.steps // 2)
    one, two = pool_throughput(a.task, a.resolution, a.episodes, a.steps)
    print_table(
        f"collection, {a.task} {a.resolution}x{a.resolution} two views, random actions",
        [
            ("raw env.step loop (1 process)", raw, "frames/s"),
            ("collect, 1 Ray worker -> store", one, "frames/s"),
            ("collect, 2 Ray workers -> store", two, "frames/s"),
        ],
    )
    print(
        f"ratio 2w/1w = {two / one:.2f} (target >= 1.7), "
        f"overhead 1w vs raw = {100 * (1 - one / raw):.1f}% (target <= 10%)"
    )


if __name__ == "__main__":
    main()
