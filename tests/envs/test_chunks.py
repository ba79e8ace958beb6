"""The macro-step env of RL (fvla_rl.envs.chunks) against the same actions stepped one by one on real ManiSkill."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from fvla_rl import keys


def test_unknown_reward_mode_and_bad_chunk_settings_are_refused_before_building_an_env():
    from fvla_rl.envs.chunks import make_chunk_env

    with pytest.raises(ValueError, match="reward_mode must be one of"):
        make_chunk_env("PushCube", execute_steps=4, gamma=0.9, reward_mode="shaped")
    with pytest.raises(ValueError, match="execute_steps must be >= 1"):
        make_chunk_env("PushCube", execute_steps=0, gamma=0.9)
    with pytest.raises(ValueError, match="gamma must be in"):
        make_chunk_env("PushCube", execute_steps=4, gamma=1.5)


def test_the_success_bonus_is_added_on_the_succeeding_step_only_and_its_auto_value_outweighs_lingering():
    from fvla_rl.envs.chunks import _success_bonus_cls, make_chunk_env, success_bonus

    bonus = _success_bonus_cls()(10.0)
    nxt = TensorDict({keys.REWARD: torch.tensor([[0.5], [0.9]]), keys.SUCCESS: torch.tensor([[False], [True]])}, [2])
    out = bonus._step(TensorDict({}, [2]), nxt)
    torch.testing.assert_close(out[keys.REWARD], torch.tensor([[0.5], [10.9]]))
    gamma = 0.99
    assert success_bonus(gamma) == pytest.approx(100.0)
    # lingering at the best shaped reward below 1 forever is worth less than succeeding now with the bonus
    assert 0.99 / (1 - gamma) < 1.0 + success_bonus(gamma)
    with pytest.raises(ValueError, match="success bonus must be >= 0"):
        make_chunk_env("PushCube", execute_steps=4, gamma=0.9, bonus=-1.0)
    with pytest.raises(ValueError, match="gamma in"):
        success_bonus(1.0)


def test_rl_takes_the_bonus_from_its_config():
    from fvla_rl.config import compose_stage

    assert compose_stage("rl").success_bonus is None  # the default: 1 / (1 - gamma) when the envs are made
    assert compose_stage("rl", ["success_bonus=0"]).success_bonus == 0.0  # none
    with pytest.raises(ValueError, match="success_bonus must be >= 0"):
        compose_stage("rl", ["success_bonus=-2"])
    with pytest.raises(ValueError, match="needs gamma < 1"):
        compose_stage("rl", ["gamma=1.0"])


def _macro_batch(step_counts, next_counts, done):
    n = len(step_counts)
    col = lambda v, dt: torch.tensor(v, dtype=dt).view(n, 1)  # noqa: E731
    return TensorDict(
        {
            keys.STEP_COUNT: col(step_counts, torch.int64),
            keys.NEXT: TensorDict(
                {keys.STEP_COUNT: col(next_counts, torch.int64), keys.DONE: col(done, torch.bool)}, [n]
            ),
        },
        [n],
    )


def test_executed_steps_are_the_step_count_differences_and_a_short_chunk_must_end_its_episode():
    from fvla_rl.envs.chunks import executed_steps

    ok = _macro_batch([0, 4, 8, 0], [4, 8, 10, 4], [False, False, True, False])
    assert executed_steps(ok, 4).tolist() == [4, 4, 2, 4]
    broken = _macro_batch([0, 3], [3, 7], [False, False])  # a chunk of 3 that did not end the episode
    with pytest.raises(RuntimeError, match="expected 4"):
        executed_steps(broken, 4)


@pytest.mark.slow
def test_chunk_rewards_are_the_discounted_sums_of_the_steps_they_ran_and_truncation_cuts_the_last_chunk():
    from fvla_rl.envs.chunks import executed_steps, make_chunk_env
    from fvla_rl.envs.maniskill import make_env

    gamma, k, limit, seed = 0.9, 4, 10, 11
    actions = torch.rand(12, 7, generator=torch.Generator().manual_seed(0)) * 2 - 1
    steps = make_env("PushCube", resolution=32, max_episode_steps=limit)
    td = steps.reset(seed=seed)
    rewards = []
    for t in range(limit):
        td = steps.step(td.set(keys.ACTION, actions[t]))
        rewards.append(float(td[keys.NEXT, keys.REWARD]))
        td = steps.step_mdp(td)
    steps.close()

    env = make_chunk_env("PushCube", execute_steps=k, gamma=gamma, resolution=32, max_episode_steps=limit)
    td = env.reset(seed=seed)
    outs = []
    for c in range(3):
        td = env.step(td.set(keys.ACTION_CHUNK, actions[c * k : (c + 1) * k]))
        outs.append(td.clone())
        td = env.step_mdp(td)
    env.close()
    traj = torch.stack(outs)
    assert executed_steps(traj, k).tolist() == [4, 4, 2]
    expected = [sum(gamma**i * r for i, r in enumerate(rewards[c * k : min((c + 1) * k, limit)])) for c in range(3)]
    assert traj[keys.NEXT, keys.REWARD].squeeze(-1).tolist() == pytest.approx(expected, rel=1e-5)
    assert traj[keys.NEXT, keys.TRUNCATED].squeeze(-1).tolist() == [False, False, True]
    assert not traj[keys.NEXT, keys.TERMINATED].any()
    assert float(traj[keys.NEXT, keys.EPISODE_REWARD][-1]) == pytest.approx(
        sum(rewards), rel=1e-5
    )  # undiscounted, for logs


@pytest.mark.slow
def test_a_chunk_env_with_a_bonus_carries_it_before_the_discount_and_steps():
    from fvla_rl.envs.chunks import make_chunk_env

    env = make_chunk_env("PushCube", execute_steps=2, gamma=0.9, resolution=32, max_episode_steps=6, bonus=5.0)
    names = [type(t).__name__ for t in env.transform]
    assert names.index("SuccessBonus") < names.index("ChunkDiscount")  # discounted inside the chunk like any reward
    td = env.reset(seed=3)
    td["vla_action", "chunk"] = torch.zeros(2, 7)
    out = env.step(td)
    assert out["next", keys.REWARD].shape == (1,) and not out["next", keys.SUCCESS].item()  # no success, no bonus
    assert "SuccessBonus" not in [
        type(t).__name__ for t in make_chunk_env("PushCube", execute_steps=2, gamma=0.9, resolution=32).transform
    ]
    env.close()


class _BatchedCounters:
    """A stand-in for ManiSkill's batched GPU env (which needs CUDA), with the parts of its contract the wrappers
    rely on: every sub-env steps on every call (an ended one too), ``reset(options={"env_idx": idx})`` re-initialises
    only those and returns every sub-env's observation, success is a state test (true only while the counter is at
    its goal, so an ended sub-env that keeps stepping stops succeeding), truncation at the limit.
    Observation: each sub-env's step counter and how many times it was reset."""

    def __init__(self, goals, limit):
        import gymnasium as gym

        self.n, self.goals, self.limit = len(goals), torch.tensor(goals), limit
        self.device = torch.device("cpu")
        self.count = torch.zeros(self.n, dtype=torch.long)
        self.resets = torch.zeros(self.n, dtype=torch.long)
        self.observation_space = gym.spaces.Dict(
            {keys.PROPRIO: gym.spaces.Box(-1e6, 1e6, (self.n, 2), dtype=np.float32)}
        )
        self.action_space = gym.spaces.Box(-1, 1, (self.n, 7), dtype=np.float32)
        self.unwrapped, self.spec, self.metadata, self.render_mode = self, None, {}, None

    def _obs(self):
        return {keys.PROPRIO: torch.stack([self.count, self.resets], -1).float()}

    def reset(self, *, seed=None, options=None):
        idx = (options or {}).get("env_idx", torch.arange(self.n))
        self.count[idx] = 0
        self.resets[idx] += 1
        return self._obs(), {keys.SUCCESS: torch.zeros(self.n, dtype=torch.bool)}

    def step(self, action):
        assert action.shape == (self.n, 7)
        self.count += 1
        success = self.count == self.goals
        return self._obs(), torch.ones(self.n), success, self.count >= self.limit, {keys.SUCCESS: success}

    def close(self):
        pass


