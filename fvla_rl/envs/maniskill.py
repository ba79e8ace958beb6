"""ManiSkill3 tasks as TorchRL environments with two camera views and a language instruction.

Each step yields the per-step layout of :mod:`fvla_rl.keys`: ``pixels`` ``[V=2, 3, R, R]`` uint8
(third-person ``base_camera`` then wrist ``hand_camera``, robot ``panda_wristcam``), ``proprio``
``[21]`` (qpos, qvel, then the goal position ManiSkill hides from the cameras: :data:`PROPRIO_DIM`),
``privileged_state`` ``[28]`` (TCP, object and goal poses read from the scene, :mod:`fvla_rl.envs.privileged`),
``("next", "success")`` and the task's ``instruction`` (NonTensorData).

Paths:

- CPU (``num_envs == 1``): ManiSkill's ``CPUGymWrapper`` under a TorchRL ``GymWrapper`` whose
  batch size is empty. ManiSkill's CPU backend allows one env per process, so parallelism comes from
  processes (Ray actors, see :mod:`fvla_rl.collectors`).
- GPU (``num_envs > 1``): GPU physics and rendering in one batched ManiSkill env, batch size
  ``[num_envs]``. A reset with TorchRL's ``_reset`` mask resets only the masked sub-envs (ManiSkill's
  ``reset(options={"env_idx": ...})``), so a collector crosses episode ends that fall at different steps.
  Needs CUDA: here the wrapper is tested over a batched stand-in env with ManiSkill's reset contract
  (``tests/envs/test_chunks.py``), the real env by the gpu-marked test.

"Lite wrist camera": the wrist camera's RealSense visual mesh has ~425k triangles that the software
rasterizer draws every frame. With ``lite_wrist_camera=True`` the robot URDF is swapped for a copy
whose camera-link visual is its collision box (the uid stays ``panda_wristcam`` because ManiSkill's
scene builders pick initial joint positions by uid). Hand-camera images are unchanged (the camera
sits inside the mesh and never sees it); the base camera sees a box instead of the camera body.
It is on by default when rendering in software (no CUDA).

Render settings: ``render_backend`` is SAPIEN's renderer, ``"sapien_cpu"`` (lavapipe on the CPU) or
``"sapien_cuda"`` (a CUDA GPU); by default the GPU where CUDA exists, else the CPU. The two give other
pixels for one scene, and so does the lite wrist camera, so a store records the settings it was rendered
with (:func:`render_settings`, ``StoreMeta.render``) and evaluation builds its envs the same way. A
``sapien_cuda`` request without CUDA is an error here: ManiSkill would fall back to the CPU with a warning
and the pixels would silently differ from what was asked for.

Tasks that need asset downloads fail at construction with :class:`AssetMissingError` naming the
asset and the command that downloads it; nothing is prompted and no folder is created.
"""

from __future__ import annotations

import functools
import os
import re
from pathlib import Path

import numpy as np

from fvla_rl import keys
from fvla_rl.envs import privileged

# proprio: panda qpos (9), qvel (9), then the task's goal position (3) where ManiSkill hides the goal from the cameras
# and hands it to visual policies in obs["extra"]["goal_pos"] (PickCube's green goal is hidden from every sensor
# camera; ManiSkill's own RGB baselines read it this way), zeros where the task gives none in its visual obs modes
# (PushCube's target is drawn in the scene). A store collected before the goal was appended holds the first 18 and its
# policies read those (fvla_rl.models.policy.read_observation).
PROPRIO_FIELDS = {
    "qpos": [0, 9],
    "qvel": [9, 18],
    "goal_pos": [18, 21],
}  # recorded in the store (StoreMeta.proprio_fields)
PROPRIO_DIM = PROPRIO_FIELDS["goal_pos"][1]
GOAL_DIM = PROPRIO_DIM - PROPRIO_FIELDS["goal_pos"][0]
GOAL_FIELDS = ("goal_pos",)  # what the task asks for, not the robot's state: proprio_dropout keeps them

