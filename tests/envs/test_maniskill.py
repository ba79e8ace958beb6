import pytest
import torch

from fvla_rl import keys
from fvla_rl.envs.maniskill import (
    TASK_INSTRUCTIONS,
    AssetMissingError,
    UnknownTaskError,
    canonical_task,
    instruction_for,
    make_env,
    make_gym_env,
)


def test_render_settings_resolve_this_machines_defaults_and_refuse_a_gpu_renderer_without_cuda(monkeypatch):
    import fvla_rl.envs.maniskill as ms

    monkeypatch.setattr(ms, "software_rendering", lambda: True)  # a machine without CUDA
    assert ms.render_settings() == {"lite_wrist_camera": True, "render_backend": "sapien_cpu"}
    assert ms.render_settings(False, "sapien_cpu") == {"lite_wrist_camera": False, "render_backend": "sapien_cpu"}
    with pytest.raises(ValueError, match="render_backend=sapien_cuda renders on a CUDA GPU and this machine has none"):
        ms.render_settings(True, "sapien_cuda")
    with pytest.raises(ValueError, match="render_backend='vulkan': expected one of"):
        ms.render_settings(None, "vulkan")
    monkeypatch.setattr(ms, "software_rendering", lambda: False)  # a machine with CUDA
    assert ms.render_settings() == {"lite_wrist_camera": False, "render_backend": "sapien_cuda"}
    assert ms.render_settings(True, "sapien_cpu") == {"lite_wrist_camera": True, "render_backend": "sapien_cpu"}


def test_the_asked_render_backend_is_the_one_that_renders():
    """sapien_cpu can be asked for on any machine (a GPU machine reproduces a store rendered on a CPU)."""
    e = make_gym_env("PickCube", obs_mode="state", render_backend="sapien_cpu")
    try:
        assert e.unwrapped.backend.render_backend == "sapien_cpu"
    finally:
        e.close()


@pytest.fixture(scope="module")
def env():
    e = make_env("PickCube", resolution=32)
    yield e
    e.close()


@pytest.mark.slow  # builds and renders a ManiSkill env
def test_env_specs_pass(env):
    from torchrl.envs.utils import check_env_specs

    check_env_specs(env)


@pytest.mark.slow  # builds and renders a ManiSkill env
def test_two_views_and_proprio_shapes(env):
    td = env.rollout(3)
    assert td[keys.PIXELS].shape == (3, 2, 3, 32, 32)
    assert td[keys.PIXELS].dtype == torch.uint8
    assert td[keys.PROPRIO].shape == (3, 21)
    # qpos, qvel, then PickCube's goal, which no sensor camera sees: the goal site's position, fixed over an episode
    goal = env.base_env._env.unwrapped.goal_site.pose.p.reshape(-1).float()
    assert torch.allclose(td[keys.PROPRIO][:, -3:], goal.expand(3, 3), atol=1e-6) and goal.abs().sum() > 0
    assert td[keys.ACTION].shape == (3, 7)  # pd_ee_delta_pose
    assert td[keys.NEXT, keys.SUCCESS].dtype == torch.bool
    # both views are real renders, and they differ (third-person vs wrist)
    first = td[keys.PIXELS][0].float()
    assert first[0].std() > 5 and first[1].std() > 5
    assert (first[0] - first[1]).abs().mean() > 5


@pytest.mark.slow  # builds a ManiSkill env
def test_a_task_whose_goal_the_cameras_see_gets_zeros_in_the_goal_slot():
    from fvla_rl.envs.maniskill import GOAL_DIM, two_views

    e = make_gym_env("PushCube", obs_mode="rgb", resolution=16)
    try:
        obs, _ = e.reset(seed=0)
        _, proprio = two_views(obs, torch)
        assert (
            proprio.shape[-1] == 21 and proprio[..., -GOAL_DIM:].abs().sum() == 0 and proprio[..., :18].abs().sum() > 0
        )
    finally:
        e.close()


@pytest.mark.slow  # builds and renders a ManiSkill env
def test_instruction_is_the_tasks(env):
    td = env.reset()
    assert td[keys.INSTRUCTION] == TASK_INSTRUCTIONS["PickCube-v1"]


def test_every_task_has_its_own_instruction():
    assert len(set(TASK_INSTRUCTIONS.values())) == len(TASK_INSTRUCTIONS)
    assert instruction_for("StackCube") == TASK_INSTRUCTIONS["StackCube-v1"]


def test_unknown_task_error_lists_known_tasks():
    with pytest.raises(UnknownTaskError, match="PickCube-v1"):
        canonical_task("FlyToTheMoon")


def test_task_needing_download_names_asset_and_leaves_no_folder():
    from mani_skill.utils import assets

    src = assets.DATA_SOURCES["ycb"]
    target = src.output_dir / src.target_path
    existed = target.exists()
    with pytest.raises(AssetMissingError, match=r"(?s)ycb.*download_asset ycb"):
        make_gym_env("PickSingleYCB", resolution=32)
    assert target.exists() == existed


@pytest.mark.slow  # builds and renders a ManiSkill env
def test_lite_wrist_camera_keeps_hand_view_identical():
    """The lite URDF only swaps the camera body's visual: the wrist camera sees the same image."""
    from fvla_rl.envs.maniskill import lite_wristcam_urdf

    imgs, urdfs = {}, {}
    for lite in (False, True):
        e = make_env("PickCube", resolution=32, lite_wrist_camera=lite)
        imgs[lite] = e.reset(seed=3)[keys.PIXELS]
        agent = e.base_env._env.unwrapped.agent
        urdfs[lite] = agent.urdf_path
        assert agent.uid == "panda_wristcam"
        e.close()
    assert urdfs[True] == str(lite_wristcam_urdf()) and urdfs[False] != urdfs[True]
    assert "<mesh" not in lite_wristcam_urdf().read_text().split('<link name="camera_link">')[1].split("</link>")[0]
    assert torch.equal(imgs[False][1], imgs[True][1])
