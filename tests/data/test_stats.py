import numpy as np
import pytest
import torch

from fvla_rl import keys
from fvla_rl.envs.maniskill import PROPRIO_DIM
from fvla_rl.data.stats import store_statistics
from fvla_rl.data.store import EpisodeStore, StoreMeta
from fvla_rl.models.normalizer import Normalizer


@pytest.fixture
def store(tmp_path, make_episode):
    s = EpisodeStore.create(
        tmp_path / "store", StoreMeta(resolution=16, control_mode="pd_ee_delta_pose", max_frames=500)
    )
    s.meta.control_freq = 20.0
    for i, n in enumerate((40, 60)):
        s.append_episode(make_episode(n, seed=i), task="PickCube-v1", seed=i)
    return EpisodeStore.open(tmp_path / "store")


def test_quantile_statistics_are_the_action_columns_q01_q99(store):
    stats = store_statistics(store)
    actions = torch.cat([store.episode(i)[keys.ACTION] for i in range(len(store))]).numpy()
    np.testing.assert_allclose(stats["action"]["low"], np.quantile(actions, 0.01, axis=0), rtol=1e-6)
    np.testing.assert_allclose(stats["action"]["high"], np.quantile(actions, 0.99, axis=0), rtol=1e-6)
    assert (
        stats["control_frequency_hz"] == 20.0
        and stats["action_space"] == "eef_delta"
        and len(stats["proprio"]["mean"]) == PROPRIO_DIM
    )


def test_a_normaliser_from_the_store_maps_its_actions_into_minus_one_one(store):
    norm = Normalizer.from_stats(**store_statistics(store))
    actions = torch.cat([store.episode(i)[keys.ACTION] for i in range(len(store))])
    x = norm.normalize_actions(actions)
    inside = ((x >= -1) & (x <= 1)).float().mean().item()
    assert 0.97 < inside < 1.0  # 1% of the frames lie beyond each quantile
    torch.testing.assert_close(norm.denormalize_actions(x), actions, atol=1e-4, rtol=1e-5)
    assert norm.metadata.control_frequency_hz == 20.0


def test_mean_std_mode_and_an_empty_store(store, tmp_path):
    stats = store_statistics(store, mode="mean_std")
    actions = torch.cat([store.episode(i)[keys.ACTION] for i in range(len(store))]).double()
    np.testing.assert_allclose(stats["action"]["mean"], actions.mean(0).numpy(), rtol=1e-5)
    empty = EpisodeStore.create(
        tmp_path / "empty", StoreMeta(resolution=16, control_mode="pd_ee_delta_pose", max_frames=10)
    )
    with pytest.raises(ValueError, match="no frames"):
        store_statistics(empty)
