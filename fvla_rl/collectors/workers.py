"""ManiSkill workers: one process owns the environments of the tasks it is given, keeps them alive
(``gym.make`` costs seconds), and produces whole episodes, scripted demos or policy rollouts.

:class:`EpisodeWorker` is plain Python; :func:`ray_worker_class` turns it into a Ray actor. The same
class runs in-process when Ray is off (``workers=0``), so both paths share every line of episode code.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Callable

import torch

from fvla_rl import keys
from fvla_rl.envs.privileged import state_layout


@dataclass
class EpisodeResult:
    """What a worker sends back for one job. ``episode`` is None when the job produced nothing."""

    task: str
    seed: int
    worker: int
    episode: object | None  # TensorDict [L] in the per-step layout
    ok: bool
    info: dict
    seconds: float


class EpisodeWorker:
    """Owns ManiSkill envs in one process and produces episodes for ``(task, seed)`` jobs.

    Args:
        worker_id: recorded with every episode (provenance).
        resolution, control_mode, lite_wrist_camera: passed to the envs.
    """

    def __init__(self, worker_id: int, resolution: int = 128, control_mode: str = "pd_ee_delta_pose",
                 lite_wrist_camera: bool | None = None):
        self.worker_id = worker_id
        self.env_kwargs = dict(resolution=resolution, control_mode=control_mode, lite_wrist_camera=lite_wrist_camera)
        self._recorders: dict = {}
        self._envs: dict = {}
        torch.set_num_threads(1)  # one core per worker: the renderer and physics are single-threaded

    def pid(self) -> int:
        return os.getpid()

    def demo(self, task: str, seed: int) -> EpisodeResult:
        """A motion-planning demonstration converted to the policy control mode."""
        from fvla_rl.data.demos import DemoRecorder

        t0 = time.perf_counter()
        rec = self._recorders.get(task)
        if rec is None:
            rec = self._recorders[task] = DemoRecorder(task, **self.env_kwargs)
        res = rec.record(seed)
        info = dict(planner_success=res.planner_success, converted_success=res.converted_success,
                    length=res.length, plan_seconds=res.plan_seconds, total_seconds=res.total_seconds,
                    control_freq=rec.control_freq, privileged_layout=state_layout(rec.task))
        ok = res.episode is not None
        return EpisodeResult(task, seed, self.worker_id, res.episode, ok, info, time.perf_counter() - t0)

    def rollout(self, task: str, seed: int, policy_factory: Callable, policy_state: dict | None = None,
                max_steps: int | None = None) -> EpisodeResult:
        """Roll out a policy (a TensorDict module built by ``policy_factory()``) for one episode.

        ``policy_state`` (a state dict) is loaded into the policy first, so a driver can broadcast new
        weights every call; evaluation and RL fine-tuning use this path.
        """
        from fvla_rl.envs.maniskill import make_env

        t0 = time.perf_counter()
        env = self._envs.get(task)
        if env is None:
            env = self._envs[task] = make_env(task, **self.env_kwargs)
        policy = policy_factory()
        if policy_state is not None:
            policy.load_state_dict(policy_state)
        steps = max_steps or env.max_episode_steps
        env.set_seed(seed)
        with torch.no_grad():
            traj = env.rollout(steps, policy=policy, break_when_any_done=True)
        episode = _rollout_to_rows(traj)
        success = bool(episode[keys.NEXT, keys.SUCCESS].any())
        info = dict(length=episode.batch_size[0], success=success,
                    ret=float(episode[keys.NEXT, keys.REWARD].sum()), privileged_layout=state_layout(env.task))
        return EpisodeResult(task, seed, self.worker_id, episode, True, info, time.perf_counter() - t0)

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()
        self._recorders.clear()


def _rollout_to_rows(traj):
    """A TorchRL rollout ``[L]`` -> store rows (observation at t, action at t, flags of t+1)."""
    rows = traj.select(keys.PIXELS, keys.PROPRIO, keys.ACTION, keys.PRIVILEGED_STATE, strict=False).clone()
    nxt = traj[keys.NEXT]
    flags = nxt.select(keys.DONE, keys.TERMINATED, keys.TRUNCATED, keys.SUCCESS, keys.REWARD).clone()
    flags[keys.DONE][-1] = True  # an episode cut at max_steps still ends here in the store
    rows.set(keys.NEXT, flags)
    rows.set(keys.STEP, torch.arange(rows.batch_size[0]))
    return rows


def ray_worker_class(num_cpus: float = 1.0):
    """The Ray actor class of :class:`EpisodeWorker` (Ray imported only when needed)."""
    import ray

    return ray.remote(num_cpus=num_cpus, max_restarts=0)(EpisodeWorker)
