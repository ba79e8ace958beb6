"""Small rollout policies for the workers: random actions (benchmarks, smoke tests of rollouts).

Trained policies come from :mod:`fvla_rl.models` (the rollout-policy graph); any TensorDict module
reading ``pixels``/``proprio`` and writing ``action`` works with :meth:`EpisodeWorker.rollout`.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from fvla_rl import keys


class _Uniform(nn.Module):
    def __init__(self, action_dim: int, low: float, high: float):
        super().__init__()
        self.action_dim, self.low, self.high = action_dim, low, high

    def forward(self, proprio: torch.Tensor) -> torch.Tensor:
        shape = proprio.shape[:-1] + (self.action_dim,)
        return torch.rand(shape, device=proprio.device) * (self.high - self.low) + self.low


def random_policy(action_dim: int = 7, low: float = -1.0, high: float = 1.0) -> TensorDictModule:
    """Uniform actions in ``[low, high]`` (pd_ee_delta_pose actions are normalised to [-1, 1])."""
    return TensorDictModule(_Uniform(action_dim, low, high), in_keys=[keys.PROPRIO], out_keys=[keys.ACTION])


class _Constant(nn.Module):
    def __init__(self, action_dim: int, value: float):
        super().__init__()
        self.value = nn.Parameter(torch.full((action_dim,), float(value)))

    def forward(self, proprio: torch.Tensor) -> torch.Tensor:
        return self.value.expand(*proprio.shape[:-1], self.value.shape[0])


def constant_policy(action_dim: int = 7, value: float = 0.0) -> TensorDictModule:
    """The same action every step, from a learnable parameter (``module.value``): a policy whose weights
    are visible in its actions, for checking that weight updates reach the workers."""
    return TensorDictModule(_Constant(action_dim, value), in_keys=[keys.PROPRIO], out_keys=[keys.ACTION])
