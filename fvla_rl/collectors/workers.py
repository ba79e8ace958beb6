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
from fvla_rl.envs.privileged import episode_progress, state_layout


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
        resolution, control_mode, lite_wrist_camera, render_backend: passed to the envs (None: this machine's
            default; collect and evaluation pass the store's render settings, so every worker renders alike).
        settle_steps: collect's, for demos recorded with frames (:class:`~fvla_rl.envs.demos.DemoRecorder`).
    """

    def __init__(
        self,
        worker_id: int,
        resolution: int = 128,
        control_mode: str = "pd_ee_delta_pose",
        lite_wrist_camera: bool | None = None,
        render_backend: str | None = None,
        settle_steps: int = 0,
    ):
        self.worker_id = worker_id
        self.settle_steps = settle_steps  # demos recorded with frames go on this many steps after their first success
        self.env_kwargs = dict(
            resolution=resolution,
            control_mode=control_mode,
            lite_wrist_camera=lite_wrist_camera,
            render_backend=render_backend,
        )
        self._recorders: dict = {}
        self._envs: dict = {}
        self._policies: dict = {}  # (model directory, execute_steps) -> a loaded policy (evaluation)
        torch.set_num_threads(1)  # one core per worker: the renderer and physics are single-threaded

    def pid(self) -> int:
        return os.getpid()

    def demo(self, task: str, seed: int, frames: bool = True) -> EpisodeResult:
        """A motion-planning demonstration converted to the policy control mode; ``frames=False``: re-executed without
        rendering and without the episode (the demonstrator row of an evaluation needs only success and length)."""
        from fvla_rl.envs.demos import DemoRecorder

        t0 = time.perf_counter()
        rec = self._recorders.get((task, frames))
        if rec is None:
            settle = self.settle_steps if frames else 0  # the demonstrator row of an evaluation ends at its success
            rec = self._recorders[task, frames] = DemoRecorder(
                task, **self.env_kwargs, frames=frames, settle_steps=settle
            )
        res = rec.record(seed)
        info = dict(
            planner_success=res.planner_success,
            converted_success=res.converted_success,
            length=res.length,
            plan_seconds=res.plan_seconds,
            total_seconds=res.total_seconds,
            control_freq=rec.control_freq,
            privileged_layout=state_layout(rec.task),
        )
        ok = res.episode is not None if frames else res.converted_success
        return EpisodeResult(task, seed, self.worker_id, res.episode, ok, info, time.perf_counter() - t0)

    def rollout(
        self,
        task: str,
        seed: int,
        policy_factory: Callable,
        policy_state: dict | None = None,
        max_steps: int | None = None,
    ) -> EpisodeResult:
        """Roll out a policy (a TensorDict module built by ``policy_factory()``) for one episode.

        ``policy_state`` (a state dict) is loaded into the policy first, so a driver can broadcast new
        weights every call; evaluation and RL fine-tuning use this path.
        """
        from fvla_rl.envs.maniskill import make_env

        t0 = time.perf_counter()
        env = self._envs.get((task, max_steps))  # the limit lives in the env (ManiSkill's time-limit wrapper)
        if env is None:
            env = self._envs[(task, max_steps)] = make_env(task, max_episode_steps=max_steps, **self.env_kwargs)
        policy = policy_factory()
        if policy_state is not None:
            policy.load_state_dict(policy_state)
        steps = env.max_episode_steps
        with torch.no_grad():
            traj = env.rollout(
                steps, policy=policy, break_when_any_done=True, auto_reset=False, tensordict=seeded_reset(env, seed)
            )
        episode = _rollout_to_rows(traj)
        success = bool(episode[keys.NEXT, keys.SUCCESS].any())
        info = dict(
            length=episode.batch_size[0],
            success=success,
            ret=float(episode[keys.NEXT, keys.REWARD].sum()),
            privileged_layout=state_layout(env.task),
        )
        return EpisodeResult(task, seed, self.worker_id, episode, True, info, time.perf_counter() - t0)

    def evaluate(
        self,
        task: str,
        seed: int,
        policy_dir: str,
        execute_steps: int,
        max_steps: int | None = None,
        video: bool = False,
        normalizer_store: str | None = None,
        temporal_ensemble: float | None = None,
    ) -> EpisodeResult:
        """One closed-loop episode of the policy saved in ``policy_dir`` (:class:`FutureVLAPolicy`): every
        ``execute_steps`` env steps the policy replans, and TorchRL's ``MultiAction`` runs the k steps of the
        chunk as one macro-step (``temporal_ensemble``: k = 1, the mean of the step's predictions). ``seed`` seeds
        the scene and the flow head's noise, so a job is reproducible.
        ``info``: success, length (env steps), return, progress (how far it got); ``episode``: the frames at every
        replanning step (for videos) when ``video``. A policy trained on a mixture of stores acts with the statistics
        of the store holding ``task`` (or of ``normalizer_store``).
        """
        from torchrl.envs.transforms import MultiAction

        from fvla_rl.envs.maniskill import make_env
        from fvla_rl.models.policy import FutureVLAPolicy

        t0 = time.perf_counter()
        # the limit is ManiSkill's time-limit wrapper's: passed to gym.make, so one env per (task, k, limit)
        env_key = ("eval", task, execute_steps, max_steps)
        env = self._envs.get(env_key)
        if env is None:
            env = make_env(task, max_episode_steps=max_steps, **self.env_kwargs)
            env.append_transform(MultiAction.from_vla(reward_aggregation="sum"))
            self._envs[env_key] = env
        from fvla_rl.models.checkpoint import read_config

        # a rewritten directory is reloaded; the task picks a mixture's normaliser
        key = (policy_dir, execute_steps, read_config(policy_dir)["weights"], task, normalizer_store, temporal_ensemble)
        policy = self._policies.get(key)
        if policy is None:
            for stale in [
                k for k in self._policies if k[:2] == key[:2] and k[2] != key[2]
            ]:  # align's eval_every rewrites one directory per eval
                del self._policies[stale]
            policy = self._policies[key] = FutureVLAPolicy.from_pretrained(
                policy_dir,
                execute_steps,
                generator=torch.Generator(),
                task=task,
                normalizer_store=normalizer_store,
                temporal_ensemble=temporal_ensemble,
            )
        policy.generator.manual_seed(seed)
        policy.reset()
        steps = env.max_episode_steps
        with torch.no_grad():
            traj = env.rollout(
                -(-steps // execute_steps),
                policy=policy,
                break_when_any_done=True,
                auto_reset=False,
                tensordict=seeded_reset(env, seed),
            )
        length = int(torch.as_tensor(env.base_env._env.unwrapped.elapsed_steps).reshape(-1)[0])
        success = bool(traj[keys.NEXT, keys.SUCCESS].any())
        # the scene at every replanning step and the last: how far the episode got (reached, lifted, near the goal)
        states = _observed(traj, keys.PRIVILEGED_STATE)
        info = dict(
            length=length,
            success=success,
            ret=float(traj[keys.NEXT, keys.REWARD].sum()),
            replans=traj.batch_size[0],
            max_steps=steps,
            progress=episode_progress(states.numpy(), state_layout(env.task), env.task),
        )
        frames = _observed(traj, keys.PIXELS) if video else None
        return EpisodeResult(task, seed, self.worker_id, frames, True, info, time.perf_counter() - t0)

    def close(self) -> None:
        """Close every env this worker owns: rollout envs and the demo recorders' SAPIEN envs."""
        for owner in (*self._envs.values(), *self._recorders.values()):
            owner.close()
        self._envs.clear()
        self._recorders.clear()


def _observed(traj, key: str) -> torch.Tensor:
    """``key`` of every observation of a rollout: each step's, then the one after the last step."""
    return torch.cat([traj[key], traj[keys.NEXT, key][-1:]])


def seeded_reset(env, seed: int):
    """``env.reset(seed=seed)``: the scene (object and goal placement) of ``seed``.

    TorchRL's ``env.set_seed(seed)`` followed by a plain reset does not give ManiSkill's reset that seed:
    the robot's start matches but the objects land elsewhere on every fresh env (measured: PushCube's cube
    at two positions for one seed), so rollouts were not reproducible. The seed must reach ManiSkill's reset.
    """
    return env.reset(seed=seed)


def _rollout_to_rows(traj):
    """A TorchRL rollout ``[L]`` -> store rows (observation at t, action at t, flags of t+1)."""
    rows = traj.select(keys.PIXELS, keys.PROPRIO, keys.ACTION, keys.PRIVILEGED_STATE, strict=False).clone()
    nxt = traj[keys.NEXT]
    flags = nxt.select(keys.DONE, keys.TERMINATED, keys.TRUNCATED, keys.SUCCESS, keys.REWARD).clone()
    # An episode cut at max_steps ends here in the store, as a truncation: done = terminated | truncated.
    flags[keys.TRUNCATED][-1] |= ~flags[keys.TERMINATED][-1]
    flags[keys.DONE][-1] = True
    rows.set(keys.NEXT, flags)
    rows.set(keys.STEP, torch.arange(rows.batch_size[0]))
    return rows


def ray_worker_class(num_cpus: float = 1.0):
    """The Ray actor class of :class:`EpisodeWorker` (Ray imported only when needed)."""
    import ray

    # WorkerPool replaces dead actors itself, so the driver sees (logs, counts) every restart;
    # Ray's max_restarts/max_task_retries would hide them (docs/stack.md).
    return ray.remote(num_cpus=num_cpus, max_restarts=0)(EpisodeWorker)
