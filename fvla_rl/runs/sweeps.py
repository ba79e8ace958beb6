"""Sweeps: every trial of a Hydra multirun (basic or Ray launcher, basic or Optuna sweeper) records what it did,
and ``fvla sweep-summary DIR`` turns a sweep directory (finished or not) into a table and a plot.

    <hydra.sweep.dir>/
        multirun.yaml                Hydra's record of the sweep
        <job.num>/.hydra/<date>_<time>/overrides.yaml   the trial's overrides (its swept values among them), one
                                     record per invocation (conf/common/output.yaml): a rerun of the sweep adds one
        <job.num>/trial.json         written by the trial when it ends: objective, run directory, or the error

A trial that crashed (an exception, a NaN stop) writes its error and re-raises, so Hydra marks it failed and runs
the others; one without ``trial.json`` is still running (or was killed). The table shows, per trial, the values
that differ between trials, the status, the final losses of its run (``metrics.jsonl``), the closed-loop success
with its 95% interval where the trial evaluated (a pipeline trial), the objective and the run directory.
"""

from __future__ import annotations

import json
import math
import traceback
from pathlib import Path

from fvla_rl.atomic import atomic_write, atomic_write_json

TRIAL = "trial.json"


def in_multirun() -> bool:
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    return HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN


def sweep_tags() -> list[str]:
    """Inside a Hydra multirun job: its swept values (``recon_weight=0.5``), which tag its wandb run.

    Swept: the keys given a sweep (``a=1,2``, ``interval(..)``) on the sweep's command line (``multirun.yaml``, which
    the basic sweeper writes with any launcher); without that record (the Optuna sweeper) every override of the job."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from omegaconf import OmegaConf

    if not in_multirun():
        return []
    hc = HydraConfig.get()
    parser = OverridesParser.create()
    job = [(o.key_or_group, raw) for o, raw in zip(parser.parse_overrides(list(hc.overrides.task)), hc.overrides.task)]
    record = Path(hc.sweep.dir) / "multirun.yaml"
    if not record.exists():
        return [raw for key, raw in job if not key.startswith("hydra")]
    swept = {
        o.key_or_group
        for o in parser.parse_overrides(list(OmegaConf.load(record).hydra.overrides.task))
        if o.is_sweep_override()
    }
    return [raw for key, raw in job if key in swept]


def record_trial(result=None, value: float | None = None, error: BaseException | None = None) -> None:
    """Write this multirun job's ``trial.json`` (atomically) in its Hydra output directory."""
    from hydra.core.hydra_config import HydraConfig

    out = Path(HydraConfig.get().runtime.output_dir)
    if error is not None:
        record = {
            "status": "failed",
            "error": f"{type(error).__name__}: {error}",
            "traceback": "".join(traceback.format_exception(error))[-4000:],
        }
    else:
        run_dir = result.get("root") if isinstance(result, dict) else getattr(result, "run_dir", None)
        record = {
            "status": "ok",
            "objective": value,
            "run_dir": None if run_dir is None else str(Path(run_dir).resolve()),
        }
    atomic_write_json(out / TRIAL, record)


def _overrides(job: Path) -> dict[str, str]:
    """The trial's overrides: its latest record's (``.hydra/<date>_<time>/overrides.yaml``), or
    ``.hydra/overrides.yaml`` (Hydra's default ``hydra.output_subdir``)."""
    import yaml

    records = sorted(job.glob(".hydra/*/overrides.yaml")) or [job / ".hydra" / "overrides.yaml"]
    path = records[-1]
    items = yaml.safe_load(path.read_text()) if path.exists() else []
    return dict(o.split("=", 1) for o in items or [] if "=" in o and not o.startswith(("hydra.", "hydra/")))


def _last_metrics(run_dir: Path) -> dict:
    rows, last = run_dir / "metrics.jsonl", {}
    if rows.exists():
        for line in rows.read_text().splitlines():
            try:
                last.update(json.loads(line))
            except json.JSONDecodeError:  # a line cut by a kill: the rows before it still count
                break
    return last


