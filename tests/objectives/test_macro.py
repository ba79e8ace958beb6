"""Chunk accounting of fvla_rl/objectives/macro.py on constructed trajectories, against the recursion written out."""

import pytest
import torch

from fvla_rl.objectives.macro import chunk_returns, macro_gae

G, L = 0.9, 0.95


def reference_gae(R, disc, v, nv, done, term, lmbda):
    """The macro-step recursion by hand: delta_t = R_t + disc_t V' (1 - term) - V; A_t = delta_t + disc_t lambda A_{t+1}
    (1 - done)."""
    adv, nxt = [], 0.0
    for t in reversed(range(len(R))):
        delta = R[t] + disc[t] * nv[t] * (1 - term[t]) - v[t]
        nxt = delta + disc[t] * lmbda * nxt * (1 - done[t])
        adv.append(nxt)
    return adv[::-1]


def test_rewards_inside_a_chunk_are_summed_with_discounting_up_to_the_steps_it_ran():
    rewards = torch.tensor([[1.0, 2.0, 3.0], [1.0, 1.0, 0.0]])
    ret, disc = chunk_returns(rewards, torch.tensor([3, 2]), G)
    assert ret.tolist() == pytest.approx([1 + 2 * G + 3 * G**2, 1 + G])
    assert disc.tolist() == pytest.approx([G**3, G**2])
    with pytest.raises(ValueError, match="1..3"):
        chunk_returns(rewards, torch.tensor([4, 0]), G)


@pytest.mark.parametrize("terminated", [False, True])
def test_a_time_limit_inside_a_chunk_bootstraps_from_the_value_and_a_termination_does_not(terminated):
    # 3 macro-steps of k=4; the episode ends inside the third chunk after 2 steps
    rewards = torch.tensor([[0.0, 0.0, 0.0, 1.0], [0.5, 0.0, 0.0, 0.0], [0.0, 2.0, 0.0, 0.0]])
    executed = torch.tensor([4, 4, 2])
    v = torch.tensor([[0.3], [0.6], [0.8]])
    nv = torch.tensor([[0.6], [0.8], [5.0]])  # V(s') after the last chunk: 5, used only when truncated
    done = torch.tensor([[False], [False], [True]])
    term = torch.tensor([[False], [False], [terminated]])
    adv, target = macro_gae(rewards, executed, v, nv, done, term, G, L)
    R, disc = chunk_returns(rewards, executed, G)
    want = reference_gae(
        R.tolist(),
        disc.tolist(),
        v[:, 0].tolist(),
        nv[:, 0].tolist(),
        done[:, 0].float().tolist(),
        term[:, 0].float().tolist(),
        L,
    )
    assert adv[:, 0].tolist() == pytest.approx(want, abs=1e-6)
    assert target[:, 0].tolist() == pytest.approx((adv + v)[:, 0].tolist(), abs=1e-6)
    last = R[2].item() + (0.0 if terminated else G**2 * 5.0) - 0.8  # gamma^2: the chunk ran 2 steps
    assert adv[2, 0].item() == pytest.approx(last, abs=1e-6)


def test_a_terminated_step_that_is_not_done_is_refused():
    one = torch.ones(1, 1)
    with pytest.raises(ValueError, match="also be done"):
        macro_gae(torch.zeros(1, 2), torch.tensor([2]), one, one, torch.tensor([[False]]), torch.tensor([[True]]), G, L)
