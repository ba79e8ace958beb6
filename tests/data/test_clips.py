import pytest
import torch

from fvla_rl import keys
from fvla_rl.data.clips import ClipSampler, check_4n1, frame_offsets
from fvla_rl.data.store import EpisodeStore, StoreError, StoreMeta


@pytest.fixture
def store(tmp_path, make_episode):
    s = EpisodeStore.create(tmp_path / "s", StoreMeta(resolution=8, control_mode="pd_ee_delta_pose", max_frames=400))
    for i, length in enumerate([40, 18, 25, 10]):  # the 10-frame episode is shorter than 17
        s.append_episode(make_episode(length, resolution=8, seed=i), task=("PickCube-v1", "PushCube-v1")[i % 2],
                         instruction=("pick", "push")[i % 2], seed=i)
    return EpisodeStore.open(tmp_path / "s")


def test_windows_stay_inside_one_episode(store):
    b = ClipSampler(store, batch_size=512, horizon=17, generator=torch.Generator().manual_seed(0)).sample()
    lengths = torch.tensor([e.length for e in store.meta.episodes])
    assert (b[keys.STEP] + 16 < lengths[b[keys.EPISODE]]).all()
    assert 3 not in b[keys.EPISODE].tolist()  # too short for the window
    # the frames of the window are the episode's frames step .. step+16
    for i in range(0, 512, 97):
        ep = store.episode(int(b[keys.EPISODE][i]))
        s = int(b[keys.STEP][i])
        assert torch.equal(b[keys.CLIP_PIXELS][i], ep[keys.PIXELS][s : s + 17])
        assert torch.equal(b[keys.PIXELS][i], ep[keys.PIXELS][s])
        assert torch.equal(b[keys.PROPRIO][i], ep[keys.PROPRIO][s])


def test_chunk_starts_at_first_frame_and_is_masked_past_the_end(store):
    b = ClipSampler(store, batch_size=512, horizon=9, generator=torch.Generator().manual_seed(1)).sample()
    lengths = torch.tensor([e.length for e in store.meta.episodes])[b[keys.EPISODE]]
    k = torch.arange(16)
    expected_mask = (b[keys.STEP][:, None] + k) < lengths[:, None]
    assert torch.equal(b[keys.ACTION_MASK], expected_mask)
    assert (~expected_mask).any(), "horizon 9 < chunk 16 must produce padded steps near episode ends"
    # synthetic actions are (frame index + 1): check values and zero padding
    expected = (b[keys.STEP][:, None] + k + 1).float() * expected_mask
    assert torch.equal(b[keys.ACTION_CHUNK][..., 0], expected)


def test_instruction_follows_task(store):
    b = ClipSampler(store, batch_size=64, horizon=17).sample()
    for tid, instr in zip(b[keys.TASK_ID].tolist(), b[keys.INSTRUCTION]):
        assert instr == ("pick", "push")[tid]


@pytest.mark.parametrize("frames,expected", [
    (2, [0, 0, 16, 16, 16]), (5, [0, 5, 9, 13, 16]), (9, list(range(0, 17, 2))), (17, list(range(17)))])
def test_paper_frame_index_strategies(frames, expected):
    assert frame_offsets(17, frames) == expected


def test_strategy_selects_those_frames(store):
    b = ClipSampler(store, batch_size=32, horizon=17, frames=5).sample()
    assert b[keys.CLIP_PIXELS].shape[1] == 5
    ep = store.episode(int(b[keys.EPISODE][0]))
    s = int(b[keys.STEP][0])
    assert torch.equal(b[keys.CLIP_PIXELS][0], ep[keys.PIXELS][[s + o for o in (0, 5, 9, 13, 16)]])


@pytest.mark.parametrize("horizon", [9, 13, 17, 21])
def test_horizons(horizon, store):
    b = ClipSampler(store, batch_size=8, horizon=horizon).sample()
    assert b[keys.CLIP_PIXELS].shape[:2] == (8, horizon)
    assert len(frame_offsets(horizon, 5)) == 5


@pytest.mark.parametrize("bad", [16, 18, 0, 10])
def test_not_4n_plus_1_is_a_clear_error(bad, store):
    with pytest.raises(ValueError, match="4N\\+1"):
        check_4n1(bad)
    with pytest.raises(ValueError, match="4N\\+1"):
        ClipSampler(store, horizon=bad)


def test_horizon_longer_than_every_episode_is_a_clear_error(store):
    with pytest.raises(StoreError, match="at least 41 frames"):
        ClipSampler(store, horizon=41)
