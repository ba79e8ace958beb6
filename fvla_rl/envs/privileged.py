"""Privileged task state: the poses of the TCP, the task's objects and its goal, read from the scene.

ManiSkill's rgb observation holds no object poses (e.g. PickCube's ``_get_obs_extra`` adds
``obj_pose`` only when "state" is in the obs mode), so the state is read from the task's scene
objects instead, whatever the obs mode. Every field is a pose of 7 floats, position xyz then
quaternion wxyz (ManiSkill's ``raw_pose``), in the world frame. A frame's vector has
:data:`STATE_DIM` floats whatever the task (one row layout per store, tasks mixed); the fields of a
task fill it from the start and the rest is NaN (not zeros: a reader that ignores the layout sees it).

The layout of a task (field -> ``[start, stop)``) is :func:`state_layout`; the store keeps it per
task in its metadata. Field names are shared across tasks where the object plays the same role
(``cube`` in PickCube and PushCube, ``goal`` for the goal marker or region), so a probe or a critic
can pool tasks by field.
"""

from __future__ import annotations

import numpy as np

POSE_DIM = 7  # p xyz, q wxyz
MAX_FIELDS = 4
STATE_DIM = POSE_DIM * MAX_FIELDS
TCP = "tcp"

# Task -> (field name, attribute of the unwrapped ManiSkill env holding an Actor or a Pose), TCP excluded.
TASK_FIELDS: dict[str, tuple[tuple[str, str], ...]] = {
    "PickCube-v1": (("cube", "cube"), ("goal", "goal_site")),
    "PushCube-v1": (("cube", "obj"), ("goal", "goal_region")),
    "PullCube-v1": (("cube", "obj"), ("goal", "goal_region")),
    "StackCube-v1": (("cube", "cubeA"), ("cube_b", "cubeB")),
    "LiftPegUpright-v1": (("peg", "peg"),),
    "PlugCharger-v1": (("charger", "charger"), ("receptacle", "receptacle"), ("goal", "goal_pose")),
    "PullCubeTool-v1": (("cube", "cube"), ("tool", "l_shape_tool")),
    "StackPyramid-v1": (("cube", "cubeA"), ("cube_b", "cubeB"), ("cube_c", "cubeC")),
    "PlaceSphere-v1": (("sphere", "obj"), ("goal", "bin")),
    "PegInsertionSide-v1": (("peg", "peg"), ("goal", "box_hole_pose")),
    "PokeCube-v1": (("cube", "cube"), ("peg", "peg"), ("goal", "goal_region")),
    "RollBall-v1": (("ball", "ball"), ("goal", "goal_region")),
    "PushT-v1": (("tee", "tee"), ("goal", "goal_tee")),
}
"""Tasks without an entry record the TCP pose only (their layout says so)."""


def state_layout(task: str) -> dict[str, list[int]]:
    """Field -> ``[start, stop)`` in the :data:`STATE_DIM` vector of ``task`` (canonical id), TCP first."""
    names = [TCP] + [name for name, _ in TASK_FIELDS.get(task, ())]
    return {name: [i * POSE_DIM, (i + 1) * POSE_DIM] for i, name in enumerate(names)}


def position_slices(layout: dict[str, list[int]]) -> dict[str, slice]:
    """``<field>_pos`` -> the slice of its xyz position, for every field of a layout."""
    return {f"{name}_pos": slice(start, start + 3) for name, (start, _) in layout.items()}


def _raw_pose(obj):
    pose = obj.pose if hasattr(obj, "pose") else obj  # an Actor/Link, or a Pose (PlugCharger's goal_pose)
    return pose.raw_pose


def read_state(env, task: str):
    """The privileged state of a (batched) ManiSkill env: torch float32 ``[num_envs, STATE_DIM]``.

    ``env`` is the unwrapped ManiSkill env; ``task`` its canonical id (picks the fields).
    """
    import torch

    objs = [env.agent.tcp] + [getattr(env, attr) for _, attr in TASK_FIELDS.get(task, ())]
    poses = [_raw_pose(o).reshape(-1, POSE_DIM).float() for o in objs]
    n = max(p.shape[0] for p in poses)
    out = torch.full((n, STATE_DIM), float("nan"), dtype=torch.float32, device=poses[0].device)
    for i, p in enumerate(poses):
        out[:, i * POSE_DIM : (i + 1) * POSE_DIM] = p  # a static Pose ([1, 7]) broadcasts over envs
    return out


def read_state_np(env, task: str) -> np.ndarray:
    """:func:`read_state` of a single (CPU) env as numpy ``[STATE_DIM]``."""
    return read_state(env, task)[0].cpu().numpy()


