import pytest
import torch

from fvla_rl import keys
from fvla_rl.models.normalizer import Normalizer
from tests.models.conftest import batch


def quantile_norm():
    return Normalizer.from_stats("quantile", {"low": [-2.0, 0.0, 1.0], "high": [2.0, 0.0, 5.0]},
                                 {"mean": [1.0, -1.0], "std": [2.0, 0.0]}, control_frequency_hz=20.0)


@pytest.mark.parametrize("norm", [quantile_norm(), Normalizer.from_stats("mean_std", {"mean": [0.5, 1.0, -3.0], "std": [2.0, 1e-9, 0.5]})])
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
