import pytest
import torch

from fvla_rl.models.tokenizer import TokenizerConfig, VideoTokenizer, build_tokenizer
from fvla_rl.models.tokenizer_fit import fit_compact_vae


def _smooth_clips(frames, side, batch=1):
    """Colour gradients that drift over time: learnable in a few steps."""
    g = torch.Generator().manual_seed(0)
    yy, xx = torch.meshgrid(torch.linspace(0, 1, side), torch.linspace(0, 1, side), indexing="ij")
    while True:
        c = torch.rand(batch, 1, 2, 3, 1, 1, generator=g)
        shift = torch.arange(frames).view(1, frames, 1, 1, 1, 1) * 0.05
        yield ((c * xx + (1 - c) * yy + shift).clamp(0, 1) * 255).to(torch.uint8)


def test_fit_compact_vae_saves_a_vae_the_tokenizer_loads(tmp_path):
    res = fit_compact_vae(_smooth_clips(1, 16), steps=2, base_dim=8, decoder_base_dim=8, eval_batches=1, save_dir=tmp_path)
    assert len(res.losses) == 2 and not (tmp_path / "fit_report.json").exists()  # the stage writes reports
    tok = build_tokenizer(TokenizerConfig("compact", pretrained_path=str(tmp_path), clip_frames=1))
    assert tok.vae.config.latents_std != [1.0] * 48  # fitted statistics travel with the weights
    clip = next(_smooth_clips(1, 16))
    # the fitted std can be small, which amplifies float summation-order noise: compare loosely
    torch.testing.assert_close(tok(clip), VideoTokenizer(res.vae, clip_frames=1)(clip), atol=1e-3, rtol=1e-3)


@pytest.mark.slow
def test_fit_compact_vae_improves_psnr(tmp_path):
    res = fit_compact_vae(_smooth_clips(5, 32, 2), steps=25, lr=2e-3, base_dim=8, decoder_base_dim=8, eval_batches=1, save_dir=tmp_path)
    assert res.psnr > res.psnr_before + 3
