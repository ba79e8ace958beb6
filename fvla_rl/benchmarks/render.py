"""Rendering: lite vs stock wrist camera, same task, resolution and actions, in one run.

    python -m fvla_rl.benchmarks.render [--quick] [--resolution 128] [--steps 60]

Last line: ``speed-up lite/stock = X.XX``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def steps_per_second(lite: bool, task: str, resolution: int, steps: int) -> float:
    from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

    from fvla_rl.envs.maniskill import make_gym_env

    env = CPUGymWrapper(make_gym_env(task, resolution=resolution, lite_wrist_camera=lite))
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    env.step(rng.uniform(-1, 1, env.action_space.shape))
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(rng.uniform(-1, 1, env.action_space.shape))
    sps = steps / (time.perf_counter() - t0)
    env.close()
    return sps


def main(argv=None) -> None:
    from fvla_rl.benchmarks.common import print_table

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="PickCube")
    p.add_argument("--resolution", type=int, default=128)
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--quick", action="store_true")
    a = p.parse_args(argv)
    if a.quick:
        a.steps = 20
    stock = steps_per_second(False, a.task, a.resolution, a.steps)
    lite = steps_per_second(True, a.task, a.resolution, a.steps)
    print_table(
        f"rendering, {a.task} {a.resolution}x{a.resolution} two views",
        [
            ("stock wrist camera (425k-triangle mesh)", stock, "steps/s"),
            ("lite wrist camera (collision box)", lite, "steps/s"),
        ],
    )
    print(f"speed-up lite/stock = {lite / stock:.2f} (target >= 2)")


if __name__ == "__main__":
    main()
