import pytest
import torch

from fvla_rl import keys
from fvla_rl.models.latent_cache import LatentCache, enumerate_windows, window_id
from fvla_rl.models.tokenizer import build_tokenizer


@pytest.fixture(scope="module")
def tokenizer():
    torch.manual_seed(0)
    return build_tokenizer("compact", clip_frames=5, allow_random=True, base_dim=8, decoder_base_dim=8)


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
    other = build_tokenizer("compact", clip_frames=5, allow_random=True, base_dim=8, decoder_base_dim=8)
    stale = LatentCache(tmp_path, other.fingerprint())
    assert not stale.exists
    with pytest.raises(ValueError, match="fingerprint"):
        stale.build(batches(1), tokenizer)
    stale.build(batches(1), other)
    assert len(stale.prune_stale()) == 1 and not LatentCache(tmp_path, tokenizer.fingerprint()).exists


def test_unknown_window_id_is_a_clear_error(tokenizer, tmp_path):
    cache = LatentCache(tmp_path, tokenizer.fingerprint())
    cache.build(batches(1), tokenizer)
    with pytest.raises(KeyError, match="not in the latent cache"):
        cache.get(torch.tensor([999]))


def test_windows_follow_the_stride_and_stay_inside_episodes():
    ids = enumerate_windows([20, 10, 17], clip_frames=17, stride=2)
    assert ids.tolist() == [window_id(0, s).item() for s in (0, 2)] + [window_id(2, 0).item()]


def test_store_cache_serves_the_tokens_of_the_sampled_windows(tmp_path, make_episode, tokenizer):
    from fvla_rl.data.clips import ClipSampler
    from fvla_rl.data.store import EpisodeStore, StoreMeta
    from fvla_rl.models.latent_cache import CachedClipSampler, build_store_cache, store_window_starts

    s = EpisodeStore.create(tmp_path / "s", StoreMeta(resolution=16, control_mode="pd_ee_delta_pose", max_frames=100))
    for i, length in enumerate([9, 7]):
        s.append_episode(make_episode(length, resolution=16, seed=i), task="PickCube-v1", instruction="pick", seed=i)
    store = EpisodeStore.open(tmp_path / "s")
    pix = ClipSampler(store, batch_size=4, horizon=5, chunk=4, generator=torch.Generator().manual_seed(0))
    assert store_window_starts(store, 5, 2).tolist() == [0, 2, 4, 9, 11]
    cache = build_store_cache(store, pix, tokenizer, stride=2, batch_size=3, dtype=torch.float32)
    assert len(cache) == 5 and cache.path.parent == store.path / "latents"
    sampler = CachedClipSampler(ClipSampler(store, batch_size=4, horizon=5, chunk=4, pixels=False, generator=torch.Generator().manual_seed(0)), cache, store, stride=2)
    td = sampler.sample()
    assert keys.CLIP_PIXELS not in td.keys()
    starts = sampler.snap(torch.tensor([1, 3, 10, 11]))
    assert starts.tolist() == [0, 2, 9, 11]
    tokens, _ = tokenizer(pix.gather(starts)[keys.CLIP_PIXELS])
    torch.testing.assert_close(cache.get(starts)[keys.CLIP_TOKENS], tokens)
    assert td[keys.CLIP_TOKENS].shape == (4, 4, 48)  # 2 views x 2 latent frames x 1x1