# One instruction per task, phrased like the task's success condition (ManiSkill ships none).
TASK_INSTRUCTIONS: dict[str, str] = {
    "PickCube-v1": "pick up the red cube and move it to the green goal",
    "PushCube-v1": "push the cube to the red and white target",
    "PullCube-v1": "pull the cube back to the red and white target",
    "PullCubeTool-v1": "use the L-shaped tool to pull the cube closer",
    "StackCube-v1": "stack the red cube on top of the green cube",
    "LiftPegUpright-v1": "lift the peg and stand it upright",
    "PlugCharger-v1": "plug the charger into the wall receptacle",
    "PegInsertionSide-v1": "insert the peg into the hole in the box from the side",
    "PokeCube-v1": "use the peg to poke the cube to the goal",
    "PlaceSphere-v1": "place the sphere into the shallow bin",
    "RollBall-v1": "roll the ball to the goal region",
    "PushT-v1": "push the T-shaped block onto the T-shaped target",
    "StackPyramid-v1": "stack the three cubes into a pyramid",
}


# Episode limits for policies trained on motion-planning demos. ManiSkill's registered limits (50 for PushCube and
# PickCube) are tuned for RL and are shorter than its own planner's demos converted to pd_ee_delta_pose (PushCube
# 52-64 steps, PickCube up to ~85); ManiSkill's BC and diffusion-policy baselines evaluate such policies at 100
# (examples/baselines/*/examples.sh). Tasks not listed get twice their registered limit (docs/stages/evaluate.md).
IMITATION_LIMITS: dict[str, int] = {"PushCube-v1": 100, "PickCube-v1": 100}


class UnknownTaskError(ValueError):
    pass


class AssetMissingError(RuntimeError):
    pass


def canonical_task(task: str) -> str:
    """'PickCube' -> 'PickCube-v1'; raises :class:`UnknownTaskError` listing the known tasks.

    Tasks of the instruction table are known without importing ManiSkill; any other task registered
    in ManiSkill is accepted too (its instruction is derived from its name).
    """
    name = task if re.search(r"-v\d+$", task) else f"{task}-v1"
    if name in TASK_INSTRUCTIONS:
        return name
    import mani_skill.envs  # noqa: F401
    from mani_skill.utils.registration import REGISTERED_ENVS

    if name in REGISTERED_ENVS:
        return name
    raise UnknownTaskError(
        f"unknown task {task!r}: neither fvla_rl's instruction table nor ManiSkill {mani_skill_version()} "
        f"has it. Tasks with instructions: {sorted(TASK_INSTRUCTIONS)}. To add one, put its ManiSkill id "
        "and an instruction in fvla_rl.envs.maniskill.TASK_INSTRUCTIONS."
    )


def instruction_for(task: str) -> str:
    """The task's language instruction (from the table, else from its name: 'PickSingleYCB' -> 'pick single ycb')."""
    name = canonical_task(task)
    if name in TASK_INSTRUCTIONS:
        return TASK_INSTRUCTIONS[name]
    words = re.findall(r"[A-Z]+(?![a-z])|[A-Z]?[a-z]+|\d+", name.split("-")[0])
    return " ".join(w.lower() for w in words)


def registered_limit(task: str) -> int:
    """The task's limit in ManiSkill's env registry (after ``gym.make`` the time-limit wrapper's
    ``spec.max_episode_steps`` is unset, so the registry is the one source of it)."""
    import mani_skill.envs  # noqa: F401
    from mani_skill.utils.registration import REGISTERED_ENVS

    name = canonical_task(task)
    limit = REGISTERED_ENVS[name].max_episode_steps
    if not limit:
        raise ValueError(f"ManiSkill registers no max_episode_steps for {name}: pass max_steps=... explicitly")
    return int(limit)


def imitation_limit(task: str) -> int:
    """The default episode limit of a policy imitating motion-planning demos (:data:`IMITATION_LIMITS`, else
    twice the registered limit): what evaluate, align's ``eval_every`` and rl use when ``max_steps`` is null."""
    name = canonical_task(task)
    return IMITATION_LIMITS.get(name) or 2 * registered_limit(name)