# How far an episode got, from its privileged states (:func:`episode_progress`): thresholds in metres.
# the TCP within 5 cm of the object's centre: at a 4-cm cube's side (PushCube pushes from behind it, 2-4 cm from its
# centre) or holding it (PickCube's grasp puts the TCP at the centre; lifted says whether it held)
REACHED_M = 0.05
LIFTED_M = 0.02  # the object's centre 2 cm above where it started
NEAR_GOAL_MARGIN_M = 0.025  # near the goal: the object within 2.5 cm past the task's success radius (PickCube: 5 cm)


# Task -> (the coordinates its success measures the object's distance to the goal in, the radius it succeeds within),
# as ManiSkill's ``evaluate()`` judges it: PickCube the 3-D distance to its goal site, the goal regions drawn on the
# table the distance in the table's plane. A task not listed: :data:`DEFAULT_GOAL_RULE`.
GOAL_RULES: dict[str, tuple[int, float]] = {
    "PickCube-v1": (3, 0.025),
    "PushCube-v1": (2, 0.1),
    "PullCube-v1": (2, 0.1),
    "PokeCube-v1": (2, 0.05),
    "RollBall-v1": (2, 0.1),
}
DEFAULT_GOAL_RULE = (3, 0.025)  # the 3-D distance and PickCube's radius: "near" is within 5 cm
DEFAULT_NEAR_GOAL_M = DEFAULT_GOAL_RULE[1] + NEAR_GOAL_MARGIN_M  # also a run recorded before near_goal_m was


def episode_progress(states: np.ndarray, layout: dict[str, list[int]], task: str | None = None) -> dict | None:
    """How far one episode got, read from its privileged states ``[T, STATE_DIM]`` (world frame, metres) under the
    task's ``layout``: the closest the TCP came to the task's first object (``tcp_to_object_min``), the highest the
    object rose above its start (``lift_max``), and, where the task has a ``goal`` field, the object's closest and
    final distance to it (``object_to_goal_min``, ``object_to_goal_final``) as the task's success measures it
    (:data:`GOAL_RULES`: in the table's plane for PushCube's goal region) and the distance that counts as near it
    (``near_goal_m``: the success radius + :data:`NEAR_GOAL_MARGIN_M`). None for a task without an object."""
    pos = position_slices(layout)
    objects = [name for name in layout if name not in (TCP, "goal")]
    if not objects or len(states) == 0:
        return None
    obj, tcp = states[:, pos[f"{objects[0]}_pos"]], states[:, pos[f"{TCP}_pos"]]
    out = {
        "tcp_to_object_min": float(np.linalg.norm(tcp - obj, axis=-1).min()),
        "lift_max": float((obj[:, 2] - obj[0, 2]).max()),
    }
    if "goal" in layout:
        dims, radius = GOAL_RULES.get(task, DEFAULT_GOAL_RULE)
        to_goal = np.linalg.norm((obj - states[:, pos["goal_pos"]])[:, :dims], axis=-1)
        out["object_to_goal_min"], out["object_to_goal_final"] = float(to_goal.min()), float(to_goal[-1])
        out["near_goal_m"] = radius + NEAR_GOAL_MARGIN_M
    return out


def summarize_progress(runs: list[dict]) -> dict | None:
    """Over the runs of one task that carry ``progress`` (:func:`episode_progress`) and failed: how many reached the
    object, lifted it and came near the goal (:data:`REACHED_M`, :data:`LIFTED_M`, each run's ``near_goal_m``; 5 cm
    for a run recorded before it had one), and the mean closest distance to the goal. None when no failed run has
    it."""
    failed = [r["progress"] for r in runs if not r["success"] and r.get("progress")]
    if not failed:
        return None
    out = {
        "failures": len(failed),
        "reached": sum(p["tcp_to_object_min"] < REACHED_M for p in failed),
        "lifted": sum(p["lift_max"] > LIFTED_M for p in failed),
    }
    goal = [p for p in failed if "object_to_goal_min" in p]
    if goal:
        near = [p.get("near_goal_m", DEFAULT_NEAR_GOAL_M) for p in goal]
        out["near_goal"] = sum(p["object_to_goal_min"] < m for p, m in zip(goal, near))
        out["near_goal_m"] = max(near)  # one task's runs share it
        out["object_to_goal_min_mean"] = float(np.mean([p["object_to_goal_min"] for p in goal]))
    return out


def format_progress(task: str, s: dict) -> str:
    """One line of :func:`summarize_progress`: what the failed episodes of ``task`` got to."""
    line = (
        f"{task}: of {s['failures']} failed episodes, {s['reached']} reached the object "
        f"(TCP within {REACHED_M * 100:.0f} cm), {s['lifted']} lifted it ({LIFTED_M * 100:.0f} cm)"
    )
    if "near_goal" in s:
        line += (
            f", {s['near_goal']} brought it within {s.get('near_goal_m', DEFAULT_NEAR_GOAL_M) * 100:g} cm of the goal "
            f"(closest {s['object_to_goal_min_mean'] * 100:.1f} cm on average)"
        )
    return line
