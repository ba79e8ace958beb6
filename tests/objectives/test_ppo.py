"""The learner's side of PPO on chunks (fvla_rl.objectives.ppo) on a constructed batch: which value each macro-step
bootstraps from (truncation: the cut observation's; termination: none; mid-episode: the next entry's), the
recomputed log-probs and the steps they score, advantages standardised over the batch, minibatches without
replacement, the critic's normalised targets, and the KL anchor."""

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from fvla_rl import keys
from fvla_rl.objectives.ppo import ChunkPPOLoss, add_advantages, score_batch


class _Dist(torch.distributions.Normal):
    def log_prob(self, value):
        return super().log_prob(value).sum(-1)

    def entropy(self):
        return super().entropy().sum(-1)


class _Stochastic(nn.Module):
    def __init__(self):
        super().__init__()
        self.log_std = nn.Parameter(torch.zeros(()))

    def dist(self, cond, cond_valid=None, proprio=None, executed=None):
        return _Dist(cond[:, 0, :2], self.log_std.exp())


class _Value(nn.Module):
    def __init__(self):
        super().__init__()
        self.scale = nn.Parameter(torch.ones(()))

    def forward(self, features, mask=None):
        return self.scale * features[:, :1, 0]  # V(s) = the observation's pixel value (set per step below)

    def normalized(self, features, mask=None):  # unit value statistics: the value itself
        return self(features, mask)

    def normalize(self, value):
        return value


class FakeActor(nn.Module):
    """The RLActor interface on observations whose pixels all hold one number v: V(s) = v, the mean action = (v, v)."""

    def __init__(self):
        super().__init__()
        self.stochastic, self.value = _Stochastic(), _Value()
        self.proprio_dim, self.use_state = 0, False

    def features(self, pixels, instructions, proprio=None):
        v = pixels.float().flatten(1)[:, :1].unsqueeze(-1).expand(-1, 3, 2)  # [B, L=3, D=2]
        return v, None, None, v, torch.ones(v.shape[:2], dtype=torch.bool)

    def get_dist(self, td):
        cond, *_ = self.features(td[keys.PIXELS], [])
        return self.stochastic.dist(cond)


def batch(values, next_values, done, terminated, rewards=None):
    """One worker's row of T macro-steps; observation t shows values[t], its next observation next_values[t]."""
    t = len(values)
    pix = lambda v: torch.tensor(v, dtype=torch.uint8).view(t, 1, 1, 1, 1).expand(t, 1, 1, 2, 2).clone()  # noqa: E731
    flags = lambda v: torch.tensor(v).view(t, 1)  # noqa: E731
    nxt = TensorDict(
        {
            keys.PIXELS: pix(next_values),
            keys.DONE: flags(done),
            keys.TERMINATED: flags(terminated),
            keys.REWARD: torch.tensor(rewards or [1.0] * t).view(t, 1),
        },
        [t],
    )
    td = TensorDict(
        {
            keys.PIXELS: pix(values),
            keys.NEXT: nxt,
            keys.ACTION_SAMPLE: torch.zeros(t, 2),
            keys.SAMPLE_LOG_PROB: torch.zeros(t),
        },
        [t],
    )
    td[keys.INSTRUCTION] = ["push"] * t
    return td.unsqueeze(0)  # [W = 1, T]


def test_a_truncated_chunk_bootstraps_from_its_cut_observation_a_terminated_one_from_nothing():
    # steps: 0 mid-episode, 1 truncated (cut obs 9), 2 new episode mid, 3 terminated (obs 7 never counts), 4 the row
    # ends mid-episode (its next observation, 6, is only under "next")
    b = batch([1, 2, 3, 4, 5], [2, 9, 4, 7, 6], [False, True, False, True, False], [False, False, False, True, False])
    actor = FakeActor()
    score_batch(actor, b, chunk=2)
    assert b[keys.STATE_VALUE].flatten().tolist() == [1, 2, 3, 4, 5]
    assert b[keys.NEXT, keys.STATE_VALUE].flatten().tolist() == [2, 9, 4, 0, 6]


def test_the_recomputed_log_probs_are_compared_with_the_recorded_ones():
    b = batch([1, 2], [2, 3], [False, False], [False, False])
    actor = FakeActor()
    expected = actor.stochastic.dist(torch.tensor([[[1.0, 1.0]], [[2.0, 2.0]]])).log_prob(torch.zeros(2, 2))
    b[keys.SAMPLE_LOG_PROB] = expected.view(1, 2)
    assert score_batch(actor, b, chunk=8)["logprob_gap"] == pytest.approx(0.0, abs=1e-6)
    b[keys.SAMPLE_LOG_PROB] = expected.view(1, 2) + 0.5  # a worker that acted with other weights
    assert score_batch(actor, b, chunk=8)["logprob_gap"] == pytest.approx(0.5, abs=1e-5)


