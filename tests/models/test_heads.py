import pytest
import torch

from fvla_rl.models.heads import (
    FlowHeadConfig,
    FlowMatchingHead,
    OFTHead,
    OFTHeadConfig,
    build_action_head,
    head_config,
    masked_mean,
)


def flow_head(**kw):
    torch.manual_seed(0)
    return FlowMatchingHead(FlowHeadConfig(width=16, depth=1, heads=2, horizon=4, action_dim=3, **kw), cond_dim=8)


def oft_head(**kw):
    torch.manual_seed(0)
    return OFTHead(OFTHeadConfig(width=16, horizon=4, action_dim=3, heads=2, **kw), cond_dim=8)


def test_oft_head_predicts_chunk_and_l1_loss():
    head = oft_head()
    cond, actions = torch.randn(2, 5, 8), torch.randn(2, 4, 3)
    pred = head(cond)
    assert pred.shape == (2, 4, 3)
    torch.testing.assert_close(head.loss(cond, actions), (pred - actions).abs().mean())


def test_oft_loss_ignores_padded_steps():
    head = oft_head()
    cond, actions = torch.randn(2, 5, 8), torch.randn(2, 4, 3)
    mask = torch.tensor([[True, True, False, False], [True, True, True, True]])
    garbage = actions.clone()
    garbage[0, 2:] = 1e6
    torch.testing.assert_close(head.loss(cond, actions, mask), head.loss(cond, garbage, mask))


def test_masked_mean_counts_only_valid_entries():
    v = torch.ones(1, 2, 3)
    v[0, 1] = 100
    assert masked_mean(v, torch.tensor([[True, False]])) == 1


def test_flow_loss_is_zero_for_the_exact_velocity():
    head = flow_head()
    actions, noise = torch.randn(3, 4, 3), torch.randn(3, 4, 3)
    tau = torch.tensor([0.2, 0.5, 0.9])
    # Oracle knows eps: X^tau - eps = tau (X - eps), so (X^tau - eps) / tau is the true velocity X - eps.
    head.velocity = lambda x, t, *a: (x - noise) / t.view(-1, 1, 1)
    assert head.loss(torch.randn(3, 2, 8), actions, noise=noise, tau=tau) < 1e-10


def test_euler_sampler_integrates_a_constant_field_exactly():
    head = flow_head(num_inference_steps=4)
    c = torch.randn(1, 4, 3)
    head.velocity = lambda x, t, *a: c.expand_as(x)
    noise = torch.randn(2, 4, 3)
    torch.testing.assert_close(head.sample(torch.randn(2, 2, 8), noise=noise), noise + c)


def test_sampler_time_grid_runs_from_noise_to_data():
    head = flow_head(num_inference_steps=4)
    seen = []
    head.velocity = lambda x, t, *a: seen.append(t[0].item()) or torch.zeros_like(x)
    head.sample(torch.randn(1, 2, 8))
    assert seen == [0.0, 0.25, 0.5, 0.75]


def test_tau_follows_the_configured_beta():
    head = flow_head(time_beta_alpha=1.5, time_beta_beta=1.0, time_max=0.999)
    tau = head.sample_tau(20000, torch.Generator().manual_seed(0))
    assert 0 <= tau.min() and tau.max() <= 0.999
    s = 1 - tau / 0.999  # s ~ Beta(1.5, 1): mean 0.6, var a b / ((a+b)^2 (a+b+1)) = 0.0686
    assert abs(s.mean().item() - 0.6) < 0.01
    assert abs(s.var().item() - 1.5 / (2.5**2 * 3.5)) < 0.005
    # CDF of Beta(1.5, 1) is x^1.5: compare at a few points (KS-style bound).
    for x in (0.2, 0.5, 0.8):
        assert abs((s <= x).float().mean().item() - x**1.5) < 0.015


def test_flow_head_trains_toward_a_fixed_chunk():
    head = flow_head()
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    cond, actions = torch.zeros(4, 2, 8), torch.full((4, 4, 3), 0.5)
    g = torch.Generator().manual_seed(0)
    first = None
    for _ in range(20):
        loss = head.loss(cond, actions, generator=g)
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.5 * first


def test_flow_config_validates_once_with_a_sentence():
    with pytest.raises(ValueError, match="num_inference_steps"):
        FlowHeadConfig(num_inference_steps=0)
    with pytest.raises(ValueError, match="divisible"):
        OFTHeadConfig(width=10, heads=4)


def test_proprio_token_is_required_when_configured():
    head = oft_head(proprio_dim=5)
    assert head(torch.randn(2, 3, 8), proprio=torch.randn(2, 5)).shape == (2, 4, 3)
    with pytest.raises(ValueError, match="proprio"):
        head(torch.randn(2, 3, 8))


def test_oft_head_on_action_queries_maps_each_step_feature_to_its_step():
    head = oft_head(reads="queries").eval()
    q = torch.randn(2, 4, 8)
    out = head(q)
    assert out.shape == (2, 4, 3)
    q2 = q.clone()
    q2[:, 2] += 5.0  # only step 2's feature changes: only step 2's action changes (no mixing across steps)
    diff = (head(q2) - out).abs().amax(-1)
    assert diff[:, 2].min() > 1e-4 and diff[:, [0, 1, 3]].max() == 0
    with pytest.raises(ValueError, match="4 action-query features"):
        head(torch.randn(2, 5, 8))


def test_head_config_round_trips_through_its_dict_and_builds_the_right_module():
    from dataclasses import asdict

    for kind, cls in (("oft", OFTHead), ("flow", FlowMatchingHead)):
        cfg = head_config(kind, width=16, heads=2, horizon=4)
        assert head_config(asdict(cfg)) == cfg
        assert isinstance(build_action_head(cfg, cond_dim=8), cls)
    with pytest.raises(ValueError, match="kind"):
        head_config("diffusion")
