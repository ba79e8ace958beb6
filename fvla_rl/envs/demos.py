"""Download-free demonstrations: ManiSkill's motion planner, re-executed in the policy's control mode.

No demonstration dataset ships with ManiSkill and ``download_demo`` needs the network, but ManiSkill
ships motion-planning solutions (``mani_skill.examples.motionplanning.panda.solutions``, mplib
0.1.1) for several tabletop tasks. They act in ``pd_joint_pos`` (absolute joint targets); the
policy acts in ``pd_ee_delta_pose`` (normalised end-effector deltas). A demo is produced in two
passes, each in its own long-lived env:

1. **Plan** with ManiSkill's solution in a ``pd_joint_pos`` env with ``obs_mode="state"`` (no
   rendering). The planner's joint-target actions and the initial env state are captured by a
   thin wrapper.
2. **Convert / re-execute** in an env built in the target control mode with both cameras: both
   envs are reset with the seed and set to the captured initial state, then ManiSkill's
   ``from_pd_joint_pos`` steps the planning env with each joint target and the target env with
   the equivalent end-effector action(s) (it re-steps up to 4 times when an action had to be
   clipped). A wrapper on the target env records observation, privileged state (TCP, object and goal
   poses from the scene, :mod:`fvla_rl.envs.privileged`), action, reward and success at every step it
   takes. For ``control_mode="pd_joint_pos"`` the planned actions are replayed as they are.

Why a separate state-only planning env (measured on the shared 2-core CPU box, 64x64, lite wrist
camera; ``python -m fvla_rl.benchmarks.demos --compare-planning``): a 74-step PickCube plan takes
~0.4-0.7 s in a state-only env and ~5 s in a rendering env, i.e. rendering is ~90% of the cost. For
the policy's mode, frames rendered while planning in ``pd_joint_pos`` are useless (the ee-delta
execution takes a different number of steps through slightly different states), so planning in a
rendering env would only add ~5 s per episode. For a ``pd_joint_pos`` target, planning directly in a
rendering env was ~9% faster when every plan succeeds (PickCube, 5 seeds: 5.60 s vs 0.69 s plan +
replay = 6.13 s per episode), but a failed plan then costs ~5 s of rendering instead of ~0.5 s, and
one code path for every mode is simpler: the separate planner is used for every mode.

Determinism: ManiSkill's CPU sim keeps hidden state across ``reset(seed)`` (solver warm starts,
controller internals not in ``get_state_dict``), so the same seed replayed in an env with a different
history can diverge: without care PlugCharger seed 2 converted, then failed on the next try with the
identical 159-step plan. With ``reconfigure=True`` (default) every reset of both envs rebuilds the
scene (``options=dict(reconfigure=True)``, ~0.2-0.3 s per env), which makes a seed's outcome
reproducible and raised PlugCharger's conversion from 2/4 to 4/4 planned episodes (seeds 0-4); it costs
~10% on a short PickCube episode (6.0 -> 6.7 s at 64x64).

Episode-end convention: the episode ends at the **first** step of the converted execution at which
the task reports success (that frame gets ``("next", "done")`` = ``("next", "terminated")`` =
``("next", "success")`` = True; ``truncated`` is always False). This is what ManiSkill's own envs do
under the policy (``terminated = success``), so demo episodes and online episodes end the same way,
and frames after success (a planner still settling) never appear as non-terminal. With
``settle_steps=K > 0`` the recording goes on for K steps after the first success instead: the rest of
the plan (PickCube's ends 3-8 steps after its first success), then a hold action (no end-effector
motion, the last gripper command), so the demo shows the policy what to do once the task is done:
stay (the last frame is the terminal one; ``success`` is the task's flag at each step).
Executions that never reach success are discarded (``converted_success=False``, ``episode=None``). Envs are built
with a huge ``max_episode_steps`` because planned demos often run longer than a task's limit.

mplib note: mplib 0.1.1 segfaults inside ``mplib.Planner`` under numpy >= 2 (a crash, not an
exception); the project pins numpy 1.26.4. :func:`solution_for` refuses to import the solutions
under numpy >= 2 and says so.
"""

