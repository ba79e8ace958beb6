"""Policy rollouts through TorchRL's ``RayCollector`` on ManiSkill workers (RL fine-tuning).

Where a stage wants a stream of frames with weight updates after every optimisation step (PPO),
TorchRL's own distributed collector fits better than our episode pool: each Ray actor owns a
ManiSkill env (CPU backend: one env per process) and runs a ``Collector``; the driver pushes new
weights with ``collector.update_policy_weights_()``, and with ``track_policy_version`` every frame
carries the ``policy_version`` that produced it (bumped on each worker when the new weights land).
Whole episodes for a store come from :meth:`fvla_rl.collectors.workers.EpisodeWorker.rollout` instead.
"""

from __future__ import annotations

import functools
import warnings
from typing import Callable


def maniskill_env_fns(task: str, workers: int, make=None, **env_kwargs) -> list[Callable]:
    """One env constructor per worker (``make``: :func:`fvla_rl.envs.maniskill.make_env` by default)."""
    if make is None:
        from fvla_rl.envs.maniskill import make_env as make
    return [functools.partial(make, task, **env_kwargs) for _ in range(workers)]


def make_ray_collector(
    env_fns: list[Callable],
    policy=None,
    *,
    policy_factory: Callable | list[Callable] | None = None,
    frames_per_batch: int,
    total_frames: int = -1,
    sync: bool = True,
    ray_address: str | None = None,
    track_policy_version: bool = False,
    trust_policy: bool | None = None,
):
    """A ``torchrl.collectors.distributed.RayCollector``: one Ray actor (1 CPU) per env constructor of ``env_fns``.

    ``frames_per_batch`` counts env steps of the envs (macro-steps for a chunk env) over all workers; with
    ``sync`` each batch is ``[workers, frames_per_batch / workers]``, collected after the last weight push.
    ``policy_factory`` (instead of ``policy``): builds each worker's policy in the worker (nothing large is pickled;
    push the weights with ``update_policy_weights_`` before the first batch); a list gives one factory per worker, in
    the order of ``env_fns`` (the RL stage seeds each worker's sampling noise so). ``trust_policy``: the policy reads
    and writes a TensorDict itself (no wrapping by the collector)."""
    from torchrl.collectors.distributed import RayCollector

    from fvla_rl.collectors.pool import init_ray

    workers = len(env_fns)
    if workers < 1:
        raise ValueError("make_ray_collector needs at least one env constructor (one per worker)")
    if frames_per_batch % workers:
        raise ValueError(f"frames_per_batch={frames_per_batch} must be a multiple of the {workers} workers")
    init_ray(num_cpus=workers, address=ray_address)
    with warnings.catch_warnings():
        # with a policy_factory TorchRL warns that weight updates are a no-op: they are not, its Ray weight-sync
        # scheme sends them (tests/stages/test_rl_stage.py checks the workers act with the pushed weights)
        warnings.filterwarnings("ignore", message="The policy is not an nn.Module")
        return RayCollector(
            list(env_fns),
            policy,
            policy_factory=policy_factory,
            trust_policy=trust_policy,
            frames_per_batch=frames_per_batch,
            total_frames=total_frames,
            num_collectors=workers,
            sync=sync,
            collector_kwargs=dict(track_policy_version=track_policy_version),
            remote_configs=dict(num_cpus=1, num_gpus=0),
        )
