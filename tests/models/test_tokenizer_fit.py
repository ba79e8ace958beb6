"""Fitting the compact VAE: what it saves, that it learns, and its levers (LR schedule, object-weighted loss)."""

import pytest
import torch

from fvla_rl.models.tokenizer import TokenizerConfig, VideoTokenizer, build_tokenizer
from fvla_rl.models.tokenizer_fit import fit_compact_vae, lr_factor, object_weights


def _smooth_clips(frames, side, batch=1):
    """Colour gradients that drift over time: learnable in a few steps."""
    g = torch.Generator().manual_seed(0)
    yy, xx = torch.meshgrid(torch.linspace(0, 1, side), torch.linspace(0, 1, side), indexing="ij")
    while True:
        c = torch.rand(batch, 1, 2, 3, 1, 1, generator=g)
        shift = torch.arange(frames).view(1, frames, 1, 1, 1, 1) * 0.05
        yield ((c * xx + (1 - c) * yy + shift).clamp(0, 1) * 255).to(torch.uint8)


def test_fit_compact_vae_saves_a_vae_the_tokenizer_loads(tmp_path):
    res = fit_compact_vae(
        _smooth_clips(1, 16), steps=2, base_dim=8, decoder_base_dim=8, eval_batches=1, save_dir=tmp_path
    )
    assert len(res.losses) == 2 and not (tmp_path / "fit_report.json").exists()  # the stage writes reports
    tok = build_tokenizer(TokenizerConfig("compact", pretrained_path=str(tmp_path), clip_frames=1))
    assert tok.vae.config.latents_std != [1.0] * 48  # fitted statistics travel with the weights
    clip = next(_smooth_clips(1, 16))
    # the fitted std can be small, which amplifies float summation-order noise: compare loosely
    torch.testing.assert_close(tok(clip), VideoTokenizer(res.vae, clip_frames=1)(clip), atol=1e-3, rtol=1e-3)


@pytest.mark.slow
def test_fit_compact_vae_improves_psnr(tmp_path):
    res = fit_compact_vae(
        _smooth_clips(5, 32, 2), steps=25, lr=2e-3, base_dim=8, decoder_base_dim=8, eval_batches=1, save_dir=tmp_path
    )
    assert res.psnr > res.psnr_before + 3


def test_cosine_schedule_warms_up_then_decays_to_five_percent():
    f = lr_factor("cosine", steps=100, warmup_steps=10)
    assert f(0) == pytest.approx(0.1) and f(9) == pytest.approx(1.0)
    assert f(10) == pytest.approx(1.0) and f(55) == pytest.approx(0.525)
    assert f(100) == pytest.approx(0.05) and f(500) == pytest.approx(0.05)
    assert lr_factor("constant", 100)(73) == 1.0
    with pytest.raises(ValueError, match="constant' or 'cosine"):
        lr_factor("linear", 100)


def test_object_weights_mark_what_differs_from_the_batch_background():
    b, v, t, r = 4, 2, 5, 16
    video = torch.full((b, v, 3, t, r, r), -0.5)
    video[1, 0, :, 2, 5:8, 5:8] = 0.9  # an object in clip 1, view 0, frame 2
    w = object_weights(video.reshape(b * v, 3, t, r, r), b, weight=4.0)
    assert w.shape == (b * v, 1, t, r, r)
    w = w.reshape(b, v, t, r, r)
    assert torch.all(w[1, 0, 2, 4:9, 4:9] == 5.0)  # the object, dilated by one pixel
    assert w[1, 0, 2].sum() == r * r + 4.0 * 25
    assert torch.all(w[0] == 1.0) and torch.all(w[:, 1] == 1.0)  # background everywhere else
