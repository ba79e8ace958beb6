"""The pieces every acting policy's training shares (fvla_rl.stages.policy_training)."""

import pytest
import torch
from tensordict import TensorDict

from fvla_rl import keys
from fvla_rl.models.normalizer import Normalizer, StoreNormalizers
from fvla_rl.stages.policy_training import PolicyTrainConfig, dropped_proprio, make_prepare


def _normalizer(mean: float) -> Normalizer:
    action = {
        "mean": [0.0] * 2,
        "std": [1.0] * 2,
        "q01": [-1.0] * 2,
        "q99": [1.0] * 2,
        "min": [-1.0] * 2,
        "max": [1.0] * 2,
    }
    return Normalizer.from_stats("mean_std", action, {"mean": [mean] * 3, "std": [2.0] * 3})


def _batch(n: int, store_index=None) -> TensorDict:
    td = TensorDict(
        {
            keys.PIXELS: torch.zeros(n, 2, 3, 8, 8, dtype=torch.uint8),
            keys.PROPRIO: torch.arange(n * 3.0).view(n, 3) + 10,
        },
        [n],
    )
    if store_index is not None:
        td.set(keys.STORE_INDEX, torch.tensor(store_index))
    return td


def test_proprio_dropout_sets_that_fraction_of_training_samples_to_the_mean_and_leaves_validation_alone():
    cfg = PolicyTrainConfig(store="unused", shift=0, proprio_dropout=0.5)
    norm = _normalizer(mean=1.5)
    prepare = make_prepare(cfg, "cpu", torch.Generator().manual_seed(0), norm)
    before = _batch(400)
    out = prepare(before.clone())
    dropped = (out[keys.PROPRIO] == 1.5).all(-1)
    kept = (out[keys.PROPRIO] == before[keys.PROPRIO]).all(-1)
    assert bool((dropped ^ kept).all()) and 150 < int(dropped.sum()) < 250  # each sample one or the other, about half
    assert torch.allclose(
        norm.normalize_proprio(out[keys.PROPRIO][dropped]), torch.zeros(1)
    )  # a dropped proprio reads 0
    assert torch.equal(prepare(before.clone(), train=False)[keys.PROPRIO], before[keys.PROPRIO])
    off = make_prepare(PolicyTrainConfig(store="unused", shift=0), "cpu", torch.Generator().manual_seed(0))
    assert torch.equal(off(before.clone())[keys.PROPRIO], before[keys.PROPRIO])


def test_proprio_dropout_of_a_mixture_uses_each_samples_store_mean():
    norms = StoreNormalizers([_normalizer(1.0), _normalizer(-3.0)], ["a", "b"], [1.0, 1.0], [["T1"], ["T2"]])
    td = _batch(4, store_index=[0, 1, 0, 1])
    assert norms.proprio_mean(td)[:, 0].tolist() == [1.0, -3.0, 1.0, -3.0]


def test_proprio_dropout_keeps_the_task_goal_that_no_view_shows():
    """ManiSkill stores record their proprio's fields: dropout replaces the robot's qpos / qvel, never the goal
    (PickCube's goal is hidden from the cameras); a store without recorded fields has every entry dropped."""
    from types import SimpleNamespace

    def mix(fields):
        meta = SimpleNamespace(proprio_fields=fields, row_schema={keys.PROPRIO: [[3], "torch.float32"]})
        return SimpleNamespace(stores=[SimpleNamespace(meta=meta, path="s")], unshared=set())

    cfg = PolicyTrainConfig(store="unused", shift=0, proprio_dropout=0.5)
    layout = {"qpos": [0, 1], "qvel": [1, 2], "goal_pos": [2, 3]}
    assert dropped_proprio(cfg, mix(layout)).tolist() == [True, True, False]
    assert dropped_proprio(cfg, mix(None)).tolist() == [True, True, True]
    assert dropped_proprio(PolicyTrainConfig(store="unused"), mix(layout)) is None
    norm = _normalizer(mean=1.5)
    before = _batch(400)
    out = make_prepare(cfg, "cpu", torch.Generator().manual_seed(0), norm, dropped_proprio(cfg, mix(layout)))(
        before.clone()
    )
    assert torch.equal(out[keys.PROPRIO][:, 2], before[keys.PROPRIO][:, 2])
    dropped = (out[keys.PROPRIO][:, :2] == 1.5).all(-1)
    assert 150 < int(dropped.sum()) < 250


def test_proprio_dropout_outside_its_range_is_refused():
    with pytest.raises(ValueError, match="proprio_dropout"):
        PolicyTrainConfig(store="unused", proprio_dropout=1.0)
