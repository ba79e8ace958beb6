"""Privileged task state: per-task layouts, and the state through collect and the store (real simulator)."""

import math

import pytest
import torch

from fvla_rl import keys
from fvla_rl.envs.privileged import MAX_FIELDS, POSE_DIM, STATE_DIM, TASK_FIELDS, position_slices, state_layout


def test_layout_names_cube_and_goal_positions_of_the_embedded_suite():
    for task in ("PickCube-v1", "PushCube-v1"):
        layout = state_layout(task)
        assert layout == {"tcp": [0, 7], "cube": [7, 14], "goal": [14, 21]}
        assert position_slices(layout)["cube_pos"] == slice(7, 10)


def test_every_task_layout_fits_the_state_vector():
    for task in TASK_FIELDS:
        stops = [b for _, b in state_layout(task).values()]
        assert len(stops) <= MAX_FIELDS and max(stops) <= STATE_DIM
    assert state_layout("SomeOtherTask-v1") == {"tcp": [0, POSE_DIM]}  # unknown task: TCP only, said so


@pytest.mark.slow  # ~40 s on 2 CPU cores: one PickCube demo rendered at 32x32, in-process worker
def test_state_round_trips_through_collect_and_the_store(tmp_path):
    from fvla_rl.data.store import EpisodeStore
    from fvla_rl.stages.collect import CollectConfig, collect

    collect(
        CollectConfig(
            tasks=["PickCube"], episodes_per_task=1, workers=0, resolution=32, store=str(tmp_path / "s"), progress=False
        )
    )
    store = EpisodeStore.open(tmp_path / "s")
    layout = store.privileged_layout()["PickCube-v1"]
    assert store.meta.row_schema[keys.PRIVILEGED_STATE] == [[STATE_DIM], "float32"]
    ep = store.episode(0)
    state = ep[keys.PRIVILEGED_STATE]
    rec = store.meta.episodes[0]
    torch.testing.assert_close(
        store.privileged_state(torch.arange(rec.start, rec.start + rec.length)), state, rtol=0, atol=0, equal_nan=True
    )
    assert torch.isnan(state[:, 21:]).all() and not torch.isnan(state[:, :21]).any()
    cube = state[:, slice(*layout["cube"])]
    goal = state[:, slice(*layout["goal"])]
    tcp = state[:, slice(*layout["tcp"])]
    # cube of half size 0.02 resting on the table at the start; quaternions are unit
    assert math.isclose(float(cube[0, 2]), 0.02, abs_tol=2e-3)
    assert torch.allclose(cube[:, 3:].norm(dim=-1), torch.ones(len(cube)), atol=1e-4)
    # PickCube succeeds with the cube within 2.5 cm of the goal, held by the gripper: the demo's last frame
    # (the observation before the successful step) has them close, the first has them apart
    assert float((cube[-1, :3] - goal[-1, :3]).norm()) < 0.05 < float((cube[0, :3] - goal[0, :3]).norm())
    assert float((tcp[-1, :3] - cube[-1, :3]).norm()) < 0.03
    assert (goal == goal[0]).all()  # the goal does not move within an episode


def test_store_without_state_says_so(tmp_path, make_episode):
    from fvla_rl.data.store import EpisodeStore, StoreError, StoreMeta

    store = EpisodeStore.create(tmp_path / "s", StoreMeta(resolution=16, control_mode="pd_ee_delta_pose"))
    store.append_episode(make_episode(5), task="PickCube-v1")
    assert EpisodeStore.open(tmp_path / "s").meta.privileged_state is None
    with pytest.raises(StoreError, match="has no 'privileged_state'.*fvla collect"):
        store.privileged_layout()


def test_state_without_layout_is_refused(tmp_path, make_episode):
    from fvla_rl.data.store import EpisodeStore, StoreError, StoreMeta

    store = EpisodeStore.create(tmp_path / "s", StoreMeta(resolution=16, control_mode="pd_ee_delta_pose"))
    ep = make_episode(5)
    ep.set(keys.PRIVILEGED_STATE, torch.zeros(5, STATE_DIM))
    with pytest.raises(StoreError, match="no privileged_layout"):
        store.append_episode(ep, task="PickCube-v1")
    store.append_episode(ep, task="PickCube-v1", privileged_layout=state_layout("PickCube-v1"))
    store.append_episode(ep, task="PickCube-v1")  # known for the task from now on
    assert EpisodeStore.open(tmp_path / "s").privileged_layout() == {"PickCube-v1": state_layout("PickCube-v1")}


@pytest.mark.slow  # ~15 s: one PushCube env at 32x32, 4 random steps
def test_env_steps_and_rollout_rows_carry_the_state():
    from fvla_rl.collectors.workers import _rollout_to_rows
    from fvla_rl.envs.maniskill import make_env

    env = make_env("PushCube", resolution=32)
    try:
        env.set_seed(0)
        rows = _rollout_to_rows(env.rollout(4))
    finally:
        env.close()
    state = rows[keys.PRIVILEGED_STATE]
    assert state.shape == (4, STATE_DIM) and state.dtype == torch.float32
    cube, goal = state[:, 7:14], state[:, 14:21]
    assert torch.allclose(cube[:, 2], torch.full((4,), 0.02), atol=2e-3)  # resting on the table
    assert torch.allclose(goal, goal[0].expand_as(goal), atol=1e-5)  # the goal region does not move
    assert float((cube[0, :2] - goal[0, :2]).norm()) > 0.05


