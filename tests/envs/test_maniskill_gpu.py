import pytest
import torch

from fvla_rl import keys


@pytest.mark.gpu
def test_gpu_batched_env_gives_batched_two_views():
    from fvla_rl.envs.maniskill import make_env

    env = make_env("PickCube", resolution=64, num_envs=4)
    td = env.rollout(3)
    assert td.batch_size[:1] == (4,)
    assert td[keys.PIXELS].shape[-4:] == (2, 3, 64, 64) and td[keys.PIXELS].dtype == torch.uint8
    env.close()


@pytest.mark.gpu
def test_gpu_chunk_env_crosses_episode_ends_and_resets_only_the_sub_envs_asked_for():
    from fvla_rl.envs.chunks import executed_steps, make_chunk_env

    env = make_chunk_env(
        "PushCube", execute_steps=4, gamma=1.0, num_envs=4, max_episode_steps=6, resolution=32, device="cuda", seed=0
    )

    def hold_still(td):
        return td.set(keys.ACTION_CHUNK, torch.zeros(4, 4, 7, device=td.device))

    # zero deltas never push the cube onto the goal: every episode is truncated at 6 steps, chunks of 4 then 2
    traj = env.rollout(5, hold_still, break_when_any_done=False)
    assert executed_steps(traj, 4).tolist() == [[4, 2, 4, 2, 4]] * 4
    assert traj[keys.NEXT, keys.TRUNCATED].squeeze(-1).tolist() == [[False, True, False, True, False]] * 4
    assert traj[keys.STEP_COUNT].squeeze(-1).tolist() == [[0, 4, 0, 4, 0]] * 4
    # a reset of sub-env 1 alone: its step count restarts and its scene is redrawn, the others are left as they are
    td = env.step_mdp(traj[:, -1])
    before = td[keys.PRIVILEGED_STATE].clone()
    td["_reset"] = torch.tensor([False, True, False, False], device=td.device).unsqueeze(-1)
    after = env.reset(td)
    assert after[keys.STEP_COUNT].squeeze(-1).tolist() == [4, 0, 4, 4]
    assert torch.equal(after[keys.PRIVILEGED_STATE][[0, 2, 3]], before[[0, 2, 3]])
    assert not torch.equal(after[keys.PRIVILEGED_STATE][1], before[1])
    env.close()
