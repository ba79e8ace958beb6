"""Mixtures of episode stores (fvla_rl/data/mixture.py): the weights take effect, draws are reproducible from the
generator's state, each sample says its store, incompatible stores are refused, one store is the plain source."""

import math

import pytest
import torch

from fvla_rl import keys
from fvla_rl.data.clips import ClipSampler, split_episodes
from fvla_rl.data.mixture import MixtureSource, StoreMixture, StoreSpec, store_specs
from fvla_rl.data.store import EpisodeStore, StoreError, StoreMeta
from tests.conftest import synthetic_episode

OFFSET_B = 1000.0  # store B's actions are A's + 1000, so a sample's actions tell its store


def make_store(path, resolution=16, action_dim=7, offset=0.0, proprio_dim=18, episodes=4, length=9, task="PickCube-v1"):
    store = EpisodeStore.create(path, StoreMeta(resolution=resolution, control_mode="pd_ee_delta_pose", max_frames=200))
    for i in range(episodes):
        ep = synthetic_episode(length, resolution=resolution, action_dim=action_dim, seed=i)
        ep.set(keys.ACTION, ep[keys.ACTION] + offset)
        ep.set(keys.PROPRIO, torch.randn(length, proprio_dim))
        store.append_episode(ep, task=task, instruction="pick up the cube", seed=i)
    return EpisodeStore.open(path)


@pytest.fixture(scope="module")
def two(tmp_path_factory):
    root = tmp_path_factory.mktemp("mix")
    make_store(root / "a")
    make_store(root / "b", offset=OFFSET_B, proprio_dim=8, task="pick_up_the_red_cube")
    return root / "a", root / "b"


def mixture(two, weights=(0.7, 0.3), batch=64, seed=0):
    mix = StoreMixture.open([StoreSpec(str(p), w) for p, w in zip(two, weights)], holdout_fraction=0.25)
    return mix, mix.clip_source(None, "train", batch, 5, None, "none", torch.Generator().manual_seed(seed))


def test_store_fractions_match_the_weights_within_a_binomial_tolerance(two):
    mix, src = mixture(two, weights=(7, 3))  # relative weights: 7:3 is 0.7 / 0.3
    assert isinstance(src, MixtureSource) and mix.weights == pytest.approx([0.7, 0.3])
    draws, batch = 200, 64
    from_b = 0
    for _ in range(draws):
        td = src.sample()
        assert td.batch_size == (batch,)
        is_b = td[keys.STORE_INDEX] == 1
        # every sample's actions are its own store's (B's are offset), so store_index is the truth
        first = td[keys.ACTION_CHUNK][:, 0, 0]
        assert bool(((first > OFFSET_B / 2) == is_b).all())
        from_b += int(is_b.sum())
    n = draws * batch
    sigma = math.sqrt(0.3 * 0.7 / n)  # 0.0040 for 12,800 samples
    assert abs(from_b / n - 0.3) < 4 * sigma, (from_b / n, sigma)  # 4 sigma: a false failure about once in 16,000 runs
    assert src.counts.tolist() == [n - from_b, from_b]
    frac = src.take_fractions()
    assert frac == {"train/mix_a": (n - from_b) / n, "train/mix_b": from_b / n} and src.take_fractions() == {}


def test_the_generator_state_alone_replays_the_mixture(two):
    _, src = mixture(two)
    for _ in range(3):
        src.sample()
    state = src.generator.get_state()  # what a checkpoint saves as "sampler"
    want = [src.sample() for _ in range(4)]
    _, again = mixture(two, seed=123)
    again.generator.set_state(state)
    for w, g in zip(want, (again.sample() for _ in range(4))):
        assert torch.equal(w[keys.STORE_INDEX], g[keys.STORE_INDEX])
        assert torch.equal(w[keys.ACTION_CHUNK], g[keys.ACTION_CHUNK]) and torch.equal(w[keys.STEP], g[keys.STEP])


def test_each_store_draws_from_its_own_training_episodes(two):
    mix, src = mixture(two)
    held = [set(h) for _, h in mix.splits]
    assert all(held)
    for _ in range(30):
        td = src.sample()
        for i in (0, 1):
            eps = set(td[keys.EPISODE][td[keys.STORE_INDEX] == i].tolist())
            assert not eps & held[i]
    rec = mix.split_record()
    assert [s["name"] for s in rec["stores"]] == ["a", "b"] and rec["stores"][1]["held_out_episodes"] == sorted(held[1])


def test_proprio_of_different_dims_is_left_out_of_mixture_batches(two):
    _, src = mixture(two)
    assert keys.PROPRIO not in src.sample().keys()


def test_one_store_is_the_plain_clip_sampler_with_the_same_draws(two):
    mix = StoreMixture.open(store_specs(str(two[0]), []), holdout_fraction=0.25)
    src = mix.clip_source(None, "train", 8, 5, None, "none", torch.Generator().manual_seed(0))
    store = EpisodeStore.open(two[0])
    plain = ClipSampler(
        store,
        batch_size=8,
        horizon=5,
        pixels=False,
        generator=torch.Generator().manual_seed(0),
        episodes=split_episodes(store, 0.25)[0],
    )
    assert type(src) is ClipSampler
    a, b = src.sample(), plain.sample()
    assert keys.STORE_INDEX not in a.keys() and torch.equal(a[keys.ACTION_CHUNK], b[keys.ACTION_CHUNK])
    assert mix.split_record() == {"train_episodes": plain.episodes, "held_out_episodes": split_episodes(store, 0.25)[1]}


@pytest.mark.parametrize(
    "kw, says", [(dict(resolution=32), "resolution 16 vs 32"), (dict(action_dim=6), "action_dim 7 vs 6")]
)
def test_stores_of_another_geometry_are_refused_saying_what_differs(two, tmp_path, kw, says):
    make_store(tmp_path / "other", **kw)
    with pytest.raises(StoreError, match=says) as e:
        StoreMixture.open([StoreSpec(str(two[0])), StoreSpec(str(tmp_path / "other"))], 0.25)
    assert "To fix" in str(e.value)


def test_bad_weights_and_repeated_stores_are_refused(two):
    with pytest.raises(ValueError, match="positive number"):
        StoreSpec(str(two[0]), 0.0)
    with pytest.raises(ValueError, match="positive number"):
        StoreSpec(str(two[0]), float("nan"))
    with pytest.raises(ValueError, match="more than once"):
        store_specs("ignored", [{"path": str(two[0])}, {"path": str(two[0]) + "/", "weight": 2}])


def test_a_missing_store_is_refused_naming_it(tmp_path):
    with pytest.raises(StoreError, match="nowhere"):
        StoreMixture.open([StoreSpec(str(tmp_path / "nowhere"))], 0.25)
