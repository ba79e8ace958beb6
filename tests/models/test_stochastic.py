import math

import pytest
import torch
from tensordict import TensorDict

from fvla_rl import keys
from fvla_rl.models.heads import OFTHead
from fvla_rl.models.normalizer import Normalizer, StoreNormalizers
from fvla_rl.models.policy import FutureVLAPolicy
from fvla_rl.models.stochastic import FlowChainDistribution, RLActor, StochasticHead, ValueHead
from tests.models.conftest import current_pixels, student_batch, tiny_student
from tests.models.test_policy import env_units

H, A, K = 4, 7, 3  # the tiny students' horizon and action dim; executed steps


def head_inputs(student, b=2, seed=0):
    """Conditioning of the right shape for the student's head (no backbone pass)."""
    g = torch.Generator().manual_seed(seed)
    d = student.backbone.hidden_size
    if isinstance(student.head, OFTHead):
        return torch.randn(b, H, d, generator=g), None
    return torch.randn(b, 5, d, generator=g), torch.tensor([[True] * 5, [True, True, True, False, False]][:b])


def constant_velocity(student, value):
    """Make the head's output (OFT chunk / flow velocity) the constant ``value`` per action dim."""
    with torch.no_grad():
        lin = student.head.out[-1]
        lin.weight.zero_()
        lin.bias.copy_(torch.as_tensor(value, dtype=torch.float32))
    return student


def observation(b=4):
    return student_batch(b).select(keys.PIXELS, keys.INSTRUCTION)