from __future__ import annotations

import dataclasses
import importlib
import time
from typing import Any, Callable

import numpy as np

from fvla_rl import keys
from fvla_rl.envs.maniskill import (
    PROPRIO_DIM,
    canonical_task,
    make_gym_env,
    set_wristcam_urdf,
    software_rendering,
    two_views,
)
from fvla_rl.envs.privileged import read_state_np

_SOLUTIONS_PKG = "mani_skill.examples.motionplanning.panda.solutions"
_NO_LIMIT = 100_000  # max_episode_steps for both envs: demos often outlast a task's limit
_MAX_ARM_RETRIES = 4  # from_pd_joint_pos_to_ee steps the target env up to 4x per planned action


class _Solution:
    """A ManiSkill motion-planning solution, imported on first call (importing it imports mplib)."""

    def __init__(self, module: str):
        self.module = module
        self._fn: Callable | None = None

    def __call__(self, env, seed=None, debug=False, vis=False):
        if self._fn is None:
            _check_mplib_numpy()
            self._fn = importlib.import_module(f"{_SOLUTIONS_PKG}.{self.module}").solve
        return self._fn(env, seed=seed, debug=debug, vis=vis)

    def __repr__(self) -> str:
        return f"<solution {_SOLUTIONS_PKG}.{self.module}.solve>"


SUPPORTED_DEMO_TASKS: dict[str, Callable] = {
    "PickCube-v1": _Solution("pick_cube"),
    "PushCube-v1": _Solution("push_cube"),
    "PullCube-v1": _Solution("pull_cube"),
    "StackCube-v1": _Solution("stack_cube"),
    "LiftPegUpright-v1": _Solution("lift_peg_upright"),
    "PlugCharger-v1": _Solution("plug_charger"),
    "PullCubeTool-v1": _Solution("pull_cube_tool"),
    "StackPyramid-v1": _Solution("stack_pyramid"),
    "PlaceSphere-v1": _Solution("place_sphere"),
    "PegInsertionSide-v1": _Solution("peg_insertion_side"),
}
"""Task id -> ManiSkill motion-planning ``solve(env, seed=...)`` (lazy: mplib loads on first call)."""


def _check_mplib_numpy() -> None:
    major = int(np.__version__.split(".")[0])
    if major >= 2:
        raise RuntimeError(
            f"numpy {np.__version__} is installed, but ManiSkill's motion planner (mplib 0.1.1) segfaults "
            "under numpy >= 2 (if `import mplib` / `mplib.Planner` crashes the process, this is why). "
            "Install the project's pin: pip install numpy==1.26.4"
        )


def supported_task(task: str) -> str:
    """Canonical task id with a demo solution, or a ValueError listing the supported tasks."""
    supported = sorted(SUPPORTED_DEMO_TASKS)
    try:
        name = canonical_task(task)
    except ValueError:
        name = None
    if name not in SUPPORTED_DEMO_TASKS:
        raise ValueError(
            f"no demonstration source for task {task!r}: motion-planning demos exist for {supported} "
            f"(ManiSkill's solutions in {_SOLUTIONS_PKG})."
        )
    return name


def solution_for(task: str) -> Callable:
    return SUPPORTED_DEMO_TASKS[supported_task(task)]


@dataclasses.dataclass
class DemoResult:
    """One recorded demo. ``episode`` is None when planning or conversion failed (see the flags).

    ``planner_success``: the solution ran without error and the task reported success at some step
    of the ``pd_joint_pos`` plan. ``converted_success``: the re-execution in the target control mode
    reached success (the episode then ends at that step). Times are wall-clock seconds.
    """

    episode: Any  # TensorDict [L] in the per-step layout of fvla_rl.keys, or None
    planner_success: bool
    converted_success: bool
    length: int  # frames in ``episode`` (0 when None; the executed steps of a successful re-execution without frames)
    plan_seconds: float
    total_seconds: float
    seed: int
    task: str
    plan_length: int = 0  # planned pd_joint_pos steps
    error: str | None = None  # planner exception, if any


