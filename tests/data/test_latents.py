import pytest
import torch

from fvla_rl import keys
from fvla_rl.data.clips import ClipSampler
from fvla_rl.data.latents import CachedClipSampler, LatentCache, build_store_cache, prune_replaced_caches
from fvla_rl.data.store import EpisodeStore, StoreMeta
from fvla_rl.models.tokenizer import TokenizerConfig, build_tokenizer


@pytest.fixture(scope="module")
def tokenizer():
    torch.manual_seed(0)
    return build_tokenizer(TokenizerConfig("compact", clip_frames=5, allow_random=True, base_dim=8, decoder_base_dim=8))


def batches(n_batches=3, b=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    out = []
    for i in range(n_batches):
        ids = torch.arange(i * b, (i + 1) * b) * 7
        out.append((ids, torch.randint(0, 256, (b, 5, 2, 3, 32, 32), dtype=torch.uint8, generator=g)))
    return out


def test_cache_returns_the_tokens_the_tokenizer_computes(tokenizer, tmp_path):
    data = batches()
    cache = LatentCache(tmp_path, tokenizer.fingerprint(), dtype=torch.float32)
    assert not cache.exists
    assert cache.build(data, tokenizer, shard_size=3) == 6
    got = cache.get(torch.tensor([35, 0, 14]))
    tokens, target = tokenizer(torch.cat([data[2][1][1:], data[0][1][:1], data[1][1][:1]]))
    torch.testing.assert_close(got[keys.CLIP_TOKENS], tokens)
    torch.testing.assert_close(got[keys.RECON_TARGET], target)


def test_float16_cache_is_close_and_reopens_from_disk(tokenizer, tmp_path):
    data = batches(1)
    LatentCache(tmp_path, tokenizer.fingerprint()).build(data, tokenizer)
    reopened = LatentCache(tmp_path, tokenizer.fingerprint())
    assert reopened.exists and len(reopened) == 2 and 7 in reopened
    tokens, _ = tokenizer(data[0][1])
    torch.testing.assert_close(reopened.get(data[0][0])[keys.CLIP_TOKENS], tokens, atol=2e-3, rtol=2e-3)


def test_changed_tokenizer_invalidates_the_cache(tokenizer, tmp_path):
    LatentCache(tmp_path, tokenizer.fingerprint()).build(batches(1), tokenizer)
    torch.manual_seed(1)
    other = build_tokenizer(
        TokenizerConfig("compact", clip_frames=5, allow_random=True, base_dim=8, decoder_base_dim=8)
    )
    stale = LatentCache(tmp_path, other.fingerprint())
    assert not stale.exists
    with pytest.raises(ValueError, match="fingerprint"):
        stale.build(batches(1), tokenizer)
    stale.build(batches(1), other)
    assert (
        stale.exists and LatentCache(tmp_path, tokenizer.fingerprint()).exists
    )  # nothing deleted behind the caller's back


def test_unknown_window_id_is_a_clear_error(tokenizer, tmp_path):
    cache = LatentCache(tmp_path, tokenizer.fingerprint())
    cache.build(batches(1), tokenizer, info={"stride": 4})
    with pytest.raises(KeyError, match="not in the latent cache .*built with cache_stride=4"):
        cache.get(torch.tensor([999]))


@pytest.fixture
def store(tmp_path, make_episode):
    s = EpisodeStore.create(tmp_path / "s", StoreMeta(resolution=16, control_mode="pd_ee_delta_pose", max_frames=100))
    for i, length in enumerate([9, 3]):  # the 3-frame episode is shorter than the 5-frame horizon
        s.append_episode(make_episode(length, resolution=16, seed=i), task="PickCube-v1", instruction="pick", seed=i)
    return EpisodeStore.open(tmp_path / "s")


def pixel_sampler(store):
    return ClipSampler(store, batch_size=4, horizon=5, chunk=4, generator=torch.Generator().manual_seed(0))


def test_store_cache_holds_every_stride_start_to_the_episode_end(store, tokenizer):
    pix = pixel_sampler(store)
    cache, built = build_store_cache(store, pix, tokenizer, stride=2, batch_size=3, dtype=torch.float32)
    assert built and cache.path.parent == store.path / "latents"
    assert sorted(cache.index) == [0, 2, 4, 6, 8, 9, 11]  # episode 0: 0..8 step 2, episode 1 (rows 9..11): 9, 11
    assert cache.info["stride"] == 2 and cache.info["store_frames"] == 12
    ends = torch.tensor([8, 11])  # windows from each episode's last frame: padded with it
    tokens, target = tokenizer(pix.gather(ends)[keys.CLIP_PIXELS])
    torch.testing.assert_close(cache.get(ends)[keys.CLIP_TOKENS], tokens)
    torch.testing.assert_close(cache.get(ends)[keys.RECON_TARGET], target)


def test_store_cache_is_reused_only_when_it_covers_the_requested_stride(store, tokenizer):
    pix = pixel_sampler(store)
    coarse, built = build_store_cache(store, pix, tokenizer, stride=4, dtype=torch.float32)
    assert built and len(coarse) == 4  # 0, 4, 8 and 9
    fine, built = build_store_cache(store, pix, tokenizer, stride=1, dtype=torch.float32)
    assert built and len(fine) == 12 and fine.path == coarse.path  # stride 1 asked: the stride-4 cache is rebuilt
    again, built = build_store_cache(store, pix, tokenizer, stride=2, dtype=torch.float32)
    assert not built and len(again) == 12  # a stride-1 cache serves stride 2
    half, built = build_store_cache(store, pix, tokenizer, stride=2, dtype=torch.float16)
    assert built and half.meta["dtype"] == "float16"  # another dtype is rebuilt


def test_cached_sampler_serves_the_tokens_of_snapped_windows(store, tokenizer):
    pix = pixel_sampler(store)
    cache, _ = build_store_cache(store, pix, tokenizer, stride=2, batch_size=3, dtype=torch.float32)
    sampler = CachedClipSampler(
        ClipSampler(store, batch_size=64, horizon=5, chunk=4, pixels=False, generator=torch.Generator().manual_seed(0)),
        cache,
        store,
    )
    assert sampler.stride == 2  # read from the cache
    td = sampler.sample()
    assert keys.CLIP_PIXELS not in td.keys() and td[keys.CLIP_TOKENS].shape == (
        64,
        4,
        48,
    )  # 2 views x 2 latent frames x 1x1
    assert set(td[keys.STEP].tolist()) == {0, 2, 4, 6, 8}  # steps on the grid of both episodes
    assert sampler.snap(torch.tensor([1, 3, 10, 11, 8])).tolist() == [0, 2, 9, 11, 8]
    starts = torch.tensor([store.meta.episodes[e].start for e in td[keys.EPISODE].tolist()]) + td[keys.STEP]
    tokens, _ = tokenizer(pix.gather(starts)[keys.CLIP_PIXELS])
    torch.testing.assert_close(td[keys.CLIP_TOKENS], tokens)
    assert torch.equal(td[keys.CLIP_MASK], pix.gather(starts)[keys.CLIP_MASK])
    held = CachedClipSampler(ClipSampler(store, batch_size=64, horizon=5, pixels=False, episodes=[1]), cache, store)
    assert set(held.sample()[keys.EPISODE].tolist()) == {1}


def test_cached_sampler_names_the_stride_and_the_rebuild_command_when_windows_are_missing(store, tokenizer):
    cache, _ = build_store_cache(store, pixel_sampler(store), tokenizer, stride=4, dtype=torch.float32)
    with pytest.raises(
        KeyError,
        match=f"built with cache_stride=4 .* lacks 8 of the 12 windows .* "
        f"`fvla tokenizer store={store.path} cache_stride=1`",
    ):
        CachedClipSampler(ClipSampler(store, horizon=5, pixels=False), cache, store, stride=1)


def test_prune_removes_only_caches_of_replaced_weights_from_the_same_directory(store, tokenizer):
    pix = pixel_sampler(store)
    old, _ = build_store_cache(store, pix, tokenizer, stride=4, info={"tokenizer_dir": "/tok/a"})
    torch.manual_seed(1)
    refit = build_tokenizer(
        TokenizerConfig("compact", clip_frames=5, allow_random=True, base_dim=8, decoder_base_dim=8)
    )
    other_dir, _ = build_store_cache(store, pix, refit, stride=4, info={"tokenizer_dir": "/tok/b"})
    new, built = build_store_cache(store, pix, refit, stride=4, info={"tokenizer_dir": "/tok/a"})
    assert not built and new.path == other_dir.path  # same weights and options: one cache (its info names /tok/b)
    last = ClipSampler(store, horizon=5, frames=2)  # another frame strategy of the refit weights: another cache
    kept, _ = build_store_cache(store, last, refit, stride=4, info={"tokenizer_dir": "/tok/a"})
    assert prune_replaced_caches(kept) == [old.path] and not old.exists and new.exists and kept.exists
