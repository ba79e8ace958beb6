"""Chunk accounting for RL fine-tuning: an action chunk is one macro-action (the `rl` stage's advantages,
docs/stages/rl.md).

The policy acts every ``k`` env steps and executes ``k`` actions of its chunk. One macro-step's reward is the
discounted sum of the rewards inside the chunk, and its bootstrap uses gamma^n, n being the env steps the chunk
actually ran (``k``, or fewer when the episode ended inside it):

    R_t = sum_{i < n_t} gamma^i r_{t,i}          delta_t = R_t + gamma^{n_t} V(s_{t+1}) (1 - terminated_t) - V(s_t)

GAE then runs over macro-steps with TorchRL's ``generalized_advantage_estimate`` (gamma^k, lambda). Its discount
is one scalar, so a chunk cut short by a time limit (truncated, not terminated: it still bootstraps from the
value) gets the difference ``(gamma^n - gamma^k) V(s_{t+1})`` folded into its reward. A terminated chunk never
bootstraps. The advantages are exactly those of the per-macro-step recursion (tests/objectives/test_macro.py).
"""

from __future__ import annotations

import torch


def chunk_returns(rewards: torch.Tensor, executed: torch.Tensor, gamma: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``rewards [..., T, k]`` (zeros past ``executed``), ``executed [..., T]`` env steps run per chunk ->
    ``(R [..., T], gamma ** executed [..., T])``."""
    k = rewards.shape[-1]
    if (executed < 1).any() or (executed > k).any():
        raise ValueError(
            f"executed steps per chunk must be in 1..{k} (the chunk length), got {executed.unique().tolist()}"
        )
    steps = torch.arange(k, device=rewards.device)
    ran = steps < executed.unsqueeze(-1)
    discounts = gamma ** steps.to(rewards.dtype)
    return (rewards * ran * discounts).sum(-1), gamma ** executed.to(rewards.dtype)


def macro_gae(
    rewards: torch.Tensor,
    executed: torch.Tensor,
    values: torch.Tensor,
    next_values: torch.Tensor,
    done: torch.Tensor,
    terminated: torch.Tensor,
    gamma: float,
    lmbda: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """GAE over macro-steps from the per-step rewards ``rewards [..., T, k]`` (zeros past ``executed [..., T]``):
    ``(advantage [..., T, 1], value_target [..., T, 1])``; the other arguments as :func:`macro_gae_from_returns`."""
    ret, _ = chunk_returns(rewards, executed, gamma)
    return macro_gae_from_returns(
        ret.unsqueeze(-1), executed, values, next_values, done, terminated, gamma, lmbda, rewards.shape[-1]
    )


def macro_gae_from_returns(
    returns: torch.Tensor,
    executed: torch.Tensor,
    values: torch.Tensor,
    next_values: torch.Tensor,
    done: torch.Tensor,
    terminated: torch.Tensor,
    gamma: float,
    lmbda: float,
    chunk_length: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """GAE over macro-steps from the discounted chunk returns ``returns [..., T, 1]`` (what
    :func:`fvla_rl.envs.chunks.make_chunk_env` gives as the reward):
    ``(advantage [..., T, 1], value_target [..., T, 1])``.

    ``executed [..., T]`` env steps per macro-step (1..``chunk_length``); ``values``, ``next_values``, ``done``,
    ``terminated`` ``[..., T, 1]`` (TorchRL's layout, time at dim -2). ``done`` ends a trajectory (terminated or
    truncated); only ``terminated`` stops the bootstrap."""
    from torchrl.objectives.value.functional import generalized_advantage_estimate

    if not (done | ~terminated).all():
        raise ValueError("a terminated step must also be done")
    k = chunk_length
    if (executed < 1).any() or (executed > k).any():
        raise ValueError(
            f"executed steps per chunk must be in 1..{k} (the chunk length), got {executed.unique().tolist()}"
        )
    disc = gamma ** executed.to(returns.dtype)
    # a chunk that ran n < k steps bootstraps with gamma^n, not the scalar gamma^k of the recursion
    correction = (disc - gamma**k).unsqueeze(-1) * next_values * (~terminated)
    return generalized_advantage_estimate(gamma**k, lmbda, values, next_values, returns + correction, done, terminated)