def demo_refusal(episode, min_demo_steps: int) -> str | None:
    """Why a converted demo is refused as a demonstration, or None to keep it.

    An episode whose first successful step comes before ``min_demo_steps`` frames succeeded within its first few
    actions: the scene was solved at (or next to) reset, e.g. a PickCube goal placed where the cube
    already lies. Such an episode is marked successful but shows no behaviour to imitate, so it is not stored
    (``fvla collect`` counts it and records the seed in the store's ``refused_seeds``).
    ``episode``: a TensorDict ``[L]`` as :meth:`DemoRecorder.record` returns.
    """
    length = first_success(episode)
    if length < min_demo_steps:
        return (
            f"succeeded after {length} step(s), fewer than min_demo_steps={min_demo_steps}: the scene was solved "
            "at or near reset, so the episode shows nothing to imitate"
        )
    return None


def first_success(episode) -> int:
    """Frames up to and including the first successful step of a recorded demo (its length without settle steps)."""
    success = episode[keys.NEXT, keys.SUCCESS].reshape(-1)
    return int(success.int().argmax()) + 1 if bool(success.any()) else int(success.numel())


def hold_action(control_mode: str, last: np.ndarray) -> np.ndarray:
    """The action that keeps the arm where it is after ``last``: no motion in a delta mode, the last target in an
    absolute one; the gripper keeps its last command either way."""
    if "delta" not in control_mode:
        return last.copy()
    hold = np.zeros_like(last)
    hold[-1] = last[-1]
    return hold


class _DemoComplete(Exception):
    """Raised from inside the conversion loop ``settle_steps`` steps after the first success: the demo ends there."""


def _gym():
    import gymnasium as gym

    return gym