def test_advantages_use_the_chunk_discount_gamma_to_the_steps_run():
    b = batch([1, 2], [2, 9], [False, True], [False, False], rewards=[0.5, 0.25])
    score_batch(FakeActor(), b, chunk=8)
    executed = torch.tensor([[4, 2]])  # the second chunk was cut by the time limit after 2 of its 4 steps
    add_advantages(b, executed, gamma=0.9, lmbda=1.0, chunk_length=4)
    # step 1: R + gamma^2 V(cut) - V = 0.25 + 0.81 * 9 - 2; step 0: R + gamma^4 (R_1 + gamma^2 V(cut)) - V(s_0)
    a1 = 0.25 + 0.81 * 9 - 2
    a0 = 0.5 + 0.9**4 * (0.25 + 0.81 * 9) - 1
    assert b[keys.ADVANTAGE].flatten().tolist() == pytest.approx([a0, a1], rel=1e-5)
    assert b[keys.VALUE_TARGET].flatten().tolist() == pytest.approx([a0 + 1, a1 + 2], rel=1e-5)


def test_the_kl_anchor_is_zero_at_the_initial_policy_and_grows_as_the_policy_leaves_it():
    b = batch([1, 2, 3, 4], [2, 3, 4, 5], [False] * 4, [False] * 4)
    actor, reference = FakeActor(), FakeActor()
    score_batch(actor, b, chunk=8, reference=reference)
    add_advantages(b, torch.full((1, 4), 4), gamma=0.9, lmbda=0.95, chunk_length=4)
    flat = b.reshape(-1).exclude(keys.NEXT)
    loss = ChunkPPOLoss(actor, kl_coef=1.0)
    out = loss(flat)
    assert float(out["kl_initial"]) == pytest.approx(0.0, abs=1e-6)
    assert set(out) >= {"loss_objective", "loss_critic", "loss_kl", "clip_fraction", "explained_variance"}
    with torch.no_grad():
        actor.stochastic.log_std.fill_(0.5)
    assert float(loss(flat)["kl_initial"]) > 0.05
    critic_only = loss(flat, actor_loss=False)
    assert set(critic_only) <= {"loss_critic", "explained_variance"} and "loss_critic" in critic_only


def test_advantages_are_standardised_over_the_whole_batch_and_minibatches_use_them_as_given():
    b = batch([1, 2, 3, 4, 5, 6], [2, 3, 4, 5, 6, 7], [False] * 6, [False] * 6, rewards=[0.0, 0.0, 1.0, 3.0, 0.5, 2.0])
    score_batch(FakeActor(), b, chunk=8)
    raw = b.clone()
    add_advantages(raw, torch.full((1, 6), 4), gamma=0.9, lmbda=0.95, chunk_length=4)
    stats = add_advantages(b, torch.full((1, 6), 4), gamma=0.9, lmbda=0.95, chunk_length=4, normalize=True)
    adv = b[keys.ADVANTAGE]
    assert float(adv.mean()) == pytest.approx(0.0, abs=1e-6) and float(adv.std()) == pytest.approx(1.0, rel=1e-5)
    torch.testing.assert_close(
        adv, (raw[keys.ADVANTAGE] - stats["advantage_mean"]) / stats["advantage_std"], atol=1e-5, rtol=0
    )
    torch.testing.assert_close(b[keys.VALUE_TARGET], raw[keys.VALUE_TARGET])  # targets stay in return units
    # a minibatch of the two largest advantages: with ratio 1 the objective is minus their batch-standardised mean
    # (per-minibatch normalisation would have re-centred them to 0)
    flat = b.reshape(-1).exclude(keys.NEXT)
    actor = FakeActor()
    flat[keys.SAMPLE_LOG_PROB] = actor.get_dist(flat).log_prob(flat[keys.ACTION_SAMPLE]).detach()  # ratio 1
    top = flat[adv.flatten().argsort()[-2:]]
    out = ChunkPPOLoss(actor)(top)
    assert float(out["loss_objective"].detach()) == pytest.approx(-float(top[keys.ADVANTAGE].mean()), rel=1e-5)
    assert float(top[keys.ADVANTAGE].mean()) > 0.5


def test_the_batchs_explained_variance_is_measured_before_any_update():
    b = batch([1, 2, 3, 4], [2, 3, 4, 5], [False] * 4, [False] * 4, rewards=[0.2, 0.4, 0.1, 0.3])
    score_batch(FakeActor(), b, chunk=8)
    stats = add_advantages(b, torch.full((1, 4), 4), gamma=0.9, lmbda=1.0, chunk_length=4)
    target, value = b[keys.VALUE_TARGET], b[keys.STATE_VALUE]
    assert stats["explained_variance"] == pytest.approx(float(1 - (target - value).var() / target.var()), rel=1e-5)


