import pytest
import torch

from fvla_rl import keys
from fvla_rl.data.clips import ClipSampler, check_4n1, frame_offsets, split_episodes, window_starts
from fvla_rl.data.store import EpisodeStore, StoreError, StoreMeta


LENGTHS = [40, 18, 25, 10]


@pytest.fixture
def store(tmp_path, make_episode):
    s = EpisodeStore.create(tmp_path / "s", StoreMeta(resolution=8, control_mode="pd_ee_delta_pose", max_frames=400))
    for i, length in enumerate(LENGTHS):  # the 10-frame episode is shorter than 17
        s.append_episode(
            make_episode(length, resolution=8, seed=i),
            task=("PickCube-v1", "PushCube-v1")[i % 2],
            instruction=("pick", "push")[i % 2],
            seed=i,
        )
    return EpisodeStore.open(tmp_path / "s")


def expected_window(store, episode: int, step: int, offsets) -> tuple[torch.Tensor, torch.Tensor]:
    """The episode's frames at step + offsets, the last frame past the end, and the validity mask."""
    ep = store.episode(episode)
    idx = torch.tensor([step + o for o in offsets])
    return ep[keys.PIXELS][idx.clamp_max(ep.batch_size[0] - 1)], idx < ep.batch_size[0]


def test_windows_are_the_episode_frames_padded_with_its_last_frame(store):
    b = ClipSampler(store, batch_size=512, horizon=17, generator=torch.Generator().manual_seed(0)).sample()
    for i in range(0, 512, 7):
        e, s = int(b[keys.EPISODE][i]), int(b[keys.STEP][i])
        pixels, mask = expected_window(store, e, s, range(17))
        assert torch.equal(b[keys.CLIP_PIXELS][i], pixels) and torch.equal(b[keys.CLIP_MASK][i], mask)
        assert torch.equal(b[keys.PIXELS][i], store.episode(e)[keys.PIXELS][s])
        assert torch.equal(b[keys.PROPRIO][i], store.episode(e)[keys.PROPRIO][s])


def test_starts_reach_the_last_frame_and_padding_repeats_it(store):
    sampler = ClipSampler(store, batch_size=1, horizon=17)
    last = torch.tensor([e.start + e.length - 1 for e in store.meta.episodes])
    b = sampler.gather(last)  # a window starting at each episode's last frame
    assert b[keys.STEP].tolist() == [n - 1 for n in LENGTHS]
    for i, e in enumerate(store.meta.episodes):
        final = store.episode(e.id)[keys.PIXELS][-1]
        assert all(torch.equal(b[keys.CLIP_PIXELS][i, t], final) for t in range(17))
    assert b[keys.CLIP_MASK].tolist() == [[True] + [False] * 16] * 4
    assert b[keys.ACTION_MASK].tolist() == [[True] + [False] * 15] * 4
    drawn = ClipSampler(store, batch_size=4000, horizon=17, generator=torch.Generator().manual_seed(0)).sample()
    ends = torch.tensor(LENGTHS)[drawn[keys.EPISODE]]
    assert (drawn[keys.STEP] == ends - 1).any() and (drawn[keys.STEP] > ends - 17).sum() > 1000


def test_an_episode_shorter_than_the_horizon_yields_windows(store):
    b = ClipSampler(store, batch_size=64, horizon=17, episodes=[3], generator=torch.Generator().manual_seed(0)).sample()
    assert set(b[keys.EPISODE].tolist()) == {3} and set(b[keys.STEP].tolist()) == set(range(10))
    i = int(torch.argmin(b[keys.STEP]))  # the window from step 0: 10 real frames, then 7 copies of the last
    pixels, mask = expected_window(store, 3, 0, range(17))
    assert torch.equal(b[keys.CLIP_PIXELS][i], pixels) and mask.sum() == 10 and torch.equal(b[keys.CLIP_MASK][i], mask)
    # a horizon longer than every episode is fine too
    assert ClipSampler(store, batch_size=2, horizon=41).sample()[keys.CLIP_PIXELS].shape[1] == 41


