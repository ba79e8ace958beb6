"""The learner's side of PPO on chunks (fvla_rl.objectives.ppo) on a constructed batch: which value each macro-step
bootstraps from (truncation: the cut observation's; termination: none; mid-episode: the next entry's), the
recomputed log-probs, and the KL anchor."""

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

    def dist(self, cond, cond_valid=None, proprio=None):
        return _Dist(cond[:, 0, :2], self.log_std.exp())


class _Value(nn.Module):
    def __init__(self):
        super().__init__()
        self.scale = nn.Parameter(torch.ones(()))

    def forward(self, features, mask=None):
        return self.scale * features[:, :1, 0]  # V(s) = the observation's pixel value (set per step below)


class FakeActor(nn.Module):
    """The RLActor interface on observations whose pixels all hold one number v: V(s) = v, the mean action = (v, v)."""

    def __init__(self):
        super().__init__()
        self.stochastic, self.value = _Stochastic(), _Value()
        self.use_state = False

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
    nxt = TensorDict({keys.PIXELS: pix(next_values), keys.DONE: flags(done), keys.TERMINATED: flags(terminated),
                      keys.REWARD: torch.tensor(rewards or [1.0] * t).view(t, 1)}, [t])
    td = TensorDict({keys.PIXELS: pix(values), keys.NEXT: nxt, keys.ACTION_SAMPLE: torch.zeros(t, 2),
                     keys.SAMPLE_LOG_PROB: torch.zeros(t)}, [t])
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
    a0 = 0.5 + 0.9 ** 4 * (0.25 + 0.81 * 9) - 1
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
