"""Hydra wiring shared by every stage: where the configs live, how a stage's Hydra app runs and where it writes.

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

One output tree: a run's Hydra record goes inside the directory the run writes. Each ``conf/<stage>.yaml`` sets
``hydra.run.dir`` to it and lists ``conf/common/output.yaml`` (what every stage shares) in its defaults:

    pretrain, align, reference, evaluate, rl   the run directory ``<run_root>/<stage>/<name>/``
    pipeline                                   its ``root/``
    tokenizer                                  its output directory ``out`` (default ``<store>/tokenizer/<preset>/``)
    collect                                    ``<store>.collect/``, beside the store: a store is created only in an
                                               empty directory, so nothing foreign goes into it

There, one record per invocation in ``.hydra/<date>_<time>/`` (``config.yaml``, ``hydra.yaml``, ``overrides.yaml``;
``hydra.output_subdir``): a resumed run keeps the record of the invocation that started it (the run directory's own
``config.json`` is what a resume is checked against), beside the job's log ``<stage>.log`` (appended by every
invocation). A multirun's trials write theirs where ``hydra.sweep.dir`` says, in
``<sweep dir>/<job.num>/.hydra/<date>_<time>/`` (:mod:`fvla_rl.runs.sweeps`). Under torchrun only rank 0 writes a
record. A run refused with a user error (exit 2) removes the directories Hydra created for it while they hold only
Hydra's files (:class:`MadeDirs`), so a mistyped path leaves nothing behind: a tokenizer pointed at a store that is
not collected yet would otherwise leave ``<store>/tokenizer/<preset>/`` behind, and ``fvla collect`` creates a store
only in an empty directory.

Resolvers of the YAML, registered when this module is imported: ``${fvla.or:a,b}`` (``a``, or ``b`` when ``a`` is
null or empty), ``${fvla.path:p}`` (``p`` normalised: ``data/store/`` is ``data/store``) and ``${fvla.rank0:v}``
(``v``, or null on a torchrun rank other than 0).
"""

from __future__ import annotations

import os
import sys
from dataclasses import fields
from pathlib import Path
from typing import Any, Callable

from hydra.experimental.callback import Callback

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

    resolvers = {
        "fvla.or": lambda a, b: a or b,
        "fvla.path": lambda p: os.path.normpath(str(p)),
        "fvla.rank0": lambda value: value if int(os.environ.get("RANK", "0")) == 0 else None,
    }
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
        return (
            f"{Path(run_root) / stage / name}: {exc.what.rstrip('.')}. "
            f"Lower the learning rate (lr={lr:g}) in a new run: "
            f"{rerun_command(stage, overrides, lr=lower, name=f'{name}-lr{lower}')} "
            "(or check the data: fvla store-summary)"
        )
    return str(exc)


class MadeDirs(Callback):
    """A Hydra callback (``hydra.callbacks`` of ``conf/common/output.yaml``): before Hydra creates a run's output
    directory (``on_run_start``, RUN mode), note which of its directories do not exist yet, deepest first, so that
    :func:`run_stage` can remove them again if the run is refused with a user error."""

    def on_run_start(self, config, **kwargs) -> None:
        from hydra.core.hydra_config import HydraConfig

        HydraConfig.instance().set_config(config)  # what run_job does first: hydra.run.dir may read ${hydra:...}
        path = Path(os.path.abspath(str(config.hydra.run.dir)))
        while not path.exists():
            _MADE.append(path)
            path = path.parent


_MADE: list[Path] = []  # the directories Hydra created for the run in progress (MadeDirs)


def _discard_made_dirs(output_dir: str | os.PathLike, job_name: str) -> None:
    """A run refused with a user error: if Hydra created ``output_dir`` for it and it holds nothing but Hydra's own
    files (``.hydra/`` and the job's log), remove it and the directories Hydra created above it."""
    import shutil

    out = Path(output_dir)
    if out not in _MADE or not out.is_dir() or not set(os.listdir(out)) <= {".hydra", f"{job_name}.log"}:
        return
    shutil.rmtree(out)
    for parent in _MADE[_MADE.index(out) + 1 :]:
        try:
            parent.rmdir()
        except OSError:  # not empty (another process wrote into it meanwhile): kept
            break


def run_stage(
    stage: str,
    fn: Callable[[Any], Any],
    argv: list[str] | None = None,
    interrupted: str = "interrupted: rerun the same command to continue.",
) -> None:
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
        out_dir, job_name = hc.runtime.output_dir, hc.job.name
        # what the user typed, as typed (interpolations unresolved): the task's overrides, then the hydra.* ones but
        # the one Hydra adds (hydra.mode)
        typed = [
            *OmegaConf.to_container(hc.overrides.task),
            *(o for o in OmegaConf.to_container(hc.overrides.hydra) if not o.startswith("hydra.mode=")),
        ]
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
                if int(os.environ.get("RANK", "0")) == 0:  # under torchrun, rank 0 owns the run directory
                    _discard_made_dirs(out_dir, job_name)
                raise SystemExit(2) from None
            raise
        if trial:
            sweeps.record_trial(result=result, value=objective(result))
        return objective(result)

    # hydra.main() reads its command line from sys.argv: the CLI's argv goes there for the call
    saved = sys.argv
    sys.argv = [saved[0] if saved else f"fvla {stage}", *argv]
    _MADE.clear()
    try:
        hydra.main(config_path=CONF_PATH, config_name=stage, version_base="1.3")(task)()
    finally:
        sys.argv = saved
        _MADE.clear()