def test_a_batched_env_crosses_episode_ends_at_different_steps_resetting_only_the_sub_envs_that_ended():
    """The GPU path (num_envs > 1) without a GPU: the real wrapper class and chunk chain over the stand-in env.
    Sub-env 0 succeeds at step 6 (chunks of 4 and 2), 1 at step 3 (inside its first chunk), 2 never (truncated
    at 10)."""
    from torchrl.envs import TransformedEnv

    from fvla_rl.envs.chunks import add_chunk_transforms, executed_steps
    from fvla_rl.envs.maniskill import _success_reader, _wrapper_classes

    raw = _BatchedCounters(goals=[6, 3, 100], limit=10)
    base = _wrapper_classes()[1](raw, device="cpu", num_envs=3)
    base.set_info_dict_reader(_success_reader(base))
    env = add_chunk_transforms(TransformedEnv(base), execute_steps=4, gamma=1.0)

    def hold_still(td):
        return td.set(keys.ACTION_CHUNK, torch.zeros(3, 4, 7))

    traj = env.rollout(6, hold_still, break_when_any_done=False)
    assert traj.batch_size == (3, 6)
    n = executed_steps(traj, 4)  # also: every chunk that did not end its episode ran 4 steps
    assert n.tolist() == [[4, 2, 4, 2, 4, 2], [3] * 6, [4, 4, 2, 4, 4, 2]]
    assert traj[keys.NEXT, keys.REWARD].squeeze(-1).tolist() == n.float().tolist()  # 1 a step it ran, 0 after
    done = traj[keys.NEXT, keys.DONE].squeeze(-1)
    assert done.tolist() == [[False, True] * 3, [True] * 6, [False, False, True] * 2]
    assert traj[keys.NEXT, keys.TERMINATED].squeeze(-1).tolist() == [[False, True] * 3, [True] * 6, [False] * 6]
    assert traj[keys.NEXT, keys.SUCCESS].squeeze(-1).tolist() == [[False, True] * 3, [True] * 6, [False] * 6]
    # the episode's own step count and return at its end, not the steps the ended sub-env was stepped after it
    assert traj[keys.NEXT, keys.STEP_COUNT].squeeze(-1).tolist() == [[4, 6] * 3, [3] * 6, [4, 8, 10] * 2]
    ended_return = traj[keys.NEXT, keys.EPISODE_REWARD].squeeze(-1)[done]
    assert ended_return.tolist() == [6.0] * 3 + [3.0] * 6 + [10.0] * 2
    # each chunk starts where the last left off, or at step 0 of a fresh scene where the last ended the episode;
    # a reset touched only the sub-envs that ended (the stand-in counts its resets per sub-env)
    start = traj[keys.PROPRIO][..., 0]
    assert start.tolist() == [[0, 4] * 3, [0] * 6, [0, 4, 8] * 2]
    resets = traj[keys.PROPRIO][..., 1]
    assert resets.tolist() == [[1, 1, 2, 2, 3, 3], [1, 2, 3, 4, 5, 6], [1, 1, 1, 2, 2, 2]]
    assert (traj[keys.STEP_COUNT].squeeze(-1) == start.long()).all()
