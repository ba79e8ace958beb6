"""PPO's env throughput against the machine's limit: raw ManiSkill env loops with no policy, the same Ray collectors
without learning, and the PPO loop in sync and async mode: where an RL iteration's time goes.

1. **Raw env loops** (the machine's limit): ``workers`` Ray tasks, each stepping a plain ManiSkill gym env
   (:func:`fvla_rl.envs.maniskill.make_gym_env`: the same two 64x64 camera views, lite wrist camera, renderer and
   control mode) with random actions, no policy, no TorchRL, resetting when an episode ends.
2. **Collectors alone**: :func:`fvla_rl.collectors.rollouts.make_ray_collector` over the stage's macro-step envs and
   workers' actors (built as the stage builds them), batches pulled back to back, nothing learned or pushed: (1) plus
   the policy's forward pass per chunk, TorchRL's env transforms and Ray's batch transfer.
3. **PPO, sync** (the default): the `rl` stage itself (:func:`fvla_rl.stages.rl.rl`, evaluation off) with the same
   workers, batch size and seeds: (2) plus the learner and the weight push, with the workers waiting for both.
4. **PPO, async** (``sync=false``): the same, the workers collecting while the learner learns; its stale batches are
   counted.

Each skips its first batch (the workers' env start-up; for PPO also the critic-only iteration). env frames/s counts
env steps (chunks x the steps each ran).

    python -m fvla_rl.benchmarks.rl [--quick] [--policy DIR] [--task PushCube] [--iterations 6] [--frames-per-batch 32]

The policy is ``--policy DIR`` (a model directory of `fvla align`) or, by default, an untrained cpu-preset student
(:func:`fvla_rl.benchmarks.evaluate.save_untrained_policy`): a trained one costs the same per step.

Last lines: the phase table of both PPO modes, the rate table (each against the raw loops), ``ratio PPO/collectors =
X.XX (learner + sync overhead Y%)``, ``ratio PPO/raw env = X.XX (target >= 0.8)`` and ``ratio async/sync = X.XX``.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path


def collectors_alone(cfg, batches: int) -> float:
    """env frames/s of the stage's collectors with no learner: ``batches`` timed after one warm-up batch."""
    import functools

    from tensordict import TensorDict

    from fvla_rl.collectors.rollouts import make_ray_collector
    from fvla_rl.envs.chunks import executed_steps, make_chunk_env
    from fvla_rl.envs.maniskill import canonical_task
    from fvla_rl.stages.rl import RL_SEED, load_actor

    task = canonical_task(cfg.task)
    kw = dict(
        execute_steps=cfg.execute_steps,
        gamma=cfg.gamma,
        reward_mode=cfg.reward,
        resolution=cfg.resolution,
        max_episode_steps=cfg.max_steps,
    )
    env_fns = [functools.partial(make_chunk_env, task, seed=RL_SEED + w, **kw) for w in range(cfg.workers)]
    collector = make_ray_collector(
        env_fns,
        policy_factory=functools.partial(load_actor, cfg, task),
        frames_per_batch=cfg.frames_per_batch,
        total_frames=cfg.frames_per_batch * (batches + 1),
        track_policy_version=True,
        trust_policy=True,
    )
    try:
        collector.update_policy_weights_(TensorDict.from_module(load_actor(cfg, task)).data)  # as the stage does, once
        it = iter(collector)
        next(it)  # warm-up: the workers build their envs
        t0, frames = time.perf_counter(), 0
        for _ in range(batches):
            frames += int(executed_steps(next(it), cfg.execute_steps).sum())
        return frames / (time.perf_counter() - t0)
    finally:
        collector.shutdown()


def _raw_loop(task: str, resolution: int, steps: int, seed: int) -> tuple[int, float]:
    """One raw ManiSkill env loop: ``steps`` random-action env steps after 3 warm-up steps -> (steps, seconds)."""
    import torch

    from fvla_rl.envs.maniskill import make_gym_env

    torch.set_num_threads(1)  # what every Ray worker of the stage runs with (EpisodeWorker)
    env = make_gym_env(task, resolution=resolution)
    try:
        env.reset(seed=seed)
        env.action_space.seed(seed)
        for _ in range(3):
            env.step(env.action_space.sample())
        t0 = time.perf_counter()
        for _ in range(steps):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if bool((terminated | truncated).any()):
                env.reset()
        return steps, time.perf_counter() - t0
    finally:
        env.close()


def raw_env_loops(task: str, resolution: int, workers: int, steps: int) -> float:
    """env frames/s of ``workers`` raw env loops side by side (one Ray task each, one CPU): the machine's limit."""
    import ray

    loop = ray.remote(num_cpus=1)(_raw_loop)
    results = ray.get([loop.remote(task, resolution, steps, w) for w in range(workers)])
    return sum(n / seconds for n, seconds in results)