def test_minibatches_from_the_replay_buffer_cover_every_sample_exactly_once_per_epoch():
    from fvla_rl.objectives.ppo import minibatch_buffer

    flat = TensorDict({"index": torch.arange(10), keys.PIXELS: torch.zeros(10, 1, 3, 2, 2, dtype=torch.uint8)}, [10])
    flat[keys.INSTRUCTION] = [f"task {i}" for i in range(10)]

    def epochs(seed, n=3):
        buffer = minibatch_buffer(10, 4, torch.Generator().manual_seed(seed))
        buffer.extend(flat)
        return [[mb for mb in buffer] for _ in range(n)]

    orders = []
    for passes in epochs(0):
        assert [mb.numel() for mb in passes] == [4, 4, 2]
        index = torch.cat([mb["index"] for mb in passes])
        assert sorted(index.tolist()) == list(range(10))  # each sample exactly once
        assert all(mb[keys.INSTRUCTION] == [f"task {i}" for i in mb["index"].tolist()] for mb in passes)
        orders.append(index.tolist())
    assert len({tuple(o) for o in orders}) == 3  # reshuffled every epoch
    again = [torch.cat([mb["index"] for mb in p]).tolist() for p in epochs(0)]
    assert again == orders  # the generator (checkpointed by the stage) fixes the order


def recorded_rollout(kind="flow", t=4):
    """A tiny RLActor's own batch ``[1, t]`` as a worker records it (mid-episode, no termination)."""
    from tests.models.conftest import student_batch, tiny_student
    from tests.models.test_policy import env_units

    from fvla_rl.models.stochastic import RLActor

    norm, *_ = env_units()
    actor = RLActor(tiny_student(kind).eval(), norm, 3, value_hidden=16)
    actor.generator = torch.Generator().manual_seed(0)
    td = actor(student_batch(t).select(keys.PIXELS, keys.INSTRUCTION))
    nxt = td.select(keys.PIXELS, keys.INSTRUCTION).clone()
    nxt.update(
        {
            keys.DONE: torch.zeros(t, 1, dtype=torch.bool),
            keys.TERMINATED: torch.zeros(t, 1, dtype=torch.bool),
            keys.REWARD: torch.ones(t, 1),
        }
    )
    td.set(keys.NEXT, nxt)
    return actor, td.unsqueeze(0)


@pytest.mark.parametrize("kind", ["oft", "flow"])
def test_score_batch_takes_the_behaviour_log_prob_of_the_steps_each_macro_step_ran(kind):
    actor, b = recorded_rollout(kind)
    steps = b[keys.STEP_LOG_PROB].clone()  # [1, T, k] as the worker recorded them
    executed = torch.tensor([[3, 1, 3, 2]])  # two chunks cut (their episodes ended after 1 and 2 steps)
    out = score_batch(actor, b, chunk=2, reference=actor, executed=executed)
    ran = torch.arange(3) < executed.unsqueeze(-1)
    torch.testing.assert_close(b[keys.SAMPLE_LOG_PROB], (steps * ran).sum(-1))
    assert out["logprob_gap"] < 1e-5  # the learner's recomputed log-prob scores the same steps
    torch.testing.assert_close(b[keys.REF_LOG_PROB], b[keys.SAMPLE_LOG_PROB], atol=1e-5, rtol=0)
    assert b[keys.EXECUTED_STEPS].tolist() == executed.tolist()
    # the loss reads the steps from the minibatch: ratio 1, no KL, on the cut chunks too
    add_advantages(b, executed, gamma=0.9, lmbda=0.95, chunk_length=3, normalize=True)
    res = ChunkPPOLoss(actor, kl_coef=0.1)(b.reshape(-1).exclude(keys.NEXT))
    assert abs(float(res["kl_approx"])) < 1e-5 and abs(float(res["kl_initial"])) < 1e-5


def test_the_critic_loss_compares_normalised_values_with_normalised_targets():
    actor, b = recorded_rollout("oft")
    torch.nn.init.normal_(actor.value.net[-1].weight)
    score_batch(actor, b, chunk=4)
    add_advantages(b, torch.full((1, 4), 3), gamma=0.9, lmbda=0.95, chunk_length=3)
    actor.value.update_target_stats(100.0 + 10.0 * torch.randn(64))  # value units far from 1
    flat = b.reshape(-1).exclude(keys.NEXT)
    flat[keys.VALUE_TARGET] = actor.value(flat[keys.VLM_OUTPUT], flat[keys.VLM_MASK]).detach()
    loss = ChunkPPOLoss(actor)
    assert (
        float(loss(flat, actor_loss=False)["loss_critic"].detach()) < 1e-6
    )  # the targets are what the critic predicts
    flat[keys.VALUE_TARGET] = flat[keys.VALUE_TARGET] + actor.value.target_std  # one std off
    torch.testing.assert_close(loss(flat, actor_loss=False)["loss_critic"], torch.tensor(0.5), atol=1e-4, rtol=0)


def test_a_single_workers_row_is_refused_rather_than_scored_into_a_copy():
    b = batch([1, 2], [2, 3], [False, False], [False, False])[0]  # [T]: what async collection yields
    with pytest.raises(ValueError, match=r"expected a \[W, T\] batch"):
        score_batch(FakeActor(), b, chunk=8)