def _success(run_dir: Path) -> tuple[float, list] | None:
    summary = run_dir / "summary.json"  # a pipeline trial: its variant's student (wo/ JVPM for ablation=a)
    if summary.exists():
        s = json.loads(summary.read_text())
        student = s.get("student", "jvpm")
        if student in s.get("success", {}):
            return s["success"][student]["overall"], s["ci95"][student]
    return None


def summarize(sweep_dir: str | Path) -> list[dict]:
    """One row per trial (job directory) of the sweep, in job order."""
    root = Path(sweep_dir)
    jobs = (
        sorted((p for p in root.iterdir() if p.is_dir() and p.name.isdigit()), key=lambda p: int(p.name))
        if root.is_dir()
        else []
    )
    if not jobs:
        raise FileNotFoundError(
            f"{root} has no trial directories (0/, 1/, ...): give the sweep's hydra.sweep.dir (the launchers print it)"
        )
    rows = []
    for job in jobs:
        row = {
            "trial": int(job.name),
            "overrides": _overrides(job),
            "status": "running or killed",
            "objective": None,
            "run_dir": None,
            "losses": {},
            "success": None,
            "error": None,
        }
        if (job / TRIAL).exists():
            rec = json.loads((job / TRIAL).read_text())
            row.update(
                status=rec["status"], objective=rec.get("objective"), run_dir=rec.get("run_dir"), error=rec.get("error")
            )
        if row["run_dir"]:
            run = Path(row["run_dir"])
            metrics_dir = run if (run / "metrics.jsonl").exists() else run / "pretrain" / "default"
            last = _last_metrics(metrics_dir)
            row["losses"] = {k: v for k, v in last.items() if k in ("train/loss", "val/loss_action", "val/loss_recon")}
            row["success"] = _success(run)
        rows.append(row)
    swept = sorted(
        {k for r in rows for k in r["overrides"] if len({r2["overrides"].get(k) for r2 in rows}) > 1 or len(rows) == 1}
    )
    for r in rows:
        r["swept"] = {k: r["overrides"].get(k) for k in swept}
    return rows


def format_summary(rows: list[dict]) -> str:
    swept = list(rows[0]["swept"]) if rows else []
    loss_keys = sorted({k for r in rows for k in r["losses"]})
    head = ["trial", *swept, "status", *loss_keys, "success (95% CI)", "objective", "run directory"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def num(v):
        return "" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.4f}"

    for r in rows:
        succ = (
            ""
            if r["success"] is None
            else f"{r['success'][0]:.0%} [{r['success'][1][0]:.0%}, {r['success'][1][1]:.0%}]"
        )
        status = r["status"] if r["status"] != "failed" else f"failed: {r['error']}"
        cells = [
            str(r["trial"]),
            *(str(r["swept"][k]) for k in swept),
            status,
            *(num(r["losses"].get(k)) for k in loss_keys),
            succ,
            num(r["objective"]),
            r["run_dir"] or "",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_summary(rows: list[dict], path: str | Path) -> Path | None:
    """The objective (and success, where there is one) against the first numeric swept value; None if nothing to
    plot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def as_float(v):
        try:
            return float(v)
        except (TypeError, ValueError):
            return None

    keys = [k for k in (rows[0]["swept"] if rows else {}) if all(as_float(r["swept"][k]) is not None for r in rows)]
    done = [r for r in rows if r["status"] == "ok" and r["objective"] is not None]
    if not keys or not done:
        return None
    key = keys[0]
    done.sort(key=lambda r: as_float(r["swept"][key]))
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot([as_float(r["swept"][key]) for r in done], [r["objective"] for r in done], "o-")
    ax.set_xlabel(key)
    ax.set_ylabel("objective")
    for r in rows:
        if r["status"] == "failed" and as_float(r["swept"][key]) is not None:
            ax.axvline(as_float(r["swept"][key]), color="red", alpha=0.3, ls="--")
    ax.set_title(
        f"{len(done)} of {len(rows)} trials finished"
        + (" (red: failed)" if any(r["status"] == "failed" for r in rows) else "")
    )
    fig.tight_layout()
    path = Path(path)
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=110))
    plt.close(fig)
    return path
