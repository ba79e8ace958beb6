"""``fvla sweep-time``: how long sweeps of pipeline trials take at the step counts of a full run, from a short run.

An ablation launcher (launchers/ablate_*.sh) at the CPU defaults runs for hours; its expected wall time is measured
on a short run of it (e.g. ``SEEDS=0 launchers/ablate_gating.sh STORE pretrain_steps=60 align_steps=150
reference_steps=165 eval_episodes=2``) and scaled here, trial by trial:

- each training stage (pretrain, the students, the reference) = its fixed cost (its measured seconds in the trial's
  ``stages.json`` minus its steps x its step time) + the target steps x its step time, the step time being the
  run's batch over its median ``time/samples_per_s`` (``metrics.jsonl``);
- each evaluation: its seconds in ``--evaluations STAGES_JSON`` (a pipeline run at the target episode count, e.g. the
  main job's ``runs/pipeline/stages.json``: the same step names), else as measured;
- the trial's wall time: its trainings scheduled as the pipeline runs them (:data:`fvla_rl.stages.pipeline.TRAINING`,
  ``NEEDS``, the trial's ``concurrent`` slots), then its evaluations one after the other.

Caches the launcher builds before its trials and Hydra's start-up between trials are not in any ``stages.json``: the
launcher's own wall time minus the trials' gives them.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path


def step_seconds(run_dir: Path) -> float:
    """Seconds per optimizer step of a training run: its batch over its median logged samples per second."""
    batch = json.loads((run_dir / "config.json").read_text())["batch_size"]
    rates = []
    with open(run_dir / "metrics.jsonl") as f:
        for line in f:
            rate = json.loads(line).get("time/samples_per_s")
            if rate:
                rates.append(rate)
    if not rates:
        raise ValueError(f"{run_dir / 'metrics.jsonl'} logs no time/samples_per_s: cannot tell its step time")
    return batch / statistics.median(rates)


def run_dir(trial: Path, step: str, overrides: list[str]) -> Path:
    """The run directory a training step of a pipeline trial wrote: ``<trial>/<stage>/<name>``, the name from its
    recorded overrides (``default`` without one), as the pipeline passes ``run_root=<its root>``."""
    names = [o.split("=", 1)[1] for o in overrides if o.startswith("name=")]
    return trial / step.split("_")[0] / (names[-1] if names else "default")


def scaled_stages(trial: Path, steps: dict[str, int], evaluations: dict[str, float] | None = None) -> dict[str, float]:
    """Seconds of each step of a finished pipeline trial at ``steps`` (training step -> steps) and the evaluations'
    ``evaluations`` seconds (by step name); steps without a target keep their measured seconds."""
    done = json.loads((trial / "stages.json").read_text())
    out = {}
    for step, record in done.items():
        seconds = record["seconds"]
        if step in steps:
            run = run_dir(trial, step, record["overrides"])
            per_step = step_seconds(run)
            ran = json.loads((run / "config.json").read_text())["steps"]
            seconds = max(seconds - ran * per_step, 0.0) + steps[step] * per_step
        elif evaluations and step in evaluations:
            seconds = evaluations[step]
        out[step] = seconds
    return out


def trial_wall(seconds: dict[str, float], slots: int) -> float:
    """Wall seconds of a trial whose steps take ``seconds``: the trainings side by side in ``slots`` as the pipeline
    schedules them (in order, each after the step it needs), every other step after them, one at a time."""
    from fvla_rl.stages.pipeline import TRAINING, ready

    waiting = [s for s in TRAINING if s in seconds]
    running: dict[str, float] = {}  # step -> the time it ends
    now = 0.0
    while waiting or running:
        for step in ready(waiting, running):
            if len(running) >= max(slots, 1):
                break
            waiting.remove(step)
            running[step] = now + seconds[step]
        first = min(running, key=running.get)
        now = running.pop(first)
    return now + sum(v for k, v in seconds.items() if k not in TRAINING)


def trials(sweep: Path) -> list[Path]:
    """The finished pipeline trials of a sweep directory (``trial_<n>/stages.json``), in trial order."""
    found = [p for p in sweep.glob("trial_*") if (p / "stages.json").exists() and p.name[6:].isdigit()]
    return sorted(found, key=lambda p: int(p.name[6:]))


def main(argv: list[str] | None = None) -> int:
    from fvla_rl.stages.pipeline import PipelineConfig

    d = PipelineConfig()
    p = argparse.ArgumentParser(prog="fvla sweep-time", description=__doc__.split("\n\n")[0])
    p.add_argument("sweeps", nargs="+", type=Path, help="sweep directories of pipeline trials (trial_<n>/)")
    p.add_argument("--pretrain-steps", type=int, default=d.pretrain_steps)
    p.add_argument("--align-steps", type=int, default=d.align_steps, help="both students'")
    p.add_argument("--reference-steps", type=int, default=d.reference_steps)
    p.add_argument(
        "--evaluations",
        type=Path,
        help="a pipeline's stages.json at the target eval_episodes: its evaluate_<row> seconds replace the trials'",
    )
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    a = p.parse_args(argv)
    steps = {
        "pretrain": a.pretrain_steps,
        "align_jvpm": a.align_steps,
        "align_wo_jvpm": a.align_steps,
        "reference": a.reference_steps,
    }
    evaluations = None
    if a.evaluations:
        evaluations = {
            k: v["seconds"] for k, v in json.loads(a.evaluations.read_text()).items() if k.startswith("evaluate_")
        }
    rows = []
    for sweep in a.sweeps:
        found = trials(sweep)
        if not found:
            print(f"error: {sweep} has no finished pipeline trial (trial_<n>/stages.json)")
            return 2
        for trial in found:
            summary = json.loads((trial / "summary.json").read_text()) if (trial / "summary.json").exists() else {}
            slots = summary.get("config", {}).get("concurrent", d.concurrent)
            measured, at = scaled_stages(trial, {}), scaled_stages(trial, steps, evaluations)
            rows.append(
                {
                    "trial": f"{sweep.name}/{trial.name}",
                    "measured_s": round(trial_wall(measured, slots), 1),
                    "scaled_s": round(trial_wall(at, slots), 1),
                    "stages_s": {k: round(v, 1) for k, v in at.items()},
                }
            )
    if a.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(
        f"pretrain {a.pretrain_steps}, students {a.align_steps}, reference {a.reference_steps} steps; evaluations "
        f"{'from ' + str(a.evaluations) if a.evaluations else 'as measured'}\n"
    )
    print("| trial | measured (min) | scaled (min) | scaled stages (s) |\n|---|---:|---:|---|")
    for r in rows:
        stages = ", ".join(f"{k} {v:.0f}" for k, v in r["stages_s"].items())
        print(f"| {r['trial']} | {r['measured_s'] / 60:.1f} | {r['scaled_s'] / 60:.1f} | {stages} |")
    measured, scaled = (sum(r[k] for r in rows) / 60 for k in ("measured_s", "scaled_s"))
    print(f"\n{len(rows)} trials: {measured:.1f} min measured, {scaled:.1f} min scaled")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
