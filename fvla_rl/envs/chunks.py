"""A ManiSkill task where one step is one action chunk: the macro-step env of RL fine-tuning (docs/stages/rl.md).

    make_chunk_env(task, execute_steps=k, gamma)
      = make_env(task)                              one env step per action
        -> StepCounter                              step_count: env steps since the reset
        -> SuccessBonus(bonus)                      + bonus on the env step that succeeds (when bonus > 0)
      -> RewardSum                                episode_reward: the undiscounted return so far (logging)
        -> ChunkDiscount(gamma, k)                  reward of the i-th step inside a chunk times gamma^i
        -> HoldEnded                                a batched env's sub-envs that ended inside the chunk keep
                                                    their last outputs until the chunk is over
        -> MultiAction.from_vla(reward_aggregation="sum")
                                                    runs the k actions of ("vla_action", "chunk") [k, A]
                                                    as one step; stops early when the episode ends

So one outer step's ``("next", "reward")`` is the discounted chunk return R_t = sum_{i<n} gamma^i r_{t,i}, and
the env steps it ran are ``n = ("next", "step_count") - step_count`` (:func:`executed_steps`): ``k``, or fewer
when the episode terminated or hit its time limit inside the chunk. :func:`fvla_rl.objectives.macro.macro_gae`
takes R_t and n (the bootstrap uses gamma^n).

Why the inner index is ``step_count mod k``: the policy acts at the reset (step 0) and then every k steps, and
only a done ends a chunk early, which resets the count; so the i-th step of every chunk has ``step_count = i``
mod k. :func:`executed_steps` checks the consequence (every chunk that did not end the episode ran k steps).

Batched envs (ManiSkill's GPU env, ``num_envs > 1``): when some sub-envs end inside a chunk, MultiAction marks
them inactive (``"_step"``) and, the env being batch-locked, trusts it to skip them; ManiSkill cannot (every scene
steps together), so ``HoldEnded`` gives the ended ones their previous outputs back: the step count, the return,
the done flags and the observation stay at the episode's end, the reward is 0. Without it an ended sub-env would
count the chunk's remaining steps as executed, and its done flags would be recomputed from the scene it kept
stepping (ManiSkill's success is a state test: it can turn false again), losing the episode end. The collector
then resets only those sub-envs (``maniskill._ManiSkillGPUWrapper._reset``).
"""

from __future__ import annotations

import torch

from fvla_rl import keys
from fvla_rl.envs.maniskill import make_env

REWARD_MODES = ("sparse", "normalized_dense", "dense")


def _chunk_discount_cls():
    from torchrl.envs.transforms import Transform

    class ChunkDiscount(Transform):
        """Multiplies the reward of a chunk's i-th env step by gamma^i (i = (step_count - 1) mod k after the step)."""

        def __init__(self, gamma: float, execute_steps: int):
            super().__init__(in_keys=[keys.REWARD, keys.STEP_COUNT], out_keys=[keys.REWARD])
            self.gamma, self.execute_steps = float(gamma), int(execute_steps)

        def _step(self, tensordict, next_tensordict):
            index = (next_tensordict.get(keys.STEP_COUNT) - 1) % self.execute_steps
            reward = next_tensordict.get(keys.REWARD)
            next_tensordict.set(keys.REWARD, reward * self.gamma ** index.to(reward.dtype).reshape(reward.shape))
            return next_tensordict

        def _reset(self, tensordict, tensordict_reset):
            return tensordict_reset

    return ChunkDiscount


def _success_bonus_cls():
    from torchrl.envs.transforms import Transform

    class SuccessBonus(Transform):
        """Adds ``bonus`` to the reward of an env step whose ``("next", "success")`` is set.

        Why: with ManiSkill's terminate-on-success, a shaped reward below 1 per step pays a policy for lingering
        near the goal (about 0.5 a step just outside it, for every step left) more than for succeeding (one step of
        1, then nothing). A bonus of ``1 / (1 - gamma)``, the discounted value of the best reward forever
        (:func:`success_bonus`), makes succeeding now worth more than any way of not succeeding."""

        def __init__(self, bonus: float):
            super().__init__(in_keys=[keys.REWARD, keys.SUCCESS], out_keys=[keys.REWARD])
            self.bonus = float(bonus)

        def _step(self, tensordict, next_tensordict):
            reward = next_tensordict.get(keys.REWARD)
            success = next_tensordict.get(keys.SUCCESS).to(reward.dtype).reshape(reward.shape)
            next_tensordict.set(keys.REWARD, reward + self.bonus * success)
            return next_tensordict

        def _reset(self, tensordict, tensordict_reset):
            return tensordict_reset

    return SuccessBonus


