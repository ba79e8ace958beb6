"""Motion-planning demos recorded in pd_ee_delta_pose with two views (real simulator, 64x64)."""

import numpy as np
import pytest

from fvla_rl import keys
from fvla_rl.envs.demos import SUPPORTED_DEMO_TASKS, DemoRecorder, supported_task

R = 64


def test_unknown_task_raises_clear_error():
    with pytest.raises(ValueError, match="PickCube-v1") as err:
        DemoRecorder("NoSuchTask")
    assert "no demonstration source" in str(err.value)
    # a task ManiSkill (and fvla_rl) knows but that has no motion-planning solution
    with pytest.raises(ValueError, match="no demonstration source"):
        supported_task("PushT")


def test_supported_tasks_cover_required():
    for task in ("PickCube", "PushCube", "PullCube", "StackCube", "LiftPegUpright", "PlugCharger"):
        assert supported_task(task) in SUPPORTED_DEMO_TASKS


def test_a_demo_that_succeeds_within_min_demo_steps_frames_is_refused_and_a_longer_one_kept(make_episode):
    from fvla_rl.envs.demos import demo_refusal

    solved_at_reset = make_episode(1)  # success on the first step, as a recorder ends a scene solved at reset
    assert bool(solved_at_reset[keys.NEXT, keys.SUCCESS][0])
    reason = demo_refusal(solved_at_reset, min_demo_steps=5)
    assert reason is not None and "after 1 step(s)" in reason and "min_demo_steps=5" in reason
    assert demo_refusal(make_episode(4), 5) is not None
    assert demo_refusal(make_episode(5), 5) is None and demo_refusal(make_episode(68), 5) is None
    assert demo_refusal(solved_at_reset, 1) is None  # min_demo_steps=1 keeps every demo

    # a demo recorded with settle steps is judged by its first success, not by its length
    settled = make_episode(20)
    settled[keys.NEXT, keys.SUCCESS][2:] = True  # solved on the 3rd step, then 17 settle steps
    reason = demo_refusal(settled, 5)
    assert reason is not None and "after 3 step(s)" in reason


def test_the_hold_action_keeps_the_arm_and_the_gripper_command():
    from fvla_rl.envs.demos import hold_action

    last = np.array([0.3, -0.1, 0.2, 0.0, 0.1, -0.4, -1.0], np.float32)
    assert hold_action("pd_ee_delta_pose", last).tolist() == [0, 0, 0, 0, 0, 0, -1.0]  # no motion, gripper closed
    assert hold_action("pd_joint_pos", last).tolist() == last.tolist()  # an absolute target: the last one again


@pytest.fixture(scope="module")
def pick_cube_demo():
    rec = DemoRecorder("PickCube", resolution=R)
    try:
        yield rec, rec.record(seed=0)
    finally:
        rec.close()


@pytest.mark.slow  # ~20-25 s on 2 CPU cores (two env builds + one rendered episode)
def test_pick_cube_demo_episode(pick_cube_demo):
    rec, res = pick_cube_demo
    assert res.planner_success and res.converted_success
    assert res.task == "PickCube-v1" and res.seed == 0
    ep = res.episode
    assert ep is not None and res.length == ep.batch_size[0] > 10
    L = res.length

    pixels = ep[keys.PIXELS]
    assert pixels.shape == (L, len(keys.VIEWS), 3, R, R) and pixels.dtype.is_floating_point is False
    assert str(pixels.dtype) == "torch.uint8"
    for v in range(len(keys.VIEWS)):  # both views non-blank at the first and the last frame
        for t in (0, L - 1):
            img = pixels[t, v].float()
            assert img.std() > 5, (v, t)
    # the wrist camera moves with the arm: its view changes over the episode
    assert (pixels[0, 1].float() - pixels[-1, 1].float()).abs().mean() > 5

    assert ep[keys.PROPRIO].shape == (L, 21)  # qpos, qvel, goal
    action = ep[keys.ACTION].numpy()
    space = rec.action_space
    assert action.shape == (L, 7) and action.dtype == np.float32
    assert np.all(action >= space.low - 1e-6) and np.all(action <= space.high + 1e-6)

    step = ep[keys.STEP]
    assert str(step.dtype) == "torch.int64" and bool((step[1:] > step[:-1]).all()) and int(step[0]) == 0

    nxt = ep[keys.NEXT]
    for key in (keys.DONE, keys.TERMINATED, keys.TRUNCATED, keys.SUCCESS):
        assert nxt[key].shape == (L, 1) and str(nxt[key].dtype) == "torch.bool"
    assert nxt[keys.REWARD].shape == (L, 1) and str(nxt[keys.REWARD].dtype) == "torch.float32"
    done = nxt[keys.DONE][:, 0]
    assert bool(done[-1]) and not bool(done[:-1].any())  # done only at the end
    assert bool(nxt[keys.SUCCESS][-1, 0]) and not bool(nxt[keys.SUCCESS][:-1].any())  # ends at first success
    assert not bool(nxt[keys.TRUNCATED].any())


@pytest.mark.slow  # ~25 s: two env builds and one rendered episode
def test_settle_steps_record_past_the_first_success_holding_the_cube_at_the_goal(pick_cube_demo):
    """settle_steps=K: the same demo up to its first success, then K more steps (the rest of the plan, then the hold
    action) in which the task stays solved; done only at the last frame."""
    from fvla_rl.envs.demos import first_success
    from fvla_rl.envs.privileged import state_layout

    _, plain = pick_cube_demo
    rec = DemoRecorder("PickCube", resolution=R, settle_steps=12)
    try:
        res = rec.record(seed=0)
    finally:
        rec.close()
    ep, n = res.episode, plain.length
    assert res.converted_success and res.length == n + 12 and first_success(ep) == n
    assert np.allclose(ep[keys.ACTION][:n].numpy(), plain.episode[keys.ACTION].numpy())  # the same demo up to it
    nxt = ep[keys.NEXT]
    assert bool(nxt[keys.SUCCESS][n - 1 :, 0].all()) and not bool(nxt[keys.SUCCESS][: n - 1].any())
    assert bool(nxt[keys.DONE][-1, 0]) and not bool(nxt[keys.DONE][:-1].any())
    layout = state_layout("PickCube-v1")
    state = ep[keys.PRIVILEGED_STATE]
    cube, goal = state[:, slice(*layout["cube"])][:, :3], state[:, slice(*layout["goal"])][:, :3]
    assert float((cube - goal)[n:].norm(dim=-1).max()) < 0.025  # the cube stays within PickCube's goal radius
    assert np.allclose(ep[keys.ACTION][-1, :6].numpy(), 0) and float(ep[keys.ACTION][-1, 6]) < 0  # held, gripper shut


@pytest.mark.slow  # ~15 s: a state-only env build and one unrendered episode
def test_a_demo_reexecuted_without_frames_has_the_rendered_one_s_outcome(pick_cube_demo):
    """The demonstrator row of an evaluation re-executes without rendering (frames=False): rendering changes no
    physics, so success and length equal the rendered demo's, and no episode is returned."""
    _, rendered = pick_cube_demo
    rec = DemoRecorder("PickCube", resolution=R, frames=False)
    try:
        res = rec.record(seed=0)
    finally:
        rec.close()
    assert res.episode is None and res.converted_success and res.planner_success
    assert res.length == rendered.length > 10
