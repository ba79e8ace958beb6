"""Hydra wiring: the ``conf/`` directory and the structured-config schemas of the stages.

Schema in Python (one dataclass per stage or component, field names = constructor arguments),
values in YAML under ``conf/``.
"""

from __future__ import annotations

from pathlib import Path

CONF_DIR = Path(__file__).resolve().parent.parent / "conf"


def register_configs() -> None:
    from hydra.core.config_store import ConfigStore

    from fvla_rl.stages.collect import CollectConfig
    from fvla_rl.stages.tokenizer import TokenizerStageConfig

    cs = ConfigStore.instance()
    cs.store(name="collect_schema", node=CollectConfig)
    cs.store(name="tokenizer_schema", node=TokenizerStageConfig)