def _trajectory(tcp, cube, goal):
    """Privileged states ``[T, STATE_DIM]`` of a PickCube-like layout from per-step xyz positions."""
    import numpy as np

    states = np.full((len(tcp), STATE_DIM), np.nan, dtype=np.float32)
    for i, pos in enumerate((tcp, cube, goal)):
        states[:, i * POSE_DIM : i * POSE_DIM + 3] = pos
    return states


def test_episode_progress_reads_reach_lift_and_goal_distance_from_the_states():
    from fvla_rl.envs.privileged import episode_progress

    # the TCP comes down onto the cube, lifts it 5 cm, carries it to 2 cm from the goal, then drops it 10 cm away
    tcp = [[0, 0, 0.3], [0.1, 0, 0.03], [0.1, 0, 0.07], [0.3, 0, 0.2], [0.3, 0.1, 0.2]]
    cube = [[0.1, 0, 0.02], [0.1, 0, 0.02], [0.1, 0, 0.07], [0.3, 0, 0.18], [0.3, 0.1, 0.02]]
    goal = [[0.3, 0, 0.2]] * 5
    p = episode_progress(_trajectory(tcp, cube, goal), state_layout("PickCube-v1"))
    assert p["tcp_to_object_min"] == pytest.approx(0.0, abs=1e-6)
    assert p["lift_max"] == pytest.approx(0.16, abs=1e-6)
    assert p["object_to_goal_min"] == pytest.approx(0.02, abs=1e-6)
    assert p["object_to_goal_final"] == pytest.approx(math.hypot(0.1, 0.18), abs=1e-6)
    assert p["near_goal_m"] == pytest.approx(0.05)  # PickCube's 2.5 cm radius + the margin
    assert episode_progress(_trajectory(tcp, cube, goal)[:, :7], {"tcp": [0, 7]}) is None  # no object: nothing


def test_a_goal_region_on_the_table_is_reached_in_the_tables_plane():
    """PushCube succeeds when the cube's centre is within 10 cm of the goal region's in x-y (ManiSkill's evaluate);
    the region lies on the table and the cube's centre 2 cm above it, so a 3-D distance would never read 0."""
    from fvla_rl.envs.privileged import episode_progress

    tcp = [[0.0, 0, 0.02], [0.05, 0, 0.02]]
    cube = [[0.02, 0, 0.02], [0.09, 0.03, 0.02]]  # pushed to 9 cm short in x, 3 cm aside: x-y 0.03 from the goal
    goal = [[0.12, 0.03, 0.001]] * 2
    p = episode_progress(_trajectory(tcp, cube, goal), state_layout("PushCube-v1"), "PushCube-v1")
    assert p["object_to_goal_min"] == pytest.approx(0.03, abs=1e-6)
    assert p["near_goal_m"] == pytest.approx(0.125)
    # the same states read as a task without a rule: the 3-D distance and PickCube's threshold
    q = episode_progress(_trajectory(tcp, cube, goal), state_layout("PushCube-v1"))
    assert q["object_to_goal_min"] == pytest.approx(math.hypot(0.03, 0.019), abs=1e-6)
    assert q["near_goal_m"] == pytest.approx(0.05)


def test_progress_summary_counts_what_the_failed_episodes_got_to():
    from fvla_rl.envs.privileged import format_progress, summarize_progress

    far = {"tcp_to_object_min": 0.2, "lift_max": 0.0, "object_to_goal_min": 0.3, "object_to_goal_final": 0.3}
    lifted = {"tcp_to_object_min": 0.01, "lift_max": 0.1, "object_to_goal_min": 0.04, "object_to_goal_final": 0.1}
    runs = [
        {"success": True, "progress": lifted},  # successes are not failures: left out
        {"success": False, "progress": far},
        {"success": False, "progress": lifted},
        {"success": False, "progress": None},  # a run without states (the demonstrator's) is left out
    ]
    s = summarize_progress(runs)
    assert s == {
        "failures": 2,
        "reached": 1,
        "lifted": 1,
        "near_goal": 1,  # runs without their own near_goal_m (recorded before it) count within 5 cm
        "near_goal_m": pytest.approx(0.05),
        "object_to_goal_min_mean": pytest.approx(0.17),
    }
    assert "of 2 failed episodes, 1 reached the object" in format_progress("PickCube-v1", s)
    assert "1 brought it within 5 cm of the goal" in format_progress("PickCube-v1", s)
    assert summarize_progress(runs[:1]) is None
    # a run's own threshold counts: PushCube's 12.5 cm takes the far run's 0.3 m out, the 4 cm one in
    push = [{"success": False, "progress": {**r["progress"], "near_goal_m": 0.125}} for r in runs[1:3]]
    s = summarize_progress(push)
    assert s["near_goal"] == 1 and "within 12.5 cm of the goal" in format_progress("PushCube-v1", s)