def test_starts_are_uniform_over_frames_and_reproducible(store):
    draw = lambda seed: ClipSampler(
        store, batch_size=20000, horizon=17, generator=torch.Generator().manual_seed(seed)
    ).sample_starts()
    starts = draw(0)
    assert torch.equal(starts, draw(0)) and not torch.equal(starts, draw(1))
    counts = torch.bincount(starts, minlength=store.num_frames).float()
    expected = 20000 / store.num_frames  # 215 per frame; SliceSampler's per-episode draw gives 10-frame episodes 4x
    assert counts.min() > 0.7 * expected and counts.max() < 1.3 * expected
    per_episode = torch.tensor([counts[e.start : e.start + e.length].sum() for e in store.meta.episodes])
    torch.testing.assert_close(per_episode / 20000, torch.tensor(LENGTHS) / sum(LENGTHS), atol=0.015, rtol=0)


def test_episode_selection_keeps_other_episodes_out(store):
    sampler = ClipSampler(
        store, batch_size=2000, horizon=9, episodes=[0, 2], generator=torch.Generator().manual_seed(0)
    )
    assert set(sampler.sample()[keys.EPISODE].tolist()) == {0, 2}
    assert sampler.starts.tolist() == list(range(0, 40)) + list(range(58, 83))
    with pytest.raises(StoreError, match="not in the store"):
        ClipSampler(store, episodes=[0, 7])
    with pytest.raises(ValueError, match="empty"):
        ClipSampler(store, episodes=[])


def test_window_starts_follow_the_stride_to_the_episode_end(store):
    assert window_starts(store, [1, 3], stride=4).tolist() == [40, 44, 48, 52, 56, 83, 87, 91]
    assert window_starts(store).numel() == store.num_frames


def test_split_is_deterministic_evenly_spread_and_stable_when_the_store_grows(tmp_path, make_episode):
    s = EpisodeStore.create(tmp_path / "g", StoreMeta(resolution=8, control_mode="pd_ee_delta_pose", max_frames=400))
    s.append_episode(make_episode(3, resolution=8), task="PickCube-v1")
    assert split_episodes(s) == ([0], [])  # one episode: nothing to hold out
    s.append_episode(make_episode(3, resolution=8), task="PickCube-v1")
    assert split_episodes(s) == ([0], [1])  # too small for 10%: the last one
    for _ in range(28):
        s.append_episode(make_episode(3, resolution=8), task="PickCube-v1")
    train, held = split_episodes(s, 0.1)
    assert held == [9, 19, 29] and train == [i for i in range(30) if i not in held]
    assert split_episodes(s, 0.25)[1] == [3, 7, 11, 15, 19, 23, 27] and split_episodes(s, 0.1) == (train, held)
    s.append_episode(make_episode(3, resolution=8), task="PickCube-v1")
    assert split_episodes(s, 0.1)[1] == held  # appending moves nothing between the sides
    with pytest.raises(ValueError, match="holdout_fraction"):
        split_episodes(s, 1.0)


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


@pytest.mark.parametrize(
    "frames,expected",
    [(2, [0, 0, 16, 16, 16]), (5, [0, 5, 9, 13, 16]), (9, list(range(0, 17, 2))), (17, list(range(17)))],
)
def test_paper_frame_index_strategies(frames, expected):
    assert frame_offsets(17, frames) == expected


def test_strategy_selects_those_frames_and_pads_past_the_end(store):
    sampler = ClipSampler(store, batch_size=32, horizon=17, frames=5)
    b = sampler.gather(torch.tensor([3, 30]))  # episode 0 (40 frames): steps 3 and 30
    for i, s in enumerate((3, 30)):
        pixels, mask = expected_window(store, 0, s, (0, 5, 9, 13, 16))
        assert torch.equal(b[keys.CLIP_PIXELS][i], pixels) and torch.equal(b[keys.CLIP_MASK][i], mask)
    assert b[keys.CLIP_MASK][1].tolist() == [True, True, True, False, False]  # 30+13, 30+16 are past frame 39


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


def test_empty_store_is_a_clear_error(tmp_path):
    empty = EpisodeStore.create(tmp_path / "e", StoreMeta(resolution=8, control_mode="pd_ee_delta_pose", max_frames=10))
    with pytest.raises(StoreError, match="no episodes"):
        ClipSampler(empty)
