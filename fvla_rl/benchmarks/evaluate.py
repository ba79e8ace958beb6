"""Closed-loop evaluation throughput with 2 Ray workers vs 1: the same saved policy, seeds and episodes.

Both runs go through the stage's library function, :func:`fvla_rl.stages.evaluate.evaluate`, with only
``workers`` changed; episodes/s = episodes / the seconds it reports (from dispatching the first episode to
the last result: the workers' env start-up is included, as in a real evaluation). Both runs must give
the same episodes (each job seeds its scene and the policy's noise); the benchmark checks it.

The policy is ``--policy DIR`` (a model directory of `fvla align`) or, by default, an untrained student of
the ``cpu`` preset (tiny Qwen3-VL, 64x64 views) saved with :class:`~fvla_rl.models.policy.FutureVLAPolicy`:
its cost per replanning step is a trained one's; its success rate means nothing.

    python -m fvla_rl.benchmarks.evaluate [--quick] [--episodes 16] [--tasks PushCube] [--policy DIR]

It then measures the steady state too: a :class:`~fvla_rl.collectors.evaluation.PolicyEvaluator` (the pool that
``eval_every`` keeps alive during training) runs one warm-up episode per worker, then the same episodes; only
those are timed, so the ratio is the episodes' parallel speed-up without the workers' env start-up.

Last lines: ``ratio 2w/1w = X.XX (target >= 1.7)`` and the steady-state ratio.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path


def save_untrained_policy(directory: Path) -> Path:
    """A cpu-preset student with identity action statistics, saved as a policy directory."""
    import torch

    from fvla_rl.models import presets
    from fvla_rl.models.normalizer import Normalizer
    from fvla_rl.models.policy import FutureVLAPolicy

    torch.manual_seed(0)
    student = presets.build_student(presets.get_preset("cpu")).eval()
    action_dim = student.head.action_dim
    FutureVLAPolicy(
        student, Normalizer.from_stats("mean_std", {"mean": [0.0] * action_dim, "std": [1.0] * action_dim})
    ).save(directory)
    return directory


def main(argv=None) -> None:
    import ray

    from fvla_rl.collectors.pool import init_ray
    from fvla_rl.stages.evaluate import EvaluateConfig, evaluate

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--quick", action="store_true", help="a smoke run: 4 episodes of at most 8 steps (one replanning each)"
    )
    p.add_argument("--policy", default=None, help="a policy model directory (default: an untrained cpu-preset student)")
    p.add_argument("--tasks", nargs="+", default=["PushCube"])
    p.add_argument("--episodes", type=int, default=None, help="episodes per task (default 16; 4 with --quick)")
    p.add_argument(
        "--max-steps", type=int, default=None, help="env steps per episode (default: the task's; 8 with --quick)"
    )
    p.add_argument(
        "--execute-steps",
        type=int,
        default=8,
        help="actions executed per chunk before replanning (the stage's default)",
    )
    p.add_argument("--resolution", type=int, default=64)
    args = p.parse_args(argv)
    episodes = args.episodes or (4 if args.quick else 16)
    max_steps = args.max_steps or (8 if args.quick else None)
    print(
        f"evaluate {args.tasks}: {episodes} episodes per task, max_steps {max_steps or 'task default'}, execute_steps "
        f"{args.execute_steps}, {args.resolution}x{args.resolution}; load average {os.getloadavg()[0]:.2f}"
    )

    import time

    from fvla_rl.collectors.evaluation import PolicyEvaluator, seed_range
    from fvla_rl.envs.maniskill import canonical_task

    results, steady = {}, {}
    with tempfile.TemporaryDirectory(prefix="fvla_bench_evaluate_") as tmp:
        policy = args.policy or str(save_untrained_policy(Path(tmp) / "policy"))
        init_ray(num_cpus=2)  # the larger worker count first: both runs share this Ray
        try:
            for workers in (1, 2):
                cfg = EvaluateConfig(
                    policy=policy,
                    store=None,
                    tasks=args.tasks,
                    resolution=args.resolution,
                    episodes_per_task=episodes,
                    execute_steps=args.execute_steps,
                    max_steps=max_steps,
                    workers=workers,
                    videos_per_task=0,
                    name=f"workers{workers}",
                    run_root=tmp,
                    progress=False,
                )
                results[workers] = evaluate(cfg)
            tasks = [canonical_task(t) for t in args.tasks]
            for workers in (1, 2):
                warm = seed_range(tasks[:1], 99_990, workers)  # one start-up episode per worker
                with PolicyEvaluator(warm, args.resolution, workers, args.execute_steps, max_steps) as ev:
                    ev(policy)
                    ev.seeds = seed_range(tasks, 100_000, episodes)
                    t0 = time.perf_counter()
                    ev(policy)
                    steady[workers] = len(tasks) * episodes / (time.perf_counter() - t0)
        finally:
            ray.shutdown()

    def rate(w):
        return results[w]["overall"]["episodes"] / results[w]["seconds"]

    same = all(results[1]["tasks"][t]["runs"] == results[2]["tasks"][t]["runs"] for t in results[1]["tasks"])
    steps = sum(r["length"] for t in results[1]["tasks"].values() for r in t["runs"])
    print(
        f"\n| evaluate ({results[1]['overall']['episodes']} episodes, {steps} env steps) | seconds | episodes/s |\n"
        "| --- | ---: | ---: |"
    )
    for w in (1, 2):
        print(f"| {w} Ray worker{'s' if w > 1 else ''} | {results[w]['seconds']:.1f} | {rate(w):.3f} |")
    print(f"same episodes with 1 and 2 workers: {'yes' if same else 'NO'}; load average after {os.getloadavg()[0]:.2f}")
    print(f"ratio 2w/1w = {rate(2) / rate(1):.2f} (target >= 1.7)")
    print(
        f"steady state (workers started, envs built): 1 worker {steady[1]:.3f}, 2 workers {steady[2]:.3f} episodes/s; "
        f"ratio 2w/1w = {steady[2] / steady[1]:.2f}"
    )
    if not same:
        raise SystemExit("the 1- and 2-worker evaluations gave different episodes for the same seeds")


if __name__ == "__main__":
    main()