def _hold_ended_cls():
    from torchrl.envs.transforms import Transform

    class HoldEnded(Transform):
        """Sub-envs that MultiAction marked inactive (``"_step"`` False: their episode ended earlier in the chunk)
        keep the previous step's outputs, and their reward is 0 (module docstring: the batched env steps them anyway).
        A no-op for an unbatched env, where a done ends the chunk before another step."""

        def __init__(self):
            super().__init__(in_keys=[], out_keys=[])

        def _step(self, tensordict, next_tensordict):
            active = tensordict.get("_step", None)
            if active is None or active.all():
                return next_tensordict
            ended = ~active.reshape(next_tensordict.batch_size)
            rewards = set(self.parent.reward_keys)  # always inside the env's chain (add_chunk_transforms)
            for key in list(next_tensordict.keys(True, True)):
                new = next_tensordict.get(key)
                if not isinstance(new, torch.Tensor):
                    continue
                old = torch.zeros_like(new) if key in rewards else tensordict.get(key, None)
                if old is None or old.shape != new.shape:
                    continue
                mask = ended.reshape(ended.shape + (1,) * (new.ndim - ended.ndim))
                next_tensordict.set(key, torch.where(mask, old, new))
            return next_tensordict

        def _reset(self, tensordict, tensordict_reset):
            return tensordict_reset

    return HoldEnded


def success_bonus(gamma: float) -> float:
    """The success bonus that ends lingering's advantage: ``1 / (1 - gamma)``, the discounted value of a reward of 1
    (the shaped reward's best) at every step forever (``SuccessBonus``); 100 at gamma 0.99."""
    if not 0.0 < gamma < 1.0:
        raise ValueError(f"the automatic success bonus 1 / (1 - gamma) needs gamma in (0, 1), got {gamma}")
    return 1.0 / (1.0 - gamma)


def make_chunk_env(
    task: str,
    *,
    execute_steps: int,
    gamma: float,
    reward_mode: str = "normalized_dense",
    bonus: float = 0.0,
    resolution: int = 64,
    control_mode: str = "pd_ee_delta_pose",
    lite_wrist_camera: bool | None = None,
    max_episode_steps: int | None = None,
    seed: int | None = None,
    num_envs: int = 1,
    device: str | None = None,
    render_backend: str | None = None,
):
    """The macro-step TorchRL env of ``task`` (module docstring); ``.task`` and ``.max_episode_steps`` as make_env's.

    ``seed``: reset once with it, which seeds ManiSkill's own episode RNG, so the scenes of the resets that follow
    (the collector's) are a fixed sequence per seed. ``num_envs > 1``: ManiSkill's batched GPU env (CUDA only).
    ``lite_wrist_camera`` / ``render_backend``: as make_env's (RL passes its store's render settings).
    ``bonus``: added to the reward of the env step that succeeds (``SuccessBonus``; 0: none)."""
    if reward_mode not in REWARD_MODES:
        raise ValueError(
            f"reward_mode must be one of {REWARD_MODES} (sparse: 1 on success; normalized_dense: "
            f"ManiSkill's shaped reward in [0, 1] per step), got {reward_mode!r}"
        )
    if execute_steps < 1:
        raise ValueError(f"execute_steps must be >= 1, got {execute_steps}")
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma must be in (0, 1], got {gamma}")
    if bonus < 0:
        raise ValueError(f"the success bonus must be >= 0, got {bonus}")
    env = make_env(
        task,
        resolution=resolution,
        control_mode=control_mode,
        lite_wrist_camera=lite_wrist_camera,
        max_episode_steps=max_episode_steps,
        reward_mode=reward_mode,
        num_envs=num_envs,
        device=device,
        render_backend=render_backend,
    )
    task_name, limit = env.task, env.max_episode_steps
    add_chunk_transforms(env, execute_steps=execute_steps, gamma=gamma, bonus=bonus)
    env.task, env.max_episode_steps, env.execute_steps = task_name, limit, execute_steps
    if seed is not None:  # the seed must reach ManiSkill's reset (env.set_seed does not place the objects)
        env.reset(seed=seed)
    return env


def add_chunk_transforms(env, *, execute_steps: int, gamma: float, bonus: float = 0.0):
    """Appends the macro-step chain of the module docstring to a TransformedEnv of single env steps (in place)."""
    from torchrl.envs.transforms import MultiAction, RewardSum, StepCounter

    env.append_transform(StepCounter(step_count_key=keys.STEP_COUNT))
    if bonus > 0:
        env.append_transform(_success_bonus_cls()(bonus))
    env.append_transform(RewardSum(in_keys=[keys.REWARD], out_keys=[keys.EPISODE_REWARD]))
    env.append_transform(_chunk_discount_cls()(gamma, execute_steps))
    env.append_transform(_hold_ended_cls()())
    env.append_transform(MultiAction.from_vla(reward_aggregation="sum"))
    return env


def executed_steps(batch, execute_steps: int) -> torch.Tensor:
    """Env steps each macro-step ran, ``[...]`` int64, from a batch of macro-steps (``[..., T]``).

    Raises if a macro-step that did not end its episode ran other than ``execute_steps`` steps: the chunk
    discount's ``step_count mod k`` indexing (module docstring) would then be wrong."""
    n = (batch.get((keys.NEXT, keys.STEP_COUNT)) - batch.get(keys.STEP_COUNT)).squeeze(-1)
    done = batch.get((keys.NEXT, keys.DONE)).squeeze(-1)
    bad = (~done & (n != execute_steps)) | (n < 1) | (n > execute_steps)
    if bad.any():
        raise RuntimeError(
            f"macro-steps ran {n[bad].unique().tolist()} env steps, expected {execute_steps} "
            "(fewer only when the episode ended): was the env built by make_chunk_env with this execute_steps?"
        )
    return n