def check_assets(task: str) -> None:
    """Raise :class:`AssetMissingError` if ``task`` needs assets that are not on disk.

    Uses ManiSkill's own registry (``asset_download_ids``) so that ``gym.make`` never reaches its
    interactive download prompt nor leaves an empty folder behind.
    """
    import mani_skill.envs  # noqa: F401  (registers the tasks)
    from mani_skill.utils import assets
    from mani_skill.utils.registration import REGISTERED_ENVS

    spec = REGISTERED_ENVS.get(task)
    if spec is None:
        raise UnknownTaskError(f"ManiSkill {mani_skill_version()} has no task {task!r}.")
    missing = []
    for asset_id in spec.asset_download_ids or []:
        ids = (
            assets.expand_data_group_into_individual_data_source_ids(asset_id)
            if asset_id in assets.DATA_GROUPS
            else [asset_id]
        )
        for source_id in ids:
            src = assets.DATA_SOURCES[source_id]
            path = Path(src.output_dir) / src.target_path
            if not path.exists() or (path.is_dir() and not any(path.iterdir())):
                missing.append((asset_id, source_id, path))
    if missing:
        groups = sorted({m[0] for m in missing})
        lines = "\n".join(f"  - {s} (expected at {p})" for _, s, p in missing[:5])
        empty = [p for _, _, p in missing if p.is_dir()]
        hint = f"\nRemove the empty folder(s) left by a failed download: {empty[:3]}" if empty else ""
        raise AssetMissingError(
            f"task {task} needs asset(s) that are not downloaded:\n{lines}\n"
            f"Download on a machine with network access with "
            f"`python -m mani_skill.utils.download_asset {' '.join(groups)}` "
            f"(or copy ~/.maniskill/data from one), then retry.{hint}"
        )


def mani_skill_version() -> str:
    import mani_skill

    return getattr(mani_skill, "__version__", "?")


def software_rendering() -> bool:
    """True when there is no CUDA device, so SAPIEN renders with lavapipe on the CPU."""
    import torch

    return not torch.cuda.is_available()


RENDER_BACKENDS = ("sapien_cpu", "sapien_cuda")  # SAPIEN's renderer on the CPU (lavapipe) / on a CUDA GPU


def default_render_backend() -> str:
    """This machine's renderer: the GPU where CUDA exists, else lavapipe on the CPU."""
    return "sapien_cpu" if software_rendering() else "sapien_cuda"


def render_settings(lite_wrist_camera: bool | None = None, render_backend: str | None = None) -> dict:
    """What an env built with these arguments renders with, ``None`` resolved on this machine:
    ``{"lite_wrist_camera": bool, "render_backend": "sapien_cpu" | "sapien_cuda"}`` (what a store records).

    ``sapien_cpu`` can be asked for anywhere; ``sapien_cuda`` needs CUDA (a ``ValueError`` that says so)."""
    backend = render_backend or default_render_backend()
    if backend not in RENDER_BACKENDS:
        raise ValueError(
            f"render_backend={backend!r}: expected one of {RENDER_BACKENDS} (SAPIEN on the CPU / on a GPU)."
        )
    if backend == "sapien_cuda" and software_rendering():
        raise ValueError(
            "render_backend=sapien_cuda renders on a CUDA GPU and this machine has none: use "
            "render_backend=sapien_cpu, or run on a machine with CUDA."
        )
    lite = software_rendering() if lite_wrist_camera is None else bool(lite_wrist_camera)
    return {"lite_wrist_camera": lite, "render_backend": backend}


def lite_wristcam_urdf() -> Path:
    """Write (once) a copy of the panda_wristcam URDF whose camera visual is its collision box."""
    stock = _stock_urdf()
    out_dir = Path(os.environ.get("FVLA_CACHE", Path.home() / ".cache" / "fvla_rl")) / "lite_wristcam"
    out = out_dir / "panda_v3_lite.urdf"
    if out.exists():
        return out
    out_dir.mkdir(parents=True, exist_ok=True)
    text = stock.read_text()
    link = re.search(r'<link name="camera_link">.*?</link>', text, flags=re.S)
    if link is None:
        raise RuntimeError(f"{stock} has no camera_link: cannot build the lite wrist camera URDF")
    body = link.group(0)
    collision = re.search(r"<collision>(.*?)</collision>", body, flags=re.S).group(1)
    lite = re.sub(r"<visual>.*?</visual>", f"<visual>{collision}</visual>", body, flags=re.S)
    # mesh paths are relative to the URDF: link the sibling asset folders and the SRDF.
    for item in stock.parent.iterdir():
        target = out_dir / (item.name.replace("panda_v3.", "panda_v3_lite.") if item.suffix == ".srdf" else item.name)
        if item.is_dir() or item.name == "panda_v3.srdf":
            if not target.exists():
                target.symlink_to(item)
    tmp = out.with_suffix(".tmp")
    tmp.write_text(text.replace(body, lite))
    tmp.replace(out)
    return out


