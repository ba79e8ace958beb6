"""Policy rollouts on the same ManiSkill workers: in-process episodes and TorchRL's RayCollector."""

import pytest
import torch

from fvla_rl import keys
from fvla_rl.collectors.policies import constant_policy
from fvla_rl.collectors.workers import EpisodeWorker


@pytest.mark.slow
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


@pytest.mark.slow
def test_ray_collector_streams_batches_from_two_workers_with_pushed_weights():
    from fvla_rl.collectors.rollouts import make_ray_collector, maniskill_env_fns

    policy = constant_policy()  # the workers get a copy with value 0
    collector = make_ray_collector(
        maniskill_env_fns("PickCube", 2, resolution=32), policy, frames_per_batch=16, total_frames=32
    )
    try:
        with torch.no_grad():
            policy.module.value.fill_(0.3)
        collector.update_policy_weights_(policy)  # what RL does after every update
        batches = [b for b in collector]  # not list(): RayCollector.__len__ is broken in torchrl 0.15
    finally:
        collector.shutdown()
    assert len(batches) == 2
    for b in batches:
        assert b.numel() == 16
        assert b[keys.PIXELS].shape[-4:] == (2, 3, 32, 32)
        assert torch.allclose(b[keys.ACTION], torch.full_like(b[keys.ACTION], 0.3))  # the pushed weights acted


@pytest.mark.slow
def test_pool_larger_than_running_ray_is_an_error_not_a_hang():
    from fvla_rl.collectors.pool import init_ray

    init_ray(num_cpus=2)
    with pytest.raises(RuntimeError, match="already running with 2 CPUs but 3 workers"):
        init_ray(num_cpus=3)


def _trajectory(length, terminated_at=None):
    """A TorchRL-rollout-shaped TensorDict ``[L]`` with flags of t+1 under ``next``."""
    from tensordict import TensorDict

    term = torch.zeros(length, 1, dtype=torch.bool)
    if terminated_at is not None:
        term[terminated_at] = True
    nxt = TensorDict(
        {
            keys.DONE: term.clone(),
            keys.TERMINATED: term,
            keys.TRUNCATED: torch.zeros_like(term),
            keys.SUCCESS: term.clone(),
            keys.REWARD: torch.zeros(length, 1),
        },
        [length],
    )
    return TensorDict(
        {
            keys.PIXELS: torch.zeros(length, 2, 3, 8, 8, dtype=torch.uint8),
            keys.PROPRIO: torch.zeros(length, 18),
            keys.ACTION: torch.zeros(length, 7),
            keys.NEXT: nxt,
        },
        [length],
    )


def test_rollout_cut_at_max_steps_is_truncated_and_done_is_terminated_or_truncated():
    from fvla_rl.collectors.workers import _rollout_to_rows

    cut = _rollout_to_rows(_trajectory(5))[keys.NEXT]
    assert cut[keys.TRUNCATED].squeeze(-1).tolist() == [False] * 4 + [True]
    assert cut[keys.DONE].squeeze(-1).tolist() == [False] * 4 + [True]
    ended = _rollout_to_rows(_trajectory(5, terminated_at=4))[keys.NEXT]
    assert not ended[keys.TRUNCATED].any() and ended[keys.TERMINATED].squeeze(-1)[-1]
    for flags in (cut, ended):
        assert torch.equal(flags[keys.DONE], flags[keys.TERMINATED] | flags[keys.TRUNCATED])


def test_worker_close_closes_its_demo_recorders_and_envs():
    class Owner:
        closed = 0

        def close(self):
            self.closed += 1

    worker = EpisodeWorker(0, resolution=32)
    rec, env = Owner(), Owner()
    worker._recorders["PickCube-v1"], worker._envs["PushCube-v1"] = rec, env
    worker.close()
    assert (rec.closed, env.closed) == (1, 1) and not worker._recorders and not worker._envs


def test_weight_sync_waits_for_slow_workers_in_the_driver_and_in_each_worker(monkeypatch):
    # TorchRL's Ray weight sync waits 60 s for every worker to join its gloo group; a worker joins after building its
    # env, which on a loaded 2-core machine took longer (DistStoreError in the RL benchmark test)
    from datetime import timedelta

    from torchrl.weight_update import _ray

    from fvla_rl.collectors.rollouts import WEIGHT_SYNC_TIMEOUT, widen_weight_sync_timeout, worker_env_fns

    monkeypatch.setattr(_ray, "_DIST_TIMEOUT", timedelta(seconds=60))
    built = []
    (fn,) = worker_env_fns([lambda: built.append(_ray._DIST_TIMEOUT) or "env"])
    assert fn() == "env" and built == [WEIGHT_SYNC_TIMEOUT] >= [timedelta(seconds=300)]  # widened before the env
    monkeypatch.setattr(_ray, "_DIST_TIMEOUT", timedelta(hours=1))
    assert widen_weight_sync_timeout() == timedelta(hours=1)  # a longer one is kept