def _to_np(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _flag(info: dict, key: str) -> bool:
    val = info.get(key, False)
    return bool(_to_np(val).reshape(-1)[0]) if val is not None else False


def _action_recorder_cls():
    gym = _gym()

    class ActionRecorder(gym.Wrapper):
        """Records the planner's actions, per-step success and the env state right after reset."""

        reconfigure = True

        def reset(self, **kwargs):
            if self.reconfigure:
                kwargs["options"] = {**(kwargs.get("options") or {}), "reconfigure": True}
            out = super().reset(**kwargs)
            self.initial_state = self.env.unwrapped.get_state_dict()
            self.actions, self.successes = [], []
            return out

        def step(self, action):
            out = super().step(action)
            self.actions.append(_to_np(action).astype(np.float32).reshape(-1))
            self.successes.append(_flag(out[4], keys.SUCCESS))
            return out

    return ActionRecorder


def _frame_recorder_cls():
    gym = _gym()

    class FrameRecorder(gym.Wrapper):
        """Records (obs, privileged state, action, reward, success) on every step of the target env.

        ``start(obs)`` sets the first frame's observation; each ``step`` appends the action taken at
        the current frame and its outcome, then the next observation. Raises :class:`_DemoComplete`
        ``settle_steps`` steps after the first successful one (0: at it).
        """

        task: str = ""  # canonical id: picks the fields of the privileged state
        frames: bool = True  # False: a state-only env, only actions / rewards / successes are recorded
        settle_steps: int = 0  # steps recorded after the first success

        def start(self, obs):
            self.pixels, self.proprio, self.states = [], [], []
            self.actions, self.rewards, self.successes = [], [], []
            self.first_success: int | None = None  # steps up to and including the first successful one
            self._add_obs(obs)

        def _add_obs(self, obs):
            import torch

            if not self.frames:
                return
            pixels, proprio = two_views(obs, torch)
            self.pixels.append(pixels.reshape(pixels.shape[-4:]).cpu().numpy())
            self.proprio.append(proprio.reshape(-1).cpu().numpy())
            self.states.append(read_state_np(self.env.unwrapped, self.task))

        def step(self, action):
            obs, reward, terminated, truncated, info = super().step(action)
            self.actions.append(_to_np(action).astype(np.float32).reshape(-1))
            self.rewards.append(float(_to_np(reward).reshape(-1)[0]))
            self.successes.append(_flag(info, keys.SUCCESS))
            if self.first_success is None and self.successes[-1]:
                self.first_success = len(self.successes)
            if self.first_success is not None and len(self.successes) >= self.first_success + self.settle_steps:
                raise _DemoComplete
            self._add_obs(obs)
            return obs, reward, terminated, truncated, info

    return FrameRecorder


class DemoRecorder:
    """Records motion-planning demonstrations of one task with two camera views.

    Keeps a state-only ``pd_joint_pos`` planning env and a rendering env in ``control_mode`` alive
    across episodes (``gym.make`` costs seconds); one recorder per worker process (ManiSkill's CPU
    backend allows one env of each per process comfortably).

    ``reconfigure=True`` rebuilds both scenes at every reset so that a seed's demo does not depend on
    the episodes recorded before it (see the module docstring). ``record(seed)`` never raises for a
    failed plan or conversion: the returned :class:`DemoResult` says which step failed.

    ``frames=False`` re-executes in a state-only env (nothing rendered, no episode returned): what the demonstrator
    row of an evaluation needs, since rendering does not change the physics; ``length`` is then the executed steps.
    ``settle_steps``: steps recorded after the first success (the module docstring's episode-end convention).
    """

    def __init__(
        self,
        task: str,
        resolution: int = 128,
        control_mode: str = "pd_ee_delta_pose",
        lite_wrist_camera: bool | None = None,
        reconfigure: bool = True,
        render_backend: str | None = None,
        frames: bool = True,
        settle_steps: int = 0,
    ):
        self.task = supported_task(task)
        self.frames = frames
        self.reconfigure = reconfigure
        if lite_wrist_camera is None:
            lite_wrist_camera = software_rendering()
        self.lite_wrist_camera = lite_wrist_camera
        self.render_backend = render_backend  # None: this machine's (fvla_rl.envs.maniskill.render_settings)
        self.solve = SUPPORTED_DEMO_TASKS[self.task]
        self.resolution = resolution
        self.control_mode = control_mode
        _check_mplib_numpy()
        t0 = time.perf_counter()
        # Both envs are built with the same lite_wrist_camera setting: make_gym_env swaps the robot URDF
        # class-wide and the planner reads the URDF path of the env it plans in.
        self._plan_raw = make_gym_env(
            self.task,
            control_mode="pd_joint_pos",
            obs_mode="state",
            lite_wrist_camera=lite_wrist_camera,
            max_episode_steps=_NO_LIMIT,
            render_backend=render_backend,
        )
        self._plan_env = _action_recorder_cls()(self._plan_raw)
        self._plan_env.reconfigure = reconfigure
        self._target = _frame_recorder_cls()(
            make_gym_env(
                self.task,
                resolution=resolution,
                control_mode=control_mode,
                lite_wrist_camera=lite_wrist_camera,
                obs_mode="rgb" if frames else "state",
                max_episode_steps=_NO_LIMIT,
                render_backend=render_backend,
            )
        )
        self._target.task, self._target.frames, self._target.settle_steps = self.task, frames, settle_steps
        self.make_seconds = time.perf_counter() - t0

    @property
    def action_space(self):
        return self._target.action_space

    @property
    def control_freq(self) -> float:
        """Control steps per second of the recorded episodes (ManiSkill's ``control_freq``)."""
        return float(self._target.unwrapped.control_freq)

    def close(self) -> None:
        for env in (self._plan_env, self._target):
            env.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def record(self, seed: int) -> DemoResult:
        t0 = time.perf_counter()
        result = dict(seed=int(seed), task=self.task, planner_success=False, converted_success=False)

        def done(episode=None, length=0, **kw):
            kw = {**result, **kw}
            return DemoResult(
                episode=episode,
                length=length if episode is None else int(episode.batch_size[0]),
                total_seconds=time.perf_counter() - t0,
                **kw,
            )

        if self.reconfigure:  # a reconfigure rebuilds the robot from the class-wide URDF path: pin ours
            set_wristcam_urdf(self.lite_wrist_camera)
        # ---- 1. plan (state-only env, pd_joint_pos)
        error = None
        try:
            res = self.solve(self._plan_env, seed=seed, debug=False, vis=False)
        except Exception as exc:  # the solutions raise on some unreachable configurations
            res, error = -1, f"{type(exc).__name__}: {exc}"
        result["plan_seconds"] = time.perf_counter() - t0
        actions = np.stack(self._plan_env.actions) if self._plan_env.actions else np.zeros((0, 8), np.float32)
        result["plan_length"] = len(actions)
        result["planner_success"] = (not isinstance(res, int)) and any(self._plan_env.successes)
        if not result["planner_success"]:
            return done(error=error)
        initial_state = self._plan_env.initial_state

        # ---- 2. re-execute in the target control mode, recording both views at every step
        target = self._target
        fresh = dict(options=dict(reconfigure=True)) if self.reconfigure else {}
        obs, _ = target.reset(seed=seed, **fresh)
        target.unwrapped.set_state_dict(initial_state)
        target.start(target.unwrapped.get_obs())
        try:
            if self.control_mode == "pd_joint_pos":
                for a in actions:
                    target.step(a)
            else:
                from mani_skill.trajectory.utils.actions.conversion import from_pd_joint_pos

                self._plan_raw.reset(seed=seed, **fresh)
                self._plan_raw.unwrapped.set_state_dict(initial_state)
                from_pd_joint_pos(self.control_mode, actions, self._plan_raw, target)
            if target.first_success is not None:  # the plan ended while settling: hold until settle_steps are done
                hold = hold_action(self.control_mode, target.actions[-1])
                while True:
                    target.step(hold)
        except _DemoComplete:
            result["converted_success"] = True
        if not result["converted_success"]:
            return done()
        if not self.frames:
            return done(length=len(target.actions))
        return done(episode=self._episode(target))

    def _episode(self, rec):
        import torch
        from tensordict import TensorDict

        n = len(rec.actions)
        last = torch.zeros(n, 1, dtype=torch.bool)
        last[-1] = True
        return TensorDict(
            {
                keys.PIXELS: torch.from_numpy(np.stack(rec.pixels)),
                keys.PROPRIO: torch.from_numpy(np.stack(rec.proprio).astype(np.float32)),
                keys.PRIVILEGED_STATE: torch.from_numpy(np.stack(rec.states).astype(np.float32)),
                keys.ACTION: torch.from_numpy(np.stack(rec.actions).astype(np.float32)),
                keys.STEP: torch.arange(n, dtype=torch.int64),
                keys.NEXT: {
                    keys.DONE: last.clone(),
                    keys.TERMINATED: last.clone(),
                    keys.TRUNCATED: torch.zeros(n, 1, dtype=torch.bool),
                    keys.SUCCESS: torch.tensor(rec.successes, dtype=torch.bool).reshape(n, 1),
                    keys.REWARD: torch.tensor(rec.rewards, dtype=torch.float32).reshape(n, 1),
                },
            },
            batch_size=[n],
        )


__all__ = [
    "DemoRecorder",
    "DemoResult",
    "SUPPORTED_DEMO_TASKS",
    "demo_refusal",
    "first_success",
    "supported_task",
    "solution_for",
    "PROPRIO_DIM",
]
