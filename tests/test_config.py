"""Every top-level config composes with Hydra and builds its stage's schema dataclass."""

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from fvla_rl.config import CONF_DIR, register_configs


@pytest.mark.parametrize("name", sorted(p.stem for p in CONF_DIR.glob("*.yaml")))
def test_top_level_config_composes(name):
    register_configs()
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        cfg = compose(name)
    assert OmegaConf.to_container(cfg, resolve=True)


def test_collect_config_builds_and_validates():
    from fvla_rl.stages.collect import CollectConfig

    register_configs()
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        cfg = compose("collect", overrides=["tasks=[StackCube]", "workers=0"])
    c = CollectConfig(**OmegaConf.to_container(cfg, resolve=True))
    assert c.tasks == ["StackCube-v1"] and c.workers == 0
    with pytest.raises(ValueError, match=">= 0"):
        CollectConfig(workers=-1)
