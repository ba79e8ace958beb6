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
