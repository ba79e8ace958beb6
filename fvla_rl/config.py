"""Hydra wiring shared by every stage: where the configs live and how a stage's Hydra app runs.

Schema in Python (each stage's config dataclass, registered by :func:`register_stage` in Hydra's ConfigStore as
``<stage>_schema``), values in YAML under ``conf/`` at the top of the repository, which installs as the package
``fvla_rl.conf`` and is loaded as ``pkg://fvla_rl.conf`` (so a non-editable install finds it too).

Every stage module ends with ``def main(argv=None): run_stage("<stage>", fn, argv)``;
``fvla <stage> [overrides]`` and ``python -m fvla_rl.stages.<stage> [overrides]`` both land there, in a
``hydra.main`` app of ``conf/<stage>.yaml``.

Config groups are YAML files, chosen on the command line like any field, e.g.
``fvla pretrain model=paper head=oft ablation=c recon_frame=last``. Each option file (``# @package _global_``)
sets a few of the stage's schema fields, merged after the stage's YAML and before the command line (a stage's
defaults list names its groups after ``_self_``): ``model=cpu`` is the YAML's values, ``model=paper`` replaces the
ones the paper gives, and ``model=paper lr=2e-5`` still wins over both. The groups every stage reads alike are at the
root of ``conf/`` (``head/``, ``ablation/``, ``recon_frame/``); ``model`` means another preset per stage, so its
options live in a directory that the stage's YAML puts on its search path (``hydra.searchpath``):
``conf/pretrain_align/model/`` (pretrain and align: one paper training protocol), ``conf/<stage>/model/`` for
collect, tokenizer, rl and the pipeline. Each such directory is a package (``fvla_rl.conf.<dir>``, listed in
``pyproject.toml``). ``fvla <stage> --info defaults`` lists the choices; the run's ``hydra.yaml`` records them
(``runtime.choices``).

``conf/common/output.yaml``, in every stage's defaults, holds the Hydra settings every stage shares: under torchrun
only rank 0 writes Hydra's ``.hydra/`` record (``${fvla.rank0:v}``: ``v``, or null on a torchrun rank other than 0; the
resolvers of the YAML are registered when this module is imported).
"""

from __future__ import annotations

import os
import sys
from dataclasses import fields
from pathlib import Path
from typing import Any, Callable

CONF_PACKAGE = "fvla_rl.conf"
CONF_PATH = f"pkg://{CONF_PACKAGE}"


def conf_dir() -> Path:
    """The directory of the installed configs (``conf/`` in a checkout)."""
    import importlib.resources

    return Path(str(importlib.resources.files(CONF_PACKAGE)))


def _register_resolvers() -> None:
    """The resolvers of ``conf/``'s YAML (module docstring). Registered when this module is imported, as Hydra registers
    its ``now``: a Ray launcher's worker resolves a trial's ``hydra.output_subdir`` after unpickling the task, which
    imports this module."""
    from omegaconf import OmegaConf

    resolvers = {"fvla.rank0": lambda value: value if int(os.environ.get("RANK", "0")) == 0 else None}
    for name, fn in resolvers.items():
        if not OmegaConf.has_resolver(name):
            OmegaConf.register_new_resolver(name, fn)


_register_resolvers()


def register_stage(stage: str) -> type:
    """Register ``<stage>_schema`` (the stage's ``SCHEMA`` dataclass, the first entry of its defaults list) in Hydra's
    ConfigStore: the schema class."""
    import importlib

    from hydra.core.config_store import ConfigStore

    schema = importlib.import_module(f"fvla_rl.stages.{stage}").SCHEMA
    ConfigStore.instance().store(name=f"{stage}_schema", node=schema)
    return schema


