"""Hydra wiring shared by every stage: where the configs live and how a stage's Hydra app runs.

Schema in Python (each stage's config dataclass, registered by that stage as ``<stage>_schema``),
values in YAML under ``conf/`` at the top of the repository, which installs as the package
``fvla_rl.conf`` and is loaded as ``pkg://fvla_rl.conf`` (so a non-editable install finds it too).

Every stage module ends with ``def main(argv=None): return run_stage("<stage>", Schema, fn, argv)``;
``fvla <stage> [overrides]`` and ``python -m fvla_rl.stages.<stage> [overrides]`` both land there.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Callable

CONF_PACKAGE = "fvla_rl.conf"
CONF_PATH = f"pkg://{CONF_PACKAGE}"


def conf_dir() -> Path:
    """The directory of the installed configs (``conf/`` in a checkout)."""
    import importlib.resources

    return Path(str(importlib.resources.files(CONF_PACKAGE)))


def register_schema(stage: str, schema: type) -> None:
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name=f"{stage}_schema", node=schema)


def compose_stage(stage: str, overrides: list[str] | tuple[str, ...] = ()):
    """The schema dataclass of ``conf/<stage>.yaml`` with ``overrides``: the config ``fvla <stage> overrides``
    would run with (the pipeline composes its stages this way, so their defaults are the CLI's)."""
    import importlib

    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import OmegaConf

    schema = importlib.import_module(f"fvla_rl.stages.{stage}").SCHEMA
    register_schema(stage, schema)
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


def user_errors() -> tuple[type[BaseException], ...]:
    """Errors that are the user's to fix: printed as one ``error:`` line (exit 2), not a traceback."""
    from fvla_rl.data.store import StoreError
    from fvla_rl.models.checkpoint import CheckpointError

    return StoreError, CheckpointError, FileNotFoundError, ValueError


def run_stage(stage: str, schema: type, fn: Callable[[Any], Any], argv: list[str] | None = None,
              interrupted: str = "interrupted: rerun the same command to continue.") -> None:
    """Run ``fn(schema(**cfg))`` as the Hydra app ``conf/<stage>.yaml`` with ``argv`` as its overrides.

    Exits 2 with the message for a user error (:func:`user_errors`) and 130 on Ctrl-C.
    """
    from hydra import version
    from hydra._internal.utils import _run_hydra, get_args_parser
    from omegaconf import OmegaConf

    version.setbase("1.3")  # what @hydra.main(version_base="1.3") sets: no chdir into the run directory

    register_schema(stage, schema)

    def task(dcfg) -> None:
        try:
            cfg = schema(**OmegaConf.to_container(dcfg, resolve=True))
            fn(cfg)
        except KeyboardInterrupt:
            print(f"\n{interrupted}", file=sys.stderr)
            raise SystemExit(130) from None
        except user_errors() as exc:
            print(f"error: {exc}", file=sys.stderr)
            raise SystemExit(2) from None

    # hydra.main() reads sys.argv; this is the call it makes with the parsed arguments (hydra-core 1.3.8 is
    # pinned), so the CLI passes its own argv instead of rewriting sys.argv.
    parser = get_args_parser()
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    _run_hydra(args=args, args_parser=parser, task_function=task, config_path=CONF_PATH, config_name=stage)
