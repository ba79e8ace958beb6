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
from datetime import timedelta
from typing import Callable

# How long the driver waits for every worker to join TorchRL's Ray weight-sync process group (and, after, for each
# send/receive of the weights). TorchRL 0.15 fixes it at 60 s in a module constant (``_DIST_TIMEOUT`` in
# ``torchrl.weight_update._ray``, used for the gloo group of the driver and of each worker) although its own
# ``_setup_distributed_connection_sender`` says workers get 300 s to be ready: a worker joins only after it has built
# its ManiSkill env and policy, which on a loaded 2-core machine took longer than 60 s ("DistStoreError: wait timeout
# after 60000ms, keys: /weight-sync/.../0/1"). docs/stack.md "Ray weight sync".
WEIGHT_SYNC_TIMEOUT = timedelta(seconds=300)


def widen_weight_sync_timeout(timeout: timedelta = WEIGHT_SYNC_TIMEOUT) -> timedelta:
    """Raise TorchRL's Ray weight-sync timeout to at least ``timeout`` in this process; returns the one now in force.

    :func:`make_ray_collector` calls it in the driver before the collector is built, and in each worker before its
    env is built (:func:`worker_env_fns`), so the workers' side of the group (each waits for the others) waits as
    long. A TorchRL without the constant is left as it is."""
    from torchrl.weight_update import _ray

    current = getattr(_ray, "_DIST_TIMEOUT", None)
    if current is None:
        return timeout
    if current < timeout:
        _ray._DIST_TIMEOUT = timeout
    return _ray._DIST_TIMEOUT


def _env_with_weight_sync_timeout(make_env: Callable):
    widen_weight_sync_timeout()
    return make_env()


def worker_env_fns(env_fns: list[Callable]) -> list[Callable]:
    """``env_fns`` as the Ray workers call them: each widens the weight-sync timeout in its worker, then builds the
    env (picklable: a partial of a module-level function)."""
    return [functools.partial(_env_with_weight_sync_timeout, fn) for fn in env_fns]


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
    widen_weight_sync_timeout()
    with warnings.catch_warnings():
        # with a policy_factory TorchRL warns that weight updates are a no-op: they are not, its Ray weight-sync
        # scheme sends them (tests/stages/test_rl_stage.py checks the workers act with the pushed weights)
        warnings.filterwarnings("ignore", message="The policy is not an nn.Module")
        return RayCollector(
            worker_env_fns(env_fns),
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
