"""Policy rollouts through TorchRL's ``RayCollector`` on ManiSkill workers (evaluation, RL).

Where a stage wants a stream of frames with weight updates after every optimisation step (PPO),
TorchRL's own distributed collector fits better than our episode pool: each Ray actor owns a
ManiSkill env (CPU backend: one env per process) and runs a ``Collector``; the driver pushes new
weights with ``collector.update_policy_weights_()``. Whole episodes for a store come from
:meth:`fvla_rl.collectors.workers.EpisodeWorker.rollout` instead.
"""

from __future__ import annotations

import functools


def make_ray_collector(task: str, policy, *, frames_per_batch: int, total_frames: int = -1,
                       num_workers: int = 2, resolution: int = 64, control_mode: str = "pd_ee_delta_pose",
                       lite_wrist_camera: bool | None = None, sync: bool = True, ray_address: str | None = None):
    """A ``torchrl.collectors.distributed.RayCollector`` over ``num_workers`` ManiSkill env actors."""
    from torchrl.collectors.distributed import RayCollector

    from fvla_rl.collectors.pool import init_ray
    from fvla_rl.envs.maniskill import make_env

    init_ray(num_cpus=num_workers, address=ray_address)
    env_fn = functools.partial(make_env, task, resolution=resolution, control_mode=control_mode,
                               lite_wrist_camera=lite_wrist_camera)
    return RayCollector(
        [env_fn] * num_workers,
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=total_frames,
        num_collectors=num_workers,
        sync=sync,
        remote_configs=dict(num_cpus=1, num_gpus=0),
    )
