"""PPO's env throughput against the same Ray collectors without learning: the learner's and the weight sync's
share of an RL iteration.

Baseline: :func:`fvla_rl.collectors.rollouts.make_ray_collector` over the stage's macro-step envs and workers'
actors (built as the stage builds them), batches pulled back to back, nothing learned or pushed. Then the
`rl` stage itself (:func:`fvla_rl.stages.rl.rl`, evaluation off) with the same workers, batch size and seeds. Both
skip their first batch (the workers' env start-up). env frames/s counts env steps (chunks x the steps each ran).

    python -m fvla_rl.benchmarks.rl [--quick] [--policy DIR] [--task PushCube] [--iterations 6] [--frames-per-batch 32]

The policy is ``--policy DIR`` (a model directory of `fvla align`) or, by default, an untrained cpu-preset student
(:func:`fvla_rl.benchmarks.evaluate.save_untrained_policy`): a trained one costs the same per step.

Last lines: the phase table and ``ratio PPO/collectors = X.XX (learner + sync overhead Y%)``.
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


def main(argv=None) -> None:
    import ray

    from fvla_rl.benchmarks.evaluate import save_untrained_policy
    from fvla_rl.collectors.pool import init_ray
    from fvla_rl.stages.rl import RLConfig, rl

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
            alone = collectors_alone(cfg, iterations)
            res = rl(cfg)
        finally:
            ray.shutdown()
        rows = [json.loads(line) for line in (res.run_dir / "metrics.jsonl").read_text().splitlines()]
    # iteration 1 is the warm-up (env start-up, the critic-only update); the PPO updates are the timed ones
    timed = [r for r in rows if "time/collect_s" in r and r["step"] > 1]
    phases = {name: sum(r[f"time/{name}_s"] for r in timed) / len(timed) for name in ("collect", "learn", "sync")}
    wall = sum(phases.values())
    ppo = sum(
        r["time/env_frames_per_s"] * (r["time/collect_s"] + r["time/learn_s"] + r["time/sync_s"]) for r in timed
    ) / (wall * len(timed))
    print(f"\n| per PPO iteration ({len(timed)} timed) | seconds | share |\n| --- | ---: | ---: |")
    for name, sec in phases.items():
        print(f"| {name} | {sec:.2f} | {sec / wall:.0%} |")
    print(f"\n| env frames/s | value |\n| --- | ---: |\n| collectors alone | {alone:.1f} |\n| PPO loop | {ppo:.1f} |")
    print(f"load average after {os.getloadavg()[0]:.2f}")
    print(f"ratio PPO/collectors = {ppo / alone:.2f} (learner + sync overhead {1 - ppo / alone:.0%})")


if __name__ == "__main__":
    main()
