"""Policy rollouts on the same ManiSkill workers: in-process episodes and TorchRL's RayCollector."""

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from fvla_rl import keys
from fvla_rl.collectors.policies import random_policy
from fvla_rl.collectors.workers import EpisodeWorker


class _Constant(nn.Module):
    def __init__(self):
        super().__init__()
        self.value = nn.Parameter(torch.zeros(7))

    def forward(self, proprio):
        return self.value.expand(*proprio.shape[:-1], 7)


def constant_policy():
    return TensorDictModule(_Constant(), in_keys=[keys.PROPRIO], out_keys=[keys.ACTION])


def test_worker_rolls_out_a_policy_with_broadcast_weights():
    worker = EpisodeWorker(0, resolution=32)
    state = {"module.value": torch.full((7,), 0.25)}
    res = worker.rollout("PickCube", 0, constant_policy, state, 6)
    ep = res.episode
    assert ep.batch_size == (6,)
    assert torch.allclose(ep[keys.ACTION], torch.full((6, 7), 0.25))  # the broadcast weights were used
    assert ep[keys.PIXELS].shape == (6, 2, 3, 32, 32)
    assert bool(ep[keys.NEXT, keys.DONE][-1]) and torch.equal(ep[keys.STEP], torch.arange(6))
    worker.close()


def test_ray_collector_streams_batches_from_two_workers():
    from fvla_rl.collectors.rollouts import make_ray_collector

    policy = random_policy()
    collector = make_ray_collector("PickCube", policy, frames_per_batch=16, total_frames=32, num_workers=2,
                                   resolution=32)
    try:
        collector.update_policy_weights_(policy)
        batches = [b for b in collector]  # not list(): RayCollector.__len__ is broken in torchrl 0.15
    finally:
        collector.shutdown()
    assert len(batches) == 2
    for b in batches:
        assert b.numel() == 16
        assert b[keys.PIXELS].shape[-4:] == (2, 3, 32, 32)
        assert b[keys.ACTION].abs().max() <= 1.0


def test_pool_larger_than_running_ray_is_an_error_not_a_hang():
    import pytest

    from fvla_rl.collectors.pool import init_ray

    init_ray(num_cpus=2)
    with pytest.raises(RuntimeError, match="already running with 2 CPUs but 3 workers"):
        init_ray(num_cpus=3)
