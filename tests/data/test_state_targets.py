"""Align's auxiliary state targets: each window's frame's privileged positions, standardised on the training episodes,
NaN where the task has no such field, looked up by the batch's episode and step whatever source drew the window."""

import pytest
import torch
from tensordict import TensorDict

from fvla_rl import keys
from fvla_rl.data.state_targets import StateTargets
from fvla_rl.data.store import EpisodeStore, StoreError, StoreMeta
from fvla_rl.envs.privileged import STATE_DIM, position_slices, state_layout
from tests.conftest import synthetic_episode

TASKS = ["PickCube-v1", "PickCube-v1", "LiftPegUpright-v1", "PickCube-v1"]  # LiftPegUpright has no cube
LENGTH = 6


def privileged_store(path, tasks=TASKS):
    store = EpisodeStore.create(path, StoreMeta(resolution=16, control_mode="pd_ee_delta_pose", max_frames=100))
    for i, task in enumerate(tasks):
        ep = synthetic_episode(LENGTH, seed=i)
        state = torch.randn(LENGTH, STATE_DIM, generator=torch.Generator().manual_seed(10 + i)) * (i + 1)
        ep.set(keys.PRIVILEGED_STATE, state)
        store.append_episode(ep, task=task, seed=i, privileged_layout=state_layout(task))
    return EpisodeStore.open(path)


def test_targets_are_the_standardised_positions_of_each_windows_frame(tmp_path):
    store = privileged_store(tmp_path / "s")
    state = store.column(keys.PRIVILEGED_STATE).as_subclass(torch.Tensor)
    pos = position_slices(state_layout("PickCube-v1"))
    cube, goal = pos["cube_pos"], pos["goal_pos"]
    targets = StateTargets(store, ["cube", "goal"], train_episodes=[0, 2, 3])
    # the statistics: the PickCube training frames (episodes 0 and 3; 2 has neither field), never held-out episode 1
    fit = torch.cat([state[0:6], state[18:24]])
    raw = torch.cat([fit[:, cube], fit[:, goal]], 1)
    torch.testing.assert_close(targets.mean, raw.mean(0))
    torch.testing.assert_close(targets.std, raw.std(0, unbiased=False))
    episode, step = torch.tensor([1, 2, 3, 0]), torch.tensor([4, 0, 5, 2])
    td = targets.attach(TensorDict({keys.EPISODE: episode, keys.STEP: step}, batch_size=[4]))
    got = td.get(keys.STATE_TARGET)
    rows = torch.tensor([6 + 4, 12, 18 + 5, 2])
    want = (torch.cat([state[rows][:, cube], state[rows][:, goal]], 1) - raw.mean(0)) / raw.std(0, unbiased=False)
    assert got.shape == (4, 6) and torch.isnan(got[1]).all()  # the peg task has no cube and no goal
    torch.testing.assert_close(got[[0, 2, 3]], want[[0, 2, 3]])


def test_unknown_fields_and_stores_without_state_are_refused(tmp_path):
    store = privileged_store(tmp_path / "s")
    with pytest.raises(ValueError, match=r"\['ball'\] are not in the store's privileged layout .*'cube'"):
        StateTargets(store, ["ball"], [0])
    with pytest.raises(StoreError, match="no training frame .* every one of the fields"):
        StateTargets(store, ["peg"], [0, 1])  # the training episodes are PickCube's: no peg
    plain = EpisodeStore.create(tmp_path / "p", StoreMeta(resolution=16, control_mode="pd_ee_delta_pose"))
    plain.append_episode(synthetic_episode(4), task="PickCube-v1")
    with pytest.raises(StoreError, match="no 'privileged_state'"):
        StateTargets(EpisodeStore.open(tmp_path / "p"), ["cube"], [0])
