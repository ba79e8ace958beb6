"""Report on motion-planning demonstrations: planner success, conversion success, length, time.

    python -m fvla_rl.benchmarks.demos [--tasks PickCube PushCube ...] [--seeds 0-4] [--resolution 64]
                                       [--control-mode pd_ee_delta_pose] [--quick] [--compare-planning]

Prints a markdown table (one row per task) and, on its last line, the ratio of planned episodes
that conversion kept. ``--quick`` (2 tasks x 1 seed at 64x64) finishes in well under a minute.
``--compare-planning`` also times planning directly in a rendering ``pd_joint_pos`` env against the
recorder's state-only planner + rendering replay (the choice documented in fvla_rl.envs.demos).
"""

from __future__ import annotations

import argparse
import logging
import time
import warnings

REQUIRED_TASKS = ["PickCube", "PushCube", "PullCube", "StackCube", "LiftPegUpright", "PlugCharger"]
QUICK_TASKS = ["PickCube", "PushCube"]


def parse_seeds(text: str) -> list[int]:
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if "-" in part:
            lo, hi = part.split("-")
            seeds.extend(range(int(lo), int(hi) + 1))
        elif part:
            seeds.append(int(part))
    return seeds


def _quiet() -> None:
    warnings.filterwarnings("ignore")
    from mani_skill.utils.logging_utils import logger  # named "mani_skill " (trailing space)

    logger.setLevel(logging.ERROR)


def bench_task(task: str, seeds: list[int], resolution: int, control_mode: str) -> dict:
    from fvla_rl.envs.demos import DemoRecorder

    rec = DemoRecorder(task, resolution=resolution, control_mode=control_mode)
    results = [rec.record(s) for s in seeds]
    rec.close()
    kept = [r for r in results if r.episode is not None]
    planned = [r for r in results if r.planner_success]
    mean = lambda xs: sum(xs) / len(xs) if xs else float("nan")  # noqa: E731
    return dict(
        task=rec.task,
        n=len(results),
        planned=len(planned),
        kept=len(kept),
        length=mean([r.length for r in kept]),
        plan_length=mean([r.plan_length for r in planned]),
        plan_s=mean([r.plan_seconds for r in results]),
        total_s=mean([r.total_seconds for r in results]),
        make_s=rec.make_seconds,
        failed_seeds=[r.seed for r in results if r.episode is None],
    )


def compare_planning(task: str, seeds: list[int], resolution: int) -> str:
    """Direct: plan in a rendering pd_joint_pos env. Separate: state-only plan + rendering replay."""
    from fvla_rl.envs.demos import DemoRecorder, solution_for
    from fvla_rl.envs.maniskill import make_gym_env

    rec = DemoRecorder(task, resolution=resolution, control_mode="pd_joint_pos")
    sep = [rec.record(s) for s in seeds]
    rec.close()
    env = make_gym_env(
        task, resolution=resolution, control_mode="pd_joint_pos", obs_mode="rgb", max_episode_steps=100_000
    )
    solve, direct = solution_for(task), []
    for s in seeds:
        t0 = time.perf_counter()
        solve(env, seed=s)
        direct.append(time.perf_counter() - t0)
    env.close()
    n = len(seeds)
    return (
        f"planning comparison ({task}, {n} seeds, {resolution}x{resolution}, target pd_joint_pos): "
        f"state-only plan {sum(r.plan_seconds for r in sep) / n:.2f} s + rendering replay "
        f"= {sum(r.total_seconds for r in sep) / n:.2f} s/episode; planning in a rendering env "
        f"{sum(direct) / n:.2f} s/episode"
    )


def table(rows: list[dict]) -> str:
    head = (
        "| task | seeds | planner ok | converted ok | mean length (frames) | mean plan length "
        "| plan s/ep | total s/ep | env build s | failed seeds |"
    )
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        lines.append(
            f"| {r['task']} | {r['n']} | {r['planned']}/{r['n']} | {r['kept']}/{r['planned']} | "
            f"{r['length']:.1f} | {r['plan_length']:.1f} | {r['plan_s']:.2f} | {r['total_s']:.2f} | "
            f"{r['make_s']:.1f} | {r['failed_seeds'] or '-'} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=None, help=f"default: {' '.join(REQUIRED_TASKS)}")
    p.add_argument("--seeds", default="0-4", help="e.g. 0-4 or 0,3,7")
    p.add_argument("--resolution", type=int, default=64)
    p.add_argument("--control-mode", default="pd_ee_delta_pose")
    p.add_argument("--quick", action="store_true", help="2 tasks x 1 seed at 64x64")
    p.add_argument("--compare-planning", action="store_true")
    args = p.parse_args(argv)
    _quiet()
    if args.quick:
        tasks, seeds, res = args.tasks or QUICK_TASKS, [0], 64
    else:
        tasks, seeds, res = args.tasks or REQUIRED_TASKS, parse_seeds(args.seeds), args.resolution
    t0 = time.perf_counter()
    rows = []
    for task in tasks:
        rows.append(bench_task(task, seeds, res, args.control_mode))
        print(
            f"done {rows[-1]['task']}: kept {rows[-1]['kept']}/{rows[-1]['n']} "
            f"({time.perf_counter() - t0:.0f} s elapsed)",
            flush=True,
        )
    print(f"\n{args.control_mode}, {res}x{res}, seeds {seeds[0]}-{seeds[-1]}, wall {time.perf_counter() - t0:.0f} s\n")
    print(table(rows))
    if args.compare_planning:
        print("\n" + compare_planning(tasks[0], seeds, res))
    planned, kept, n = (sum(r[k] for r in rows) for k in ("planned", "kept", "n"))
    print(f"\nplanner succeeded {planned}/{n}; conversion kept {kept}/{planned} episodes")


if __name__ == "__main__":
    main()
