"""Smoke test of the `tokenizer` stage: its real entry point on a small structured store (32x32, 5-frame
clips, compact widths 8). Synthetic frames rather than a collected store: collecting takes minutes; the
smooth gradients and moving squares are learnable in a few dozen steps, so the PSNR check means something."""

import json

import pytest
import torch

from fvla_rl import keys
from fvla_rl.data.clips import ClipSampler
from fvla_rl.data.store import EpisodeStore, StoreError, StoreMeta
from fvla_rl.data.latents import CachedClipSampler, LatentCache
from fvla_rl.models.tokenizer import TokenizerConfig, build_tokenizer
from fvla_rl.stages.tokenizer import TokenizerStageConfig, tokenizer_stage
from tests.conftest import synthetic_episode

R, LENGTH, EPISODES = 32, 14, 5


def moving_squares(length: int, seed: int) -> torch.Tensor:
    """``[L, 2, 3, R, R]`` uint8: a colour gradient per view with an 8x8 square moving across it."""
    g = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(torch.linspace(0, 1, R), torch.linspace(0, 1, R), indexing="ij")
    frames = torch.zeros(length, 2, 3, R, R)
    for v in range(2):
        c0, c1, sq = torch.rand(3, 1, 1, generator=g), torch.rand(3, 1, 1, generator=g), torch.rand(3, generator=g)
        x0, y0 = torch.randint(0, R - 8, (2,), generator=g).tolist()
        for t in range(length):
            img = c0 * xx + c1 * (1 - yy)
            x, y = (x0 + t) % (R - 8), (y0 + t // 2) % (R - 8)
            img[:, y : y + 8, x : x + 8] = sq[:, None, None]
            frames[t, v] = img
    return (frames.clamp(0, 1) * 255).to(torch.uint8)


def make_store(path) -> EpisodeStore:
    store = EpisodeStore.create(path, StoreMeta(resolution=R, control_mode="pd_ee_delta_pose", max_frames=200))
    for i in range(EPISODES):
        ep = synthetic_episode(LENGTH, resolution=R, seed=i)
        ep.set(keys.PIXELS, moving_squares(LENGTH, seed=i))
        store.append_episode(ep, task="PickCube-v1", instruction="pick up the cube", seed=i)
    return store


def tiny(store, **kw) -> TokenizerStageConfig:
    base = dict(
        store=str(store),
        horizon=5,
        fit_frames=None,
        steps=40,
        batch_size=2,
        lr=3e-3,
        base_dim=8,
        decoder_base_dim=8,
        eval_clips=2,
        cache_stride=2,
        cache_batch_size=8,
        cache_dtype="float32",
        progress=False,
        threads=0,
    )
    return TokenizerStageConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    path = tmp_path_factory.mktemp("tok") / "store"
    make_store(path)
    return tokenizer_stage(tiny(path))


def test_fitted_tokenizer_loads_through_the_wan22_path_with_identical_latents(fitted):
    clip = ClipSampler(
        EpisodeStore.open(fitted.out.parent.parent), batch_size=3, horizon=5, generator=torch.Generator().manual_seed(0)
    ).sample()[keys.CLIP_PIXELS]
    as_wan = build_tokenizer(
        TokenizerConfig("wan2.2", pretrained_path=str(fitted.out), clip_frames=5)
    )  # the paper preset's loader
    as_compact = build_tokenizer(TokenizerConfig("compact", pretrained_path=str(fitted.out), clip_frames=5))
    for tok in (as_wan, as_compact):
        torch.testing.assert_close(tok(clip), fitted.tokenizer(clip), rtol=0, atol=0)
    assert fitted.cache.fingerprint.startswith(as_wan.fingerprint())


def test_fit_report_holds_psnr_and_held_out_psnr_improves(fitted):
    report = json.loads((fitted.out / "fit_report.json").read_text())
    assert fitted.fitted and report["steps"] == 40 and report["store_frames"] == EPISODES * LENGTH
    assert report["machine"]["torch_threads"] == report["torch_threads"]  # where the fit ran (fvla_rl.machine)
    assert (
        report["held_out_episodes"] == [3] and 3 not in report["train_episodes"]
    )  # every 4th id (split_episodes, 0.25)
    # measured 8.9 -> 11.9 dB held out (train 15.7 dB): four training episodes generalise only coarsely
    assert report["psnr_held_out_db"] > report["psnr_held_out_before_db"] + 1.5, report
    assert report["psnr_train_db"] > report["psnr_held_out_before_db"]
    import cv2

    for png in ("recon.png", "loss.png"):
        img = cv2.imread(str(fitted.out / png))
        assert img is not None and img.shape[0] > 64, png
    assert len((fitted.out / "metrics.jsonl").read_text().splitlines()) == 41  # 40 steps + the eval line


def test_cached_clip_sampler_returns_the_tokens_of_the_sampled_windows(fitted):
    store = EpisodeStore.open(fitted.out.parent.parent)
    assert fitted.cache.path.parent == store.path / "latents" and len(fitted.cache) == EPISODES * 7  # starts 0,2,..,12
    cached = CachedClipSampler(
        ClipSampler(store, batch_size=3, horizon=5, pixels=False, generator=torch.Generator().manual_seed(1)),
        fitted.cache,
        store,
    )
    batch = cached.sample()
    # 2 views x 2 latent frames x (32/16)^2 = 16 tokens of 48 channels; first-frame target: 2 x 1 x 4 = 8
    assert batch[keys.CLIP_TOKENS].shape == (3, 16, 48) and batch[keys.RECON_TARGET].shape == (3, 8, 48)
    starts = torch.tensor([store.meta.episodes[e].start for e in batch[keys.EPISODE].tolist()]) + batch[keys.STEP]
    pixels = ClipSampler(store, batch_size=3, horizon=5).gather(starts)[keys.CLIP_PIXELS]
    tokens, target = fitted.tokenizer(pixels)
    torch.testing.assert_close(batch[keys.CLIP_TOKENS], tokens, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(batch[keys.RECON_TARGET], target, atol=1e-4, rtol=1e-4)


def test_rerun_reuses_the_fit_and_a_changed_fit_replaces_the_cache(tmp_path):
    make_store(tmp_path / "store")
    first = tokenizer_stage(tiny(tmp_path / "store", steps=3))
    weights = first.out / "diffusion_pytorch_model.safetensors"
    mtime = weights.stat().st_mtime_ns
    again = tokenizer_stage(tiny(tmp_path / "store", steps=3))
    assert not again.fitted and not again.cache_built and weights.stat().st_mtime_ns == mtime
    assert again.cache.path == first.cache.path
    # a finer stride than the cache holds rebuilds it (it used to return the stride-2 cache, then fail in the sampler)
    fine = tokenizer_stage(tiny(tmp_path / "store", steps=3, cache_stride=1))
    assert fine.cache_built and len(fine.cache) == EPISODES * LENGTH and fine.cache.info["stride"] == 1
    assert not tokenizer_stage(tiny(tmp_path / "store", steps=3, cache_stride=2)).cache_built  # stride 1 serves 2
    changed = tokenizer_stage(tiny(tmp_path / "store", steps=3, seed=1))
    assert changed.fitted and changed.cache_built and changed.cache.fingerprint != first.cache.fingerprint
    assert not first.cache.path.exists() and changed.cache.path.exists()  # the replaced tokenizer's cache is gone
    assert not LatentCache(first.cache.root, first.cache.fingerprint).exists
    # another tokenizer option (the Table 13 last-frame target) keeps the weights but changes the cache key
    last = tokenizer_stage(tiny(tmp_path / "store", steps=3, seed=1, recon_frame="last"))
    assert not last.fitted and last.cache.fingerprint != changed.cache.fingerprint
    assert changed.cache.path.exists()  # same weights: the first-frame cache stays valid


def test_clear_errors(tmp_path):
    with pytest.raises(StoreError, match="no episode store"):
        tokenizer_stage(tiny(tmp_path / "nowhere"))
    make_store(tmp_path / "store")
    with pytest.raises(FileNotFoundError, match="huggingface-cli download"):
        tokenizer_stage(tiny(tmp_path / "store", preset="wan2.2", pretrained_path=str(tmp_path / "no_weights")))
    with pytest.raises(ValueError, match="4N\\+1"):
        tiny(tmp_path / "store", fit_frames=4)


def test_config_composes_with_hydra():
    from tests.test_config import compose_stage

    cfg = compose_stage("tokenizer", ["store=/tmp/s", "steps=7", "frames=9"])
    assert (cfg.steps, cfg.frames, cfg.horizon, cfg.preset) == (7, 9, 17, "compact")


def test_wan22_preset_loads_pretrained_weights_evaluates_and_shares_the_cache(fitted, tmp_path):
    """preset=wan2.2 with a save_pretrained directory (here the fitted compact one: same loader) fits nothing."""
    res = tokenizer_stage(
        tiny(fitted.out.parent.parent, preset="wan2.2", pretrained_path=str(fitted.out), out=str(tmp_path / "wan"))
    )
    report = json.loads((tmp_path / "wan" / "eval_report.json").read_text())
    assert not res.fitted and (tmp_path / "wan" / "recon.png").exists()
    assert report["psnr_held_out_db"] == pytest.approx(fitted.report["psnr_held_out_db"], abs=1e-2)
    assert res.cache.path == fitted.cache.path and not res.cache_built  # same weights and options: same cache


def test_probe_section_says_why_a_store_without_state_is_not_probed(fitted):
    assert "no 'privileged_state'" in fitted.report["probe"]["skipped"]
    assert json.loads((fitted.out / "fit_report.json").read_text())["probe"] == fitted.report["probe"]
