import pytest
import torch

from fvla_rl.models.probe import fit_ridge, r2_score, ridge_probe


def _data(n, d, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, d, generator=g), g


def test_probe_recovers_a_known_linear_relation():
    x, g = _data(400, 50, 0)
    w = torch.randn(50, 6, generator=g)
    y = x @ w + 3.0 + 0.01 * torch.randn(400, 6, generator=g)
    groups = torch.arange(400) // 20  # 20 "episodes"
    res = ridge_probe(x[:300], y[:300], x[300:], y[300:], {"a_pos": slice(0, 3), "b_pos": slice(3, 6)}, groups[:300])
    assert res.r2["a_pos"] > 0.999 and res.r2["b_pos"] > 0.999
    assert res.y_pred.shape == (100, 6)
    assert torch.allclose(res.y_pred, y[300:].double(), atol=0.1)


def test_probe_reports_about_zero_on_noise():
    x, g = _data(600, 40, 1)
    y = torch.randn(600, 3, generator=g)  # independent of x
    res = ridge_probe(x[:400], y[:400], x[400:], y[400:], {"noise": slice(0, 3)}, torch.arange(400) // 20)
    assert -0.1 < res.r2["noise"] < 0.05
    assert res.alpha >= 1e3  # cross-validation picks heavy shrinkage when nothing is predictable


def test_r2_is_variance_weighted_and_ignores_a_constant_column():
    y = torch.tensor([[0.0, 1.0], [1.0, 1.0], [2.0, 1.0], [3.0, 1.0]])
    assert r2_score(y, y) == 1.0
    pred = y.clone()
    pred[:, 0] = y[:, 0].mean()
    assert r2_score(y, pred) == pytest.approx(0.0)
    assert r2_score(y[:, 1:], y[:, 1:]) != r2_score(y[:, 1:], y[:, 1:])  # NaN: nothing to explain


def test_ridge_shrinks_with_alpha_and_constant_features_are_harmless():
    x, g = _data(100, 5, 2)
    x = torch.cat([x, torch.ones(100, 1)], 1)
    y = x[:, :1] * 2
    small, big = fit_ridge(x, y, (1e-6, 1e6))
    assert torch.allclose(small.predict(x), y.double(), atol=1e-4)
    assert big.weight.abs().max() < 1e-3 < small.weight.abs().max()


def test_mismatched_shapes_say_what_was_expected():
    with pytest.raises(ValueError, match=r"expected x \[N, D\]"):
        ridge_probe(torch.zeros(5, 2), torch.zeros(4, 1), torch.zeros(2, 2), torch.zeros(2, 1))