def ppo_run(cfg) -> dict:
    """The `rl` stage with ``cfg``: per-iteration phase seconds, env frames/s and stale batches over the timed
    iterations (iteration 1, the warm-up with the env start-up and the critic-only update, is left out)."""
    from fvla_rl.stages.rl import rl

    res = rl(cfg)
    rows = [json.loads(line) for line in (res.run_dir / "metrics.jsonl").read_text().splitlines()]
    timed = [r for r in rows if "time/collect_s" in r and r["step"] > 1]
    phases = {name: sum(r[f"time/{name}_s"] for r in timed) / len(timed) for name in ("collect", "learn", "sync")}
    wall = sum(phases.values())
    fps = sum(
        r["time/env_frames_per_s"] * (r["time/collect_s"] + r["time/learn_s"] + r["time/sync_s"]) for r in timed
    ) / (wall * len(timed))
    stale = max((r.get("rl/stale_batches", 0) for r in rows), default=0)
    return {"phases": phases, "fps": fps, "timed": len(timed), "stale": stale}


def main(argv=None) -> None:
    from dataclasses import replace

    import ray

    from fvla_rl.benchmarks.evaluate import save_untrained_policy
    from fvla_rl.collectors.pool import init_ray
    from fvla_rl.stages.rl import RLConfig

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="a smoke run: 2 timed iterations of 8 chunks, 16-step episodes")
    p.add_argument("--policy", default=None, help="a policy model directory (default: an untrained cpu-preset student)")
    p.add_argument("--task", default="PushCube")
    p.add_argument("--iterations", type=int, default=None, help="timed iterations (default 6; 2 with --quick)")
    p.add_argument(
        "--frames-per-batch", type=int, default=None, help="chunks per iteration (default 32; 8 with --quick)"
    )
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--execute-steps", type=int, default=8)
    p.add_argument("--resolution", type=int, default=64)
    args = p.parse_args(argv)
    iterations = args.iterations or (2 if args.quick else 6)
    frames = args.frames_per_batch or (8 if args.quick else 32)
    print(
        f"rl {args.task}: {args.workers} Ray workers, {frames} chunks of {args.execute_steps} env steps per iteration, "
        f"{iterations} timed iterations, {args.resolution}x{args.resolution}; load average {os.getloadavg()[0]:.2f}"
    )
    with tempfile.TemporaryDirectory(prefix="fvla_bench_rl_") as tmp:
        policy = args.policy or str(save_untrained_policy(Path(tmp) / "policy"))
        cfg = RLConfig(
            policy=policy,
            store=None,
            task=args.task,
            resolution=args.resolution,
            workers=args.workers,
            frames_per_batch=frames,
            execute_steps=args.execute_steps,
            iterations=iterations + 1,
            max_steps=16 if args.quick else None,
            eval_episodes=0,
            checkpoint_every=10**6,
            critic_warmup=1,
            run_root=tmp,
            logger="none",
            progress=False,
        )
        init_ray(num_cpus=args.workers)
        try:
            # each raw loop steps as many env frames as one worker collects over the timed iterations
            raw = raw_env_loops(cfg.task, cfg.resolution, cfg.workers, frames * args.execute_steps * iterations // 2)
            alone = collectors_alone(cfg, iterations)
            runs = {"sync": ppo_run(cfg), "async": ppo_run(replace(cfg, sync=False, name="async"))}
        finally:
            ray.shutdown()
    for mode, run in runs.items():
        wall = sum(run["phases"].values())
        print(f"\n| per PPO iteration, {mode} ({run['timed']} timed) | seconds | share |\n| --- | ---: | ---: |")
        for name, sec in run["phases"].items():
            print(f"| {name} | {sec:.2f} | {sec / wall:.0%} |")
    ppo, fast = runs["sync"]["fps"], runs["async"]["fps"]
    print("\n| env frames/s | value | vs raw env |\n| --- | ---: | ---: |")
    for name, fps in (
        ("raw env loops (no policy)", raw),
        ("collectors alone", alone),
        ("PPO loop", ppo),
        (f"PPO loop, async ({runs['async']['stale']} stale batches)", fast),
    ):
        print(f"| {name} | {fps:.1f} | {fps / raw:.2f} |")
    print(f"load average after {os.getloadavg()[0]:.2f}")
    print(f"ratio PPO/collectors = {ppo / alone:.2f} (learner + sync overhead {1 - ppo / alone:.0%})")
    print(
        f"ratio collectors/raw env = {alone / raw:.2f} (policy forward, TorchRL transforms, Ray: {1 - alone / raw:.0%})"
    )
    print(f"ratio PPO/raw env = {ppo / raw:.2f} (target >= 0.8)")
    print(f"ratio async/sync = {fast / ppo:.2f}")


if __name__ == "__main__":
    main()