def compose_stage(stage: str, overrides: list[str] | tuple[str, ...] = ()):
    """The schema dataclass of ``conf/<stage>.yaml`` with ``overrides``: the config ``fvla <stage> overrides``
    would run with (the pipeline composes its stages this way, so their defaults are the CLI's)."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import OmegaConf

    schema = register_stage(stage)
    outer = GlobalHydra.instance().is_initialized()
    if outer:  # inside a running Hydra app (the pipeline's own): compose with a fresh instance
        hydra_state = GlobalHydra.instance().hydra
        GlobalHydra.instance().clear()
    try:
        with initialize_config_module(CONF_PACKAGE, version_base="1.3"):
            cfg = compose(stage, overrides=list(overrides))
    finally:
        if outer:
            GlobalHydra.instance().initialize(hydra_state)
    return schema(**OmegaConf.to_container(cfg, resolve=True))


def objective(result) -> float | None:
    """What a sweeper optimises (the Optuna sweeper reads a job's return value): a stage result's ``objective``
    (pretrain / align: the final held-out action loss, to minimise; the pipeline: closed-loop success, to maximise)."""
    value = result.get("objective") if isinstance(result, dict) else getattr(result, "objective", None)
    return None if value is None else float(value)


def user_errors() -> tuple[type[BaseException], ...]:
    """Errors that are the user's to fix: printed as one ``error:`` line (exit 2), not a traceback.

    A damaged store or model directory, a missing file, a bad value; a run directory that is locked, damaged or was
    started with another config (:class:`~fvla_rl.runs.RunError`); a loss that went NaN (the run stopped cleanly,
    its last good checkpoint kept: :class:`~fvla_rl.runs.NonFiniteLossError`)."""
    from fvla_rl.data.store import StoreError
    from fvla_rl.models.checkpoint import CheckpointError
    from fvla_rl.runs.checkpoint import NonFiniteLossError
    from fvla_rl.runs.rundir import RunError

    return StoreError, CheckpointError, RunError, NonFiniteLossError, FileNotFoundError, ValueError


def rerun_command(stage: str, overrides: list[str], **changes: str) -> str:
    """The shell command ``fvla <stage> <overrides>`` with ``changes`` replacing (or adding) those keys."""
    import shlex

    def key(o: str) -> str:
        return o.split("=", 1)[0].lstrip("+~")

    kept = [o for o in overrides if key(o) not in changes]
    return " ".join(["fvla", stage] + [shlex.quote(o) for o in kept + [f"{k}={v}" for k, v in changes.items()]])


def error_line(exc: BaseException, stage: str, cfg: Any, overrides: list[str]) -> str:
    """The one line a user error prints. A non-finite loss gets the command of a new run at a tenth of the learning
    rate: rerunning the same command would resume into the same NaN, and the run directory refuses another ``lr``."""
    from fvla_rl.runs.checkpoint import NonFiniteLossError

    lr, name, run_root = (getattr(cfg, k, None) for k in ("lr", "name", "run_root"))
    if isinstance(exc, NonFiniteLossError) and isinstance(lr, (int, float)) and name and run_root:
        lower = f"{lr / 10:.3g}"
        return (f"{Path(run_root) / stage / name}: {exc.what.rstrip('.')}. Lower the learning rate (lr={lr:g}) in a new run: "
                f"{rerun_command(stage, overrides, lr=lower, name=f'{name}-lr{lower}')} (or check the data: fvla store-summary)")
    return str(exc)


def run_stage(stage: str, fn: Callable[[Any], Any], argv: list[str] | None = None,
              interrupted: str = "interrupted: rerun the same command to continue.") -> None:
    """Run ``fn(SCHEMA(**cfg))`` as the Hydra app ``conf/<stage>.yaml`` (``hydra.main``) with ``argv`` as its
    command line (default: ``sys.argv[1:]``).

    Exits 2 with the message for a user error (:func:`user_errors`) and 130 on Ctrl-C. A multirun's trials record
    their outcome (:mod:`fvla_rl.runs.sweeps`) and re-raise, so Hydra goes on with the others.
    """
    import hydra
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    schema = register_stage(stage)
    argv = list(sys.argv[1:] if argv is None else argv)

    def task(dcfg):
        from fvla_rl.runs import sweeps

        trial = sweeps.in_multirun()
        hc = HydraConfig.get()
        # what the user typed, as typed (interpolations unresolved): the task's overrides, then the hydra.* ones but
        # the one Hydra adds (hydra.mode)
        typed = [*OmegaConf.to_container(hc.overrides.task),
                 *(o for o in OmegaConf.to_container(hc.overrides.hydra) if not o.startswith("hydra.mode="))]
        cfg = None
        try:
            values = OmegaConf.to_container(dcfg, resolve=True)
            if trial and "tags" in {f.name for f in fields(schema)}:
                values["tags"] = list(values.get("tags") or []) + sweeps.sweep_tags()
            cfg = schema(**values)
            result = fn(cfg)
        except KeyboardInterrupt:
            print(f"\n{interrupted}", file=sys.stderr)
            raise SystemExit(130) from None
        except Exception as exc:
            if trial:  # a sweep's trial: recorded for `fvla sweep-summary`, and Hydra goes on with the other trials
                sweeps.record_trial(error=exc)
                raise
            if isinstance(exc, user_errors()):
                print(f"error: {error_line(exc, stage, cfg, typed)}", file=sys.stderr)
                raise SystemExit(2) from None
            raise
        if trial:
            sweeps.record_trial(result=result, value=objective(result))
        return objective(result)

    # hydra.main() reads its command line from sys.argv: the CLI's argv goes there for the call
    saved = sys.argv
    sys.argv = [saved[0] if saved else f"fvla {stage}", *argv]
    try:
        hydra.main(config_path=CONF_PATH, config_name=stage, version_base="1.3")(task)()
    finally:
        sys.argv = saved