def _stock_urdf() -> Path:
    """The URDF that ManiSkill's ``PandaWristCam`` ships with (its class default)."""
    from mani_skill import PACKAGE_ASSET_DIR

    return Path(PACKAGE_ASSET_DIR) / "robots" / "panda" / "panda_v3.urdf"


def set_wristcam_urdf(lite: bool) -> None:
    from mani_skill.agents.robots.panda.panda_wristcam import PandaWristCam

    PandaWristCam.urdf_path = str(lite_wristcam_urdf() if lite else _stock_urdf())


_KNOWN_HARMLESS = ("panda_wristcam is not in the task's list of supported robots",)


def _drop_known_harmless(record) -> bool:
    return not any(m in record.getMessage() for m in _KNOWN_HARMLESS)


@functools.lru_cache(maxsize=None)
def _say_what_is_used(backend: str) -> None:
    """Once per process (and renderer), in our words, instead of ManiSkill's warnings about the same choices."""
    import logging

    from mani_skill.utils.logging_utils import logger as ms_logger

    ms_logger.addFilter(_drop_known_harmless)
    logging.getLogger(__name__).info(
        "ManiSkill: robot panda_wristcam (Panda with a wrist camera) on every task, also where a task does "
        "not list it; rendering %s",
        "in software (sapien_cpu: lavapipe on the CPU)" if backend == "sapien_cpu" else "on the GPU (sapien_cuda)",
    )


def make_gym_env(
    task: str,
    *,
    resolution: int = 128,
    control_mode: str = "pd_ee_delta_pose",
    lite_wrist_camera: bool | None = None,
    num_envs: int = 1,
    obs_mode: str = "rgb",
    max_episode_steps: int | None = None,
    sim_backend: str | None = None,
    reward_mode: str | None = None,
    render_backend: str | None = None,
):
    """Build the raw ManiSkill gym env (batched torch outputs, ManiSkill's own obs dict).

    ``obs_mode="state"`` skips cameras (used by the motion planner, which needs no pixels).
    ``lite_wrist_camera`` / ``render_backend``: :func:`render_settings` (None: this machine's default).
    """
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401

    task = canonical_task(task)
    check_assets(task)
    render = render_settings(lite_wrist_camera, render_backend)
    set_wristcam_urdf(render["lite_wrist_camera"])
    if sim_backend is None:
        sim_backend = "cpu" if num_envs == 1 else "gpu"
    _say_what_is_used(render["render_backend"])
    kwargs = dict(
        obs_mode=obs_mode,
        robot_uids="panda_wristcam",
        control_mode=control_mode,
        num_envs=num_envs,
        sim_backend=sim_backend,
        render_mode="rgb_array",
        # always named: without CUDA ManiSkill's default ("gpu") falls back to the CPU with a warning, and on a GPU
        # machine a store rendered on the CPU is reproduced by asking for sapien_cpu
        render_backend=render["render_backend"],
    )
    if obs_mode != "state":
        kwargs["sensor_configs"] = dict(width=resolution, height=resolution)
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = max_episode_steps
    if reward_mode is not None:  # ManiSkill's default is its first supported mode, normalized_dense for the tasks here
        kwargs["reward_mode"] = reward_mode
    env = gym.make(task, **kwargs)
    used = env.unwrapped.backend.render_backend
    if used != render["render_backend"]:  # a store records what was asked for: it must be what renders
        env.close()
        raise RuntimeError(f"ManiSkill renders {task} with {used} although {render['render_backend']} was asked for")
    return env