@pytest.mark.parametrize("kind", ["oft", "flow"])
def test_log_prob_recomputed_by_dist_equals_the_one_recorded_while_sampling(kind):
    student = tiny_student(kind).eval()
    head = StochasticHead(student.head, K, init_std=0.3)
    cond, valid = head_inputs(student)
    sample, log_prob, chunk, step_log_prob = head.sample(cond, valid, generator=torch.Generator().manual_seed(1))
    assert sample.shape == ((2, K, A) if kind == "oft" else (2, student.head.num_inference_steps + 1, H, A))
    assert chunk.shape == (2, K, A) and log_prob.shape == (2,) and step_log_prob.shape == (2, K)
    torch.testing.assert_close(head.dist(cond, valid).log_prob(sample), log_prob, atol=1e-5, rtol=0)
    torch.testing.assert_close(head.dist(cond, valid).step_log_prob(sample), step_log_prob, atol=1e-5, rtol=0)
    torch.testing.assert_close(step_log_prob.sum(-1), log_prob)
    again, *_ = head.sample(cond, valid, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(again, sample, atol=0, rtol=0)  # reproducible with the generator


@pytest.mark.parametrize("kind", ["oft", "flow"])
def test_rl_actor_forward_then_get_dist_on_the_same_tensordict_gives_the_recorded_log_prob(kind):
    norm, mean, std = env_units()
    actor = RLActor(tiny_student(kind).eval(), norm, K, init_std=0.2)
    actor.generator = torch.Generator().manual_seed(0)
    td = actor(observation())
    assert td[keys.STATE_VALUE].shape == (4, 1) and td[keys.SAMPLE_LOG_PROB].shape == (4,)
    recomputed = actor.get_dist(td).log_prob(td[keys.ACTION_SAMPLE])
    torch.testing.assert_close(recomputed, td[keys.SAMPLE_LOG_PROB], atol=1e-5, rtol=0)
    # the env gets the executed steps of the sample, denormalised
    normalised = actor.stochastic.chunk_from_sample(td[keys.ACTION_SAMPLE])
    torch.testing.assert_close(td[keys.ACTION_CHUNK], mean + std * normalised)


@pytest.mark.parametrize("kind", ["oft", "flow"])
def test_recomputed_log_probs_equal_the_recorded_ones_and_depend_only_on_the_steps_the_env_ran(kind):
    norm, *_ = env_units()
    actor = RLActor(tiny_student(kind).eval(), norm, K, init_std=0.2)
    actor.generator = torch.Generator().manual_seed(0)
    td = actor(observation(3))
    recorded, steps = td[keys.SAMPLE_LOG_PROB], td[keys.STEP_LOG_PROB]
    assert steps.shape == (3, K)
    torch.testing.assert_close(actor.get_dist(td).log_prob(td[keys.ACTION_SAMPLE]), recorded, atol=1e-5, rtol=0)
    if kind == "flow":  # the chunk steps the env never runs (k..H-1), anywhere in the chain, are not scored
        moved = td.clone()
        moved[keys.ACTION_SAMPLE][:, 1:, K:] += 3.0
        torch.testing.assert_close(
            actor.get_dist(moved).log_prob(moved[keys.ACTION_SAMPLE]), recorded, atol=1e-5, rtol=0
        )
    else:  # only the k executed steps are sampled and stored at all
        assert td[keys.ACTION_SAMPLE].shape == (3, K, A)
    # macro-steps that ran n = 1, 2, K steps (the episode ended inside the first two chunks): only those steps
    n = torch.tensor([1, 2, K])
    td[keys.EXECUTED_STEPS] = n
    dist = actor.get_dist(td)
    ran = torch.arange(K) < n.unsqueeze(-1)
    torch.testing.assert_close(dist.log_prob(td[keys.ACTION_SAMPLE]), (steps * ran).sum(-1), atol=1e-5, rtol=0)
    full_entropy = actor.get_dist(td.exclude(keys.EXECUTED_STEPS)).entropy()
    torch.testing.assert_close(dist.entropy(), full_entropy * n / K)
    moved = td.clone()  # the executed actions of the steps n..k-1 that did not run leave the log-prob alone
    sample = moved[keys.ACTION_SAMPLE]
    for b in range(3):
        (sample[b, -1] if kind == "flow" else sample[b])[n[b] : K] += 3.0
    torch.testing.assert_close(actor.get_dist(moved).log_prob(sample), (steps * ran).sum(-1), atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="1..3"):
        actor.get_dist(td.set(keys.EXECUTED_STEPS, torch.tensor([0, 1, 2])))


def test_flow_chain_with_a_tiny_noise_scale_approaches_the_deterministic_euler_sampler():
    student = tiny_student("flow").eval()
    head = StochasticHead(student.head, K, init_std=1e-6, min_std=1e-6)
    cond, valid = head_inputs(student)
    x0 = torch.randn(2, H, A, generator=torch.Generator().manual_seed(3))
    chain, _ = head.dist(cond, valid).sample_with_log_prob(torch.Generator().manual_seed(4), noise=x0)
    euler = student.head.sample(cond, valid, noise=x0.clone())
    torch.testing.assert_close(chain[:, 0], x0)
    torch.testing.assert_close(head.chunk_from_sample(chain), euler[:, :K], atol=1e-4, rtol=0)
    assert (chain[:, -1] - x0).abs().max() > 0.1  # the velocity really moved the chain


def test_oft_log_prob_and_entropy_match_the_gaussian_closed_form():
    student = constant_velocity(tiny_student("oft").eval(), [0.5] * A)
    head = StochasticHead(student.head, 2)
    log_std = torch.linspace(-2.0, -0.5, A)
    with torch.no_grad():
        head.log_std.copy_(log_std)
    cond, _ = head_inputs(student, b=1)
    x = torch.arange(2 * A, dtype=torch.float32).view(1, 2, A) / 10
    s = log_std.exp()
    expected = (-0.5 * ((x - 0.5) / s) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum()
    dist = head.dist(cond)
    torch.testing.assert_close(dist.log_prob(x), expected.view(1), atol=1e-4, rtol=1e-6)
    torch.testing.assert_close(dist.entropy(), (2 * (0.5 * math.log(2 * math.pi * math.e) + log_std).sum()).view(1))
    torch.testing.assert_close(dist.mode, torch.full((1, 2, A), 0.5))
    assert head.noise_scale() == pytest.approx(float(s.mean()), rel=1e-6)


def test_flow_log_prob_and_entropy_match_the_gaussian_transitions_in_closed_form():
    student = constant_velocity(tiny_student("flow").eval(), [0.4] * A)
    head = StochasticHead(student.head, K)
    steps = student.head.num_inference_steps
    log_sigma = torch.linspace(-1.5, -0.5, steps)
    with torch.no_grad():
        head.log_sigma.copy_(log_sigma)
    cond, valid = head_inputs(student, b=1)
    chain = torch.randn(1, steps + 1, H, A, generator=torch.Generator().manual_seed(5))
    # v is the constant 0.4: step i's mean is x_i + 0.4 / steps. Scored: the K executed chunk steps of every
    # transition, averaged over the denoising steps (one term per executed (step, dim) entry)
    z = (chain[:, 1:, :K] - chain[:, :-1, :K] - 0.4 / steps) / log_sigma.exp().view(1, steps, 1, 1)
    expected = (-0.5 * z**2 - log_sigma.view(1, steps, 1, 1) - 0.5 * math.log(2 * math.pi)).sum() / steps
    dist = head.dist(cond, valid)
    torch.testing.assert_close(dist.log_prob(chain), expected.view(1), atol=1e-4, rtol=1e-6)
    entropy = K * A * (0.5 * math.log(2 * math.pi * math.e) + log_sigma.mean())
    torch.testing.assert_close(dist.entropy(), entropy.view(1))
    # a chunk cut after 2 steps: its 2 steps only, log-prob and entropy alike
    cut = head.dist(cond, valid, executed=torch.tensor([2]))
    expected_cut = (
        -0.5 * z[..., :2, :] ** 2 - log_sigma.view(1, steps, 1, 1) - 0.5 * math.log(2 * math.pi)
    ).sum() / steps
    torch.testing.assert_close(cut.log_prob(chain), expected_cut.view(1), atol=1e-4, rtol=1e-6)
    torch.testing.assert_close(cut.entropy(), entropy.view(1) * 2 / K)
    # the sampler injects noise only into the executed steps: the others follow the velocity exactly
    drawn, _ = dist.sample_with_log_prob(torch.Generator().manual_seed(6))
    torch.testing.assert_close(drawn[:, 1:, K:] - drawn[:, :-1, K:], torch.full((1, steps, H - K, A), 0.4 / steps))
    assert (drawn[:, 1:, :K] - drawn[:, :-1, :K] - 0.4 / steps).abs().min() > 0
    torch.testing.assert_close(dist.mode[:, -1], torch.full((1, H, A), 0.4))  # greedy chain from 0
    assert dist.sample((2,)).shape == (2, 1, steps + 1, H, A)
    with pytest.raises(ValueError, match=r"\[B, S\+1, H, A\]"):
        dist.log_prob(chain[:, -1])


def test_std_is_clamped_in_log_space_with_the_gradient_passing_through():
    student = tiny_student("oft").eval()
    head = StochasticHead(student.head, K, init_std=0.1, min_std=0.01, max_std=0.5)
    with torch.no_grad():
        head.log_std.fill_(2.0)  # past max_std
    cond, _ = head_inputs(student)
    dist = head.dist(cond)
    torch.testing.assert_close(dist.base_dist.scale, torch.full_like(dist.base_dist.scale, 0.5))
    dist.entropy().sum().backward()
    # d entropy / d log_std = k per action dim (2 samples): the bound does not freeze the parameter (a plain clamp gives
    # 0)
    torch.testing.assert_close(head.log_std.grad, torch.full((A,), 2.0 * K))


@pytest.mark.parametrize("kind", ["oft", "flow"])
def test_log_prob_gradients_reach_the_noise_scale_and_the_head_weights(kind):
    student = tiny_student(kind).eval()
    head = StochasticHead(student.head, K, init_std=0.3)
    cond, valid = head_inputs(student)
    sample, *_ = head.sample(cond, valid, generator=torch.Generator().manual_seed(2))
    head.dist(cond, valid).log_prob(sample).sum().backward()
    scale = head.log_sigma if kind == "flow" else head.log_std
    for grad in (scale.grad, student.head.out[-1].weight.grad, student.head.cond.proj.weight.grad):
        assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0


def test_value_normalisation_moves_the_critics_units_without_changing_its_values():
    value = ValueHead(8, hidden=16)
    torch.nn.init.normal_(value.net[-1].weight)
    feats = torch.randn(6, 5, 8, generator=torch.Generator().manual_seed(0))
    before = value(feats)
    targets = 50.0 + 10.0 * torch.randn(32, 1, generator=torch.Generator().manual_seed(1))
    value.update_target_stats(targets)  # the first batch sets the statistics
    torch.testing.assert_close(value(feats), before, atol=1e-4, rtol=1e-5)  # outputs preserved (PopArt)
    assert float(value.normalize(targets).mean()) == pytest.approx(0.0, abs=1e-4)
    assert float(value.normalize(targets).std(unbiased=False)) == pytest.approx(1.0, rel=1e-4)
    torch.testing.assert_close(value.target_mean + value.target_std * value.normalized(feats), value(feats))
    value.update_target_stats(torch.zeros(32, 1))  # later batches blend in (weight 1/2 for the second)
    assert float(value.target_mean) == pytest.approx(float(targets.mean()) / 2, rel=1e-4)
    torch.testing.assert_close(value(feats), before, atol=1e-3, rtol=1e-5)
    constant = ValueHead(8, hidden=16)
    constant.update_target_stats(torch.zeros(8, 1))  # equal targets: the scale stops at MIN_STD
    assert float(constant.target_std) == pytest.approx(ValueHead.MIN_STD)


def test_value_head_starts_at_zero_and_ignores_masked_positions():
    value = ValueHead(8, hidden=16)
    feats = torch.randn(2, 5, 8, generator=torch.Generator().manual_seed(0))
    mask = torch.tensor([[True] * 5, [True, True, False, False, False]])
    torch.testing.assert_close(value(feats, mask), torch.zeros(2, 1))
    torch.nn.init.normal_(value.net[-1].weight)
    changed = feats.clone()
    changed[1, 2:] = 100.0  # only padding changes
    torch.testing.assert_close(value(changed, mask), value(feats, mask))
    assert not torch.allclose(value(changed), value(feats))


@pytest.mark.parametrize("kind", ["oft", "flow"])
def test_clip_ppo_loss_computes_finite_losses_on_a_batch_the_actor_collected(kind):
    from torchrl.objectives import ClipPPOLoss

    norm, *_ = env_units()
    actor = RLActor(tiny_student(kind).eval(), norm, K, value_hidden=16)
    actor.generator = torch.Generator().manual_seed(0)
    td = actor(observation(4))
    td.set("advantage", torch.tensor([[1.0], [-0.5], [0.25], [2.0]]))
    td.set("value_target", torch.tensor([[1.0], [0.0], [0.5], [-1.0]]))
    loss = ClipPPOLoss(actor, actor.critic(), entropy_coeff=0.01)
    assert loss.tensor_keys.action == keys.ACTION_SAMPLE and loss.tensor_keys.sample_log_prob == keys.SAMPLE_LOG_PROB
    out = loss(td)
    for name in ("loss_objective", "loss_critic", "loss_entropy", "entropy"):
        assert torch.isfinite(out[name]).all(), name
    # unchanged weights: ratio 1, so the objective is minus the mean advantage
    torch.testing.assert_close(out["loss_objective"], torch.tensor(-0.6875), atol=1e-5, rtol=0)
    assert abs(float(out["kl_approx"])) < 1e-5
    backbone = list(actor.student.backbone.parameters())
    out["loss_critic"].backward(retain_graph=True)  # the critic reads detached features: it leaves the backbone alone
    assert actor.value.net[-1].weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in backbone)
    (out["loss_objective"] + out["loss_entropy"]).backward()
    scale = actor.stochastic.log_sigma if kind == "flow" else actor.stochastic.log_std
    assert scale.grad is not None and scale.grad.abs().sum() > 0
    assert sum(float(p.grad.abs().sum()) for p in backbone if p.grad is not None) > 0  # the actor does move it


@pytest.mark.parametrize("kind", ["oft", "flow"])
def test_state_dict_round_trips_the_noise_scale_and_the_critic_exactly(kind):
    norm, *_ = env_units()
    a = RLActor(tiny_student(kind).eval(), norm, K, value_hidden=16)
    with torch.no_grad():
        next(iter(p for n, p in a.named_parameters() if "log_s" in n)).fill_(-1.234)
        torch.nn.init.normal_(a.value.net[-1].weight)
    torch.manual_seed(7)
    b = RLActor(tiny_student(kind).eval(), norm, K, value_hidden=16)
    torch.nn.init.normal_(b.value.net[1].weight)
    b.load_state_dict(a.state_dict())
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    obs = observation(2)
    a.generator, b.generator = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    ta, tb = a(obs.clone()), b(obs.clone())
    for key in (keys.ACTION_SAMPLE, keys.SAMPLE_LOG_PROB, keys.STATE_VALUE, keys.ACTION_CHUNK):
        torch.testing.assert_close(ta[key], tb[key], atol=0, rtol=0)
    assert ta[keys.STATE_VALUE].abs().sum() > 0


@pytest.mark.parametrize("kind", ["oft", "flow"])
def test_forward_on_an_unbatched_env_observation_matches_the_batched_one(kind):
    norm, *_ = env_units()
    actor = RLActor(tiny_student(kind).eval(), norm, K)
    single = TensorDict({keys.PIXELS: current_pixels(1)[0]}, batch_size=[])
    single.set_non_tensor(keys.INSTRUCTION, "pick up the cube")
    actor.generator = torch.Generator().manual_seed(0)
    one = actor(single)
    assert (
        one[keys.ACTION_CHUNK].shape == (K, A)
        and one[keys.SAMPLE_LOG_PROB].shape == ()
        and one[keys.STATE_VALUE].shape == (1,)
    )
    batched = TensorDict({keys.PIXELS: current_pixels(1)}, batch_size=[1])
    batched[keys.INSTRUCTION] = ["pick up the cube"]
    actor.generator = torch.Generator().manual_seed(0)
    both = actor(batched)
    for key in (keys.ACTION_SAMPLE, keys.SAMPLE_LOG_PROB, keys.ACTION_CHUNK):
        torch.testing.assert_close(one[key], both[key][0], atol=1e-5, rtol=0)


def test_value_of_accepts_any_batch_shape():
    norm, *_ = env_units()
    actor = RLActor(tiny_student("oft").eval(), norm, K, value_hidden=16)
    torch.nn.init.normal_(actor.value.net[-1].weight)
    flat = observation(4)
    values = actor.value_of(flat)
    torch.testing.assert_close(actor.value_of(flat.reshape(2, 2)), values.view(2, 2, 1))
    with pytest.raises(ValueError, match="flat batch"):
        actor.get_dist(flat.reshape(2, 2))


def test_actor_loads_from_a_policy_directory_and_a_mixture_needs_its_task(tmp_path):
    norm_a, mean_a, std_a = env_units()
    student = constant_velocity(tiny_student("oft").eval(), [0.5] * A)
    FutureVLAPolicy(student, norm_a).save(tmp_path / "one")
    actor = RLActor.from_policy_dir(tmp_path / "one", K, init_std=1e-3)
    td = actor(observation(2))
    torch.testing.assert_close(td[keys.ACTION_CHUNK], (mean_a + 0.5 * std_a).expand(2, K, A), atol=0.02, rtol=0)
    norm_b = Normalizer.from_stats("mean_std", {"mean": [5.0] * A, "std": [2.0] * A})
    mix = StoreNormalizers([norm_a, norm_b], ["ms", "lerobot"], [0.7, 0.3], [["PushCube-v1"], ["pick_up_the_cube"]])
    FutureVLAPolicy(student, mix).save(tmp_path / "mix")
    with pytest.raises(ValueError, match="task="):
        RLActor.from_policy_dir(tmp_path / "mix", K)
    chunk_b = RLActor.from_policy_dir(tmp_path / "mix", K, init_std=1e-3, task="pick_up_the_cube")(observation(2))[
        keys.ACTION_CHUNK
    ]
    torch.testing.assert_close(chunk_b, torch.full((2, K, A), 5.0 + 0.5 * 2.0), atol=0.05, rtol=0)
    with pytest.raises(TypeError, match="for_task"):
        RLActor(student, mix, K)


def test_bad_arguments_are_refused_with_what_was_expected():
    student = tiny_student("oft").eval()
    with pytest.raises(ValueError, match="1..4"):
        StochasticHead(student.head, 5)
    with pytest.raises(ValueError, match="min_std <= init_std"):
        StochasticHead(student.head, 2, init_std=2.0)
    with pytest.raises(TypeError, match="OFTHead or a FlowMatchingHead"):
        StochasticHead(torch.nn.Linear(2, 2), 1)
    assert issubclass(FlowChainDistribution, torch.distributions.Distribution)
