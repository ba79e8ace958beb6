import os

import pytest
import torch
from tensordict import TensorDict

os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "0")

from fvla_rl import keys  # noqa: E402
from fvla_rl.envs.maniskill import PROPRIO_DIM  # noqa: E402


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA device")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


def synthetic_episode(length: int, resolution: int = 16, action_dim: int = 7, seed: int = 0) -> TensorDict:
    """An episode in the per-step layout whose values encode (frame index) for boundary checks."""
    g = torch.Generator().manual_seed(seed)
    step = torch.arange(length)
    pixels = torch.randint(0, 255, (length, 2, 3, resolution, resolution), dtype=torch.uint8, generator=g)
    action = step[:, None].float().expand(length, action_dim) + 1.0  # never 0, so padding is visible
    done = torch.zeros(length, 1, dtype=torch.bool)
    done[-1] = True
    return TensorDict(
        {
            keys.PIXELS: pixels,
            keys.PROPRIO: torch.randn(length, PROPRIO_DIM, generator=g),  # ManiSkill's width: qpos, qvel, goal
            keys.ACTION: action.clone(),
            keys.STEP: step,
            keys.NEXT: TensorDict(
                {
                    keys.DONE: done,
                    keys.TERMINATED: done.clone(),
                    keys.TRUNCATED: torch.zeros_like(done),
                    keys.SUCCESS: done.clone(),
                    keys.REWARD: torch.zeros(length, 1),
                },
                [length],
            ),
        },
        [length],
    )


@pytest.fixture
def make_episode():
    return synthetic_episode