def two_views(obs: dict, xp) -> tuple:
    """ManiSkill obs dict -> (pixels [..., V, 3, R, R] uint8, proprio [..., PROPRIO_DIM] float32: qpos, qvel, goal)."""
    views = [obs["sensor_data"][cam]["rgb"] for cam in keys.VIEWS]
    stack = xp.stack(views, axis=-4) if xp is np else xp.stack(views, dim=-4)
    pixels = stack.swapaxes(-1, -3).swapaxes(-1, -2) if xp is np else stack.permute(*range(stack.ndim - 3), -1, -3, -2)
    qpos, qvel = obs["agent"]["qpos"], obs["agent"]["qvel"]
    goal = (obs.get("extra") or {}).get("goal_pos")
    if xp is np:
        goal = np.zeros(qpos.shape[:-1] + (GOAL_DIM,), np.float32) if goal is None else goal
        return pixels, np.concatenate([qpos, qvel, goal], -1).astype(np.float32)
    goal = xp.zeros(qpos.shape[:-1] + (GOAL_DIM,), device=qpos.device) if goal is None else goal
    return pixels, xp.cat([qpos.float(), qvel.float(), goal.float()], -1)


def _obs_wrapper_cls():
    import gymnasium as gym

    class TwoViewObservation(gym.ObservationWrapper):
        """ManiSkill's nested obs -> {pixels, proprio, privileged_state}; numpy (CPU) or torch (GPU)."""

        def __init__(self, env, resolution: int, batched: bool, task: str):
            super().__init__(env)
            lead = (env.unwrapped.num_envs,) if batched else ()
            self.observation_space = gym.spaces.Dict(
                {
                    keys.PIXELS: gym.spaces.Box(0, 255, lead + (len(keys.VIEWS), 3, resolution, resolution), np.uint8),
                    keys.PROPRIO: gym.spaces.Box(-np.inf, np.inf, lead + (PROPRIO_DIM,), np.float32),
                    keys.PRIVILEGED_STATE: gym.spaces.Box(-np.inf, np.inf, lead + (privileged.STATE_DIM,), np.float32),
                }
            )
            self._np, self.task = not batched, task

        def observation(self, obs):
            # the scene holds the state of the frame being observed (obs comes right after reset/step)
            if self._np:
                pixels, proprio = two_views(obs, np)
                return {
                    keys.PIXELS: np.ascontiguousarray(pixels),
                    keys.PROPRIO: proprio,
                    keys.PRIVILEGED_STATE: privileged.read_state_np(self.env.unwrapped, self.task),
                }
            import torch

            pixels, proprio = two_views(obs, torch)
            return {
                keys.PIXELS: pixels.contiguous(),
                keys.PROPRIO: proprio,
                keys.PRIVILEGED_STATE: privileged.read_state(self.env.unwrapped, self.task),
            }

    return TwoViewObservation


def make_env(
    task: str = "PickCube",
    *,
    resolution: int = 128,
    control_mode: str = "pd_ee_delta_pose",
    lite_wrist_camera: bool | None = None,
    num_envs: int = 1,
    max_episode_steps: int | None = None,
    device: str | None = None,
    reward_mode: str | None = None,
    render_backend: str | None = None,
):
    """The TorchRL env of a ManiSkill task (see the module docstring for the layout)."""
    from torchrl.envs import TransformedEnv

    cpu_cls, gpu_cls, instr_cls = _wrapper_classes()
    raw = make_gym_env(
        task,
        resolution=resolution,
        control_mode=control_mode,
        lite_wrist_camera=lite_wrist_camera,
        num_envs=num_envs,
        max_episode_steps=max_episode_steps,
        reward_mode=reward_mode,
        render_backend=render_backend,
    )
    if num_envs == 1:
        from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

        env = _obs_wrapper_cls()(CPUGymWrapper(raw), resolution, batched=False, task=canonical_task(task))
        wrapped = cpu_cls(env, device=device or "cpu")
    else:  # GPU physics + rendering: the ManiSkill env itself is batched (torch tensors on the sim
        # device), so it stays a gym.Env under the observation wrapper; partial resets: the wrapper's _reset
        env = _obs_wrapper_cls()(raw, resolution, batched=True, task=canonical_task(task))
        wrapped = gpu_cls(env, device=device or "cuda", num_envs=num_envs)
    wrapped.set_info_dict_reader(_success_reader(wrapped))
    task_name = canonical_task(task)
    out = TransformedEnv(wrapped, instr_cls(instruction_for(task_name)))
    out.task = task_name
    # the limit this env stops at: the one passed to gym.make, else the registry's (the wrapper's spec has none)
    out.max_episode_steps = int(max_episode_steps or registered_limit(task_name))
    return out


