"""The one logging path of the training stages: ``metrics.jsonl`` in the run directory (always, the record
that plots and resume read) plus a TorchRL logger (``torchrl.record.loggers``):

    logger="wandb"  WandbLogger, offline by default, files under <run>/wandb (``wandb sync <run>/wandb/offline-run-*``
                    uploads them later); online when ``wandb_mode="online"`` and the user is logged in
    logger="csv"    CSVLogger under <run>/csv (no wandb at all)
    logger="none"   metrics.jsonl only

Runs are grouped by experiment (wandb ``group``) and stage (``job_type``); the resolved config goes to wandb.
"""

from __future__ import annotations

import os
from typing import Any

from fvla_rl.atomic import atomic_write_text
from fvla_rl.runs.rundir import RunDir


def make_torchrl_logger(
    kind: str,
    run: RunDir,
    stage: str,
    experiment: str,
    wandb_mode: str = "offline",
    project: str = "fvla_rl",
    tags: list[str] | None = None,
):
    if kind == "none":
        return None
    if kind == "csv":
        from torchrl.record.loggers import CSVLogger

        return CSVLogger(exp_name=run.path.name, log_dir=str(run.path / "csv"))
    if kind == "wandb":
        if wandb_mode not in ("offline", "online"):
            raise ValueError(f"wandb_mode must be 'offline' or 'online', got {wandb_mode!r}")
        os.environ["WANDB_MODE"] = wandb_mode  # read by wandb at init (TorchRL's offline flag sets "dryrun")
        os.environ.setdefault("WANDB_SILENT", "true")
        from torchrl.record.loggers import WandbLogger

        return WandbLogger(
            exp_name=run.path.name,
            offline=wandb_mode == "offline",
            save_dir=str(run.path),
            project=project,
            group=experiment,
            job_type=stage,
            config=run.config,
            id=_run_id(run),
            log_env_packages=False,
            tags=list(tags or []) or None,
        )
    raise ValueError(f"logger must be 'wandb', 'csv' or 'none', got {kind!r}")


def _run_id(run: RunDir) -> str:
    """A stable wandb id per run directory, so a resumed run logs into the same wandb run."""
    path = run.path / "wandb_id.txt"
    if not path.exists():
        import uuid

        atomic_write_text(path, uuid.uuid4().hex[:12])
    return path.read_text().strip()


class RunLogger:
    """``log(metrics, step)`` -> metrics.jsonl and the TorchRL logger; ``close()`` finishes the wandb run."""

    def __init__(
        self,
        run: RunDir | None,
        stage: str,
        experiment: str,
        kind: str = "wandb",
        wandb_mode: str = "offline",
        tags: list[str] | None = None,
    ):
        """``run=None``: a process that logs nothing (a DDP rank other than 0)."""
        self.run = run
        self.logger = (
            make_torchrl_logger(kind, run, stage, experiment, wandb_mode, tags=tags) if run is not None else None
        )

    def log(self, metrics: dict[str, Any], step: int) -> None:
        if self.run is None:
            return
        self.run.log(metrics, step)
        if self.logger is not None:
            for name, value in metrics.items():
                if isinstance(value, (int, float)) or getattr(value, "numel", lambda: 0)() == 1:
                    self.logger.log_scalar(name, float(value), step=step)

    def log_video(self, name: str, video, step: int) -> None:
        if self.logger is not None:
            self.logger.log_video(name, video, step=step)

    def close(self) -> None:
        exp = getattr(self.logger, "experiment", None)
        if exp is not None and hasattr(exp, "finish"):
            exp.finish()
