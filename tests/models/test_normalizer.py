import pytest
import torch

from fvla_rl import keys
from fvla_rl.models.normalizer import Normalizer
from tests.models.conftest import batch


def quantile_norm():
    return Normalizer.from_stats(
        "quantile",
        {"low": [-2.0, 0.0, 1.0], "high": [2.0, 0.0, 5.0]},
        {"mean": [1.0, -1.0], "std": [2.0, 0.0]},
        control_frequency_hz=20.0,
    )


@pytest.mark.parametrize(
    "norm", [quantile_norm(), Normalizer.from_stats("mean_std", {"mean": [0.5, 1.0, -3.0], "std": [2.0, 1e-9, 0.5]})]
)
def test_normalise_then_denormalise_is_the_identity(norm):
    a = torch.randn(4, 16, 3) * 3
    torch.testing.assert_close(norm.denormalize_actions(norm.normalize_actions(a)), a, atol=1e-5, rtol=1e-5)


def test_quantile_mode_maps_q01_q99_to_minus_one_one_and_leaves_constant_dims_unscaled():
    norm = quantile_norm()
    out = norm.normalize_actions(torch.tensor([[-2.0, 0.3, 1.0], [2.0, -0.3, 5.0]]))
    torch.testing.assert_close(out, torch.tensor([[-1.0, 0.3, -1.0], [1.0, -0.3, 1.0]]))
    assert norm.metadata.action_low is not None and norm.mode == "quantile"


def test_padded_chunk_steps_stay_zero_and_proprio_is_standardised():
    norm = quantile_norm()
    td = batch()[:1].clone()
    td.set(keys.ACTION_CHUNK, torch.full((1, 4, 3), 3.0))
    td.set(keys.ACTION_MASK, torch.tensor([[True, True, False, False]]))
    td.set(keys.PROPRIO, torch.tensor([[3.0, 5.0]]))
    norm.normalize_batch(td)
    assert td[keys.ACTION_CHUNK][0, 2:].abs().sum() == 0 and td[keys.ACTION_CHUNK][0, 0].tolist() == [1.5, 3.0, 0.0]
    assert td[keys.PROPRIO].tolist() == [[1.0, 6.0]]  # std 0 -> unscaled, only shifted


def test_statistics_round_trip_through_json():
    import json

    norm = quantile_norm()
    again = Normalizer.from_dict(json.loads(json.dumps(norm.to_dict())))
    a = torch.randn(5, 3)
    torch.testing.assert_close(again.normalize_actions(a), norm.normalize_actions(a))
    torch.testing.assert_close(again.normalize_proprio(a[:, :2]), norm.normalize_proprio(a[:, :2]))
    assert again.metadata.control_frequency_hz == 20.0


def test_unknown_mode_is_refused():
    with pytest.raises(ValueError, match="quantile"):
        Normalizer.from_stats("minmax", {"low": [0.0], "high": [1.0]})


def two_store_normalizers(weights=(0.7, 0.3)):
    from fvla_rl.models.normalizer import StoreNormalizers

    a = Normalizer.from_stats(
        "quantile", {"low": [-1.0, -1.0, -1.0], "high": [1.0, 1.0, 1.0]}, {"mean": [0.0, 0.0], "std": [1.0, 1.0]}
    )
    b = Normalizer.from_stats(
        "quantile", {"low": [0.0, 10.0, 100.0], "high": [4.0, 30.0, 300.0]}, {"mean": [5.0, 5.0], "std": [2.0, 2.0]}
    )
    return (
        StoreNormalizers(
            [a, b], ["maniskill", "libero"], list(weights), [["PickCube-v1", "shared"], ["pick_up", "shared"]]
        ),
        a,
        b,
    )


def test_each_sample_of_a_mixture_batch_is_normalised_with_its_own_stores_statistics():
    from tensordict import TensorDict

    norms, a, b = two_store_normalizers()
    chunk = torch.tensor([2.0, 20.0, 200.0]).expand(4, 3, 3).clone()
    mask = torch.tensor([[True, True, False]] * 4)
    td = TensorDict(
        {
            keys.ACTION_CHUNK: chunk.clone(),
            keys.ACTION_MASK: mask,
            keys.PROPRIO: torch.full((4, 2), 7.0),
            keys.STORE_INDEX: torch.tensor([1, 0, 1, 0]),
        },
        batch_size=[4],
    )
    norms.normalize_batch(td)
    out = td[keys.ACTION_CHUNK]
    # store B's q01/q99 map (2, 20, 200) to the middle of its range: 0; store A's range is [-1, 1]: unscaled, unshifted
    torch.testing.assert_close(out[[0, 2], 0], torch.zeros(2, 3))
    torch.testing.assert_close(out[[1, 3], 0], torch.tensor([2.0, 20.0, 200.0]).expand(2, 3))
    torch.testing.assert_close(out[[0, 2]], b.normalize_actions(chunk[[0, 2]], mask[[0, 2]]))
    assert out[:, 2].abs().sum() == 0  # padded steps stay exactly zero for both stores
    assert td[keys.PROPRIO][:, 0].tolist() == [1.0, 7.0, 1.0, 7.0]
    with pytest.raises(KeyError, match="store_index"):
        norms.normalize_batch(td.exclude(keys.STORE_INDEX))


def test_a_task_takes_its_stores_statistics_and_the_heavier_store_when_in_several():
    norms, a, b = two_store_normalizers(weights=(0.3, 0.7))
    assert norms.for_task("PickCube-v1") is norms.normalizers[0] and norms.for_task("pick_up") is norms.normalizers[1]
    assert norms.for_task("shared") is norms.normalizers[1]  # in both: the larger weight
    tie, *_ = two_store_normalizers(weights=(0.5, 0.5))
    assert tie.for_task("shared") is tie.normalizers[0]  # a tie: the first listed
    with pytest.raises(ValueError, match="in none of the stores.*normalizer_store="):
        norms.for_task("StackCube-v1")
    assert norms.for_task("StackCube-v1", store="libero") is norms.normalizers[1]


def test_store_normalizers_round_trip_and_old_single_normalizer_extras_still_load():
    import json

    from fvla_rl.models.normalizer import StoreNormalizers, normalizer_extra, normalizer_from_extra

    norms, *_ = two_store_normalizers()
    again = normalizer_from_extra(json.loads(json.dumps(normalizer_extra(norms))))
    assert isinstance(again, StoreNormalizers) and again.names == norms.names and again.tasks == norms.tasks
    x = torch.randn(5, 3) * 50
    torch.testing.assert_close(
        again.for_task("pick_up").normalize_actions(x), norms.for_task("pick_up").normalize_actions(x)
    )
    old = {"normalizer": quantile_norm().to_dict()}  # what every model directory held before mixtures
    assert normalizer_extra(quantile_norm()).keys() == old.keys()
    assert isinstance(normalizer_from_extra(old), Normalizer) and normalizer_from_extra({}) is None