def _success_reader(env):
    """Info reader for ManiSkill's ``success`` flag (a Python bool on reset, an array on step)."""
    import torch
    from torchrl.data import Binary, Composite
    from torchrl.envs.gym_like import BaseInfoDictReader

    shape = env.batch_size

    class SuccessReader(BaseInfoDictReader):
        def __call__(self, info_dict, tensordict):
            val = info_dict.get(keys.SUCCESS, False)
            flag = torch.as_tensor(np.asarray(val) if not isinstance(val, torch.Tensor) else val)
            tensordict.set(keys.SUCCESS, flag.to(torch.bool).reshape(*shape, 1))
            return tensordict

        @property
        def info_spec(self):
            return Composite({keys.SUCCESS: Binary(n=1, shape=shape + (1,), dtype=torch.bool)}, shape=shape)

    return SuccessReader()


@functools.cache
def _wrapper_classes():
    from torchrl.envs import GymWrapper
    from torchrl.envs.transforms import Transform
    import torch

    class _ManiSkillCPUWrapper(GymWrapper):
        """GymWrapper over CPUGymWrapper: unbatched spaces, so the batch size is empty.

        TorchRL reads ``num_envs == 1`` from the ManiSkill env and would otherwise build ``[1]``
        specs around unbatched arrays (the batch-size errors recorded in docs/stack.md).
        """

        def _get_batch_size(self, env):
            return torch.Size([])

    class _ManiSkillGPUWrapper(GymWrapper):
        """GymWrapper over ManiSkill's batched env (not a gymnasium VectorEnv, so TorchRL sees one env).

        A ``_reset`` mask that names only some sub-envs (a collector after some episodes ended) becomes ManiSkill's
        partial reset, ``reset(options={"env_idx": idx})``, which re-initialises those scenes and returns every
        sub-env's observation; TorchRL keeps the others' entries (``_update_during_reset`` applies the mask).
        TorchRL's own GymLikeEnv raises "Partial resets are not handled at this level" instead.
        """

        def __init__(self, env, num_envs: int, **kwargs):
            self._num = num_envs
            super().__init__(env, **kwargs)

        def _get_batch_size(self, env):
            return torch.Size([self._num])

        def _reset(self, tensordict=None, **kwargs):
            mask = None if tensordict is None else tensordict.get("_reset", None)
            if mask is not None and not mask.all():
                device = getattr(self._env.unwrapped, "device", None)
                options = dict(kwargs.pop("options", None) or {})
                options["env_idx"] = mask.reshape(self._num).nonzero().squeeze(-1).to(device or "cpu")
                kwargs["options"] = options
                tensordict = tensordict.exclude("_reset")
            return super()._reset(tensordict, **kwargs)

        def read_reward(self, reward):
            # ManiSkill's [N] -> the spec's [N, 1]: EnvBase.step reshapes it, but a TransformedEnv's transforms see
            # the base env's raw _step output (MultiAction's last step of a chunk), where RewardSum would broadcast
            # [N] against the return's [N, 1] into [N, N]
            return super().read_reward(reward).reshape(self.reward_spec.shape)

    class InstructionTransform(Transform):
        """Writes the task's language instruction (NonTensorData) into every reset and step."""

        def __init__(self, instruction: str):
            super().__init__(in_keys=[], out_keys=[keys.INSTRUCTION])
            self.instruction = instruction

        def _call(self, next_td):
            next_td.set_non_tensor(keys.INSTRUCTION, self.instruction)
            return next_td

        def _reset(self, td, td_reset):
            td_reset.set_non_tensor(keys.INSTRUCTION, self.instruction)
            return td_reset

        def transform_observation_spec(self, observation_spec):
            from torchrl.data import NonTensor

            observation_spec[keys.INSTRUCTION] = NonTensor(shape=observation_spec.shape, example_data=self.instruction)
            return observation_spec

    return _ManiSkillCPUWrapper, _ManiSkillGPUWrapper, InstructionTransform
