"""Fitting the compact tokenizer on an episode store's frames, and measuring reconstructions.

The ``compact`` preset of :mod:`fvla_rl.models.tokenizer` has the Wan2.2 VAE geometry with small
widths; :func:`fit_compact_vae` fits it on uint8 clips ``[B, T, V, 3, R, R]`` and returns a
:class:`FitResult` (the caller writes reports). :func:`make_train_clips` / :func:`make_eval_clips`
draw those clips through a :class:`fvla_rl.data.clips.ClipSampler` (passed in).
:func:`reconstruction_psnr` and :func:`reconstruct` measure and show what a VAE keeps.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Iterable, Iterator, Literal

import torch
from torch import nn

from fvla_rl import keys
from fvla_rl.models.tokenizer import VideoTokenizer, _import_wan, check_clip_frames, wan_vae_config
from fvla_rl.schedules import warmup_cosine

if TYPE_CHECKING:  # annotations only: models import no data code at run time
    from fvla_rl.data.clips import ClipSampler


@dataclass
class FitResult:
    vae: nn.Module
    psnr: float  # dB on [0, 1] pixels, over the last ``eval_batches`` clips, after fitting
    psnr_before: float
    losses: list[float] = field(default_factory=list)


def _clips_to_video(clip_pixels: torch.Tensor) -> torch.Tensor:
    """``[B, T, V, 3, R, R] uint8 -> [B*V, 3, T, R, R]`` in [-1, 1]."""
    b, t, v = clip_pixels.shape[:3]
    return VideoTokenizer.to_unit_range(
        clip_pixels.permute(0, 2, 3, 1, 4, 5).reshape(b * v, 3, t, *clip_pixels.shape[-2:])
    )


@torch.no_grad()
def reconstruct(vae: nn.Module, clip_pixels: torch.Tensor) -> torch.Tensor:
    """decode(encode(x)) of uint8 clips: ``[B, T, V, 3, R, R] -> [B, T, V, 3, R, R]`` uint8 (for looking at)."""
    b, t, v = clip_pixels.shape[:3]
    vae.eval()
    x = _clips_to_video(clip_pixels)  # [B*V, 3, T, R, R]
    rec = vae.decode(vae.encode(x).latent_dist.mode()).sample.clamp(-1, 1)
    rec = ((rec + 1) * 127.5).round().to(torch.uint8)
    return rec.reshape(b, v, 3, t, *rec.shape[-2:]).permute(0, 3, 1, 2, 4, 5)


@torch.no_grad()
def reconstruction_psnr(vae: nn.Module, clips: list[torch.Tensor]) -> float:
    """Mean PSNR (dB, pixels in [0, 1]) of decode(encode(x)) over uint8 clips ``[B, T, V, 3, R, R]``."""
    vae.eval()
    vals = []
    for c in clips:
        x = _clips_to_video(c)
        rec = vae.decode(vae.encode(x).latent_dist.mode()).sample.clamp(-1, 1)
        mse01 = ((rec - x) / 2).pow(2).mean().item()
        vals.append(10 * math.log10(1.0 / max(mse01, 1e-12)))
    return float(sum(vals) / len(vals))


def lr_factor(schedule: str, steps: int, warmup_steps: int = 0) -> Callable[[int], float]:
    """Multiplier of the base learning rate at a step (``LambdaLR``): constant, or warm-up + cosine to 5%."""
    if schedule not in ("constant", "cosine"):
        raise ValueError(f"lr_schedule must be 'constant' or 'cosine', got {schedule!r}")
    if schedule == "cosine":
        return lambda step: warmup_cosine(step, warmup_steps, steps, 0.05)
    return lambda step: min(1.0, (step + 1) / warmup_steps) if warmup_steps > 0 else 1.0


def object_weights(video: torch.Tensor, batch: int, weight: float, threshold: float = 0.05) -> torch.Tensor:
    """Per-pixel loss weights ``[B*V, 1, T, R, R]``: 1 + ``weight`` where a pixel differs from the background.

    ``video`` is ``[B*V, 3, T, R, R]`` in [-1, 1] (view-minor, as :func:`_clips_to_video` lays it out); the
    background of a view is its per-pixel median over the batch's clips and frames. A pixel is foreground
    when a channel differs by more than ``threshold`` of the pixel range (5%), dilated by one pixel.
    """
    bv, c, t, h, w = video.shape
    v = bv // batch
    per_view = video.reshape(batch, v, c, t, h, w).permute(1, 2, 0, 3, 4, 5).reshape(v, c, batch * t, h, w)
    background = per_view.median(dim=2).values  # [V, 3, R, R]
    diff = (video.reshape(batch, v, c, t, h, w) - background[None, :, :, None]).abs().amax(2)  # [B, V, T, R, R]
    mask = (diff > 2 * threshold).float().reshape(bv * t, 1, h, w)
    mask = torch.nn.functional.max_pool2d(mask, 3, stride=1, padding=1).reshape(bv, t, 1, h, w).transpose(1, 2)
    return 1.0 + weight * mask


def fit_compact_vae(
    clip_iter: Iterable[torch.Tensor],
    steps: int,
    lr: float = 1e-3,
    kl_weight: float = 1e-6,
    base_dim: int = 16,
    decoder_base_dim: int = 16,
    num_res_blocks: int = 1,
    eval_batches: int = 2,
    save_dir: str | os.PathLike | None = None,
    seed: int = 0,
    on_step: Callable[[int, float], None] | None = None,
    lr_schedule: Literal["constant", "cosine"] = "constant",
    warmup_steps: int = 0,
    object_weight: float = 0.0,
) -> FitResult:
    """Fit a compact ``AutoencoderKLWan`` on uint8 clips ``[B, T, V, 3, R, R]`` (T = 4N+1).

    Loss: pixel MSE of the decoded posterior sample + ``kl_weight`` * KL. After fitting, the
    per-channel latent mean/std over the last training clips are written into the config
    (``latents_mean`` / ``latents_std``, as the real Wan2.2 config carries them), and the VAE is saved
    with ``save_pretrained(save_dir)`` so :func:`load_vae` reads it like the real one. The first
    ``eval_batches`` clips are held out of training for the reported PSNR (they may have another
    4N+1 length than the training clips: the VAE is causal-convolutional in time). ``on_step(step, loss)``
    is called after every optimiser step (the tokenizer stage's progress bar).

    ``lr_schedule="cosine"``: linear warm-up over ``warmup_steps``, then cosine decay to 5% of ``lr`` at
    ``steps``. ``object_weight`` > 0 up-weights the pixels that differ from the batch's background (the
    per-view median over the batch's clips and frames: the static table and wall), i.e. the cube, the
    goal marker and the arm, which a plain MSE blurs away because they cover a few percent of the frame
    (:func:`object_weights`).
    """
    AutoencoderKLWan = _import_wan()
    torch.manual_seed(seed)
    vae = AutoencoderKLWan(**wan_vae_config("compact", base_dim, decoder_base_dim, num_res_blocks))
    it = iter(clip_iter)
    held_out = [next(it) for _ in range(eval_batches)]
    psnr_before = reconstruction_psnr(vae, held_out)
    opt = torch.optim.AdamW(vae.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_factor(lr_schedule, steps, warmup_steps))
    losses = []
    recent: list[torch.Tensor] = []  # the last training batches, for the latent statistics
    vae.train()
    for step in range(steps):
        try:
            clips = next(it)
        except StopIteration:
            break
        check_clip_frames(clips.shape[1])
        x = _clips_to_video(clips)
        posterior = vae.encode(x).latent_dist
        rec = vae.decode(posterior.sample()).sample
        err = (rec - x).pow(2)
        if object_weight > 0:
            w = object_weights(x, clips.shape[0], object_weight)
            err = err * w / w.mean()
        loss = err.mean() + kl_weight * posterior.kl().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
        recent = (recent + [clips])[-max(eval_batches, 1) :]
        if on_step is not None:
            on_step(step, losses[-1])
    vae.eval()
    with torch.no_grad():
        # statistics from training clips only (held-out clips stay unseen); held-out if no step ran
        z = torch.cat([vae.encode(_clips_to_video(c)).latent_dist.mode() for c in recent or held_out])
        zc = z.transpose(0, 1).reshape(z.shape[1], -1)
        vae.register_to_config(latents_mean=zc.mean(1).tolist(), latents_std=zc.std(1).clamp_min(1e-4).tolist())
    psnr = reconstruction_psnr(vae, held_out)
    if save_dir is not None:
        vae.save_pretrained(save_dir)
    return FitResult(vae=vae, psnr=psnr, psnr_before=psnr_before, losses=losses)


def make_eval_clips(sampler: ClipSampler, rows: torch.Tensor, n: int) -> list[torch.Tensor]:
    """``n`` full clips ``[1, T, V, 3, R, R]`` at windows evenly spread over ``rows`` (deterministic)."""
    pick = rows[torch.linspace(0, rows.numel() - 1, min(n, rows.numel())).round().long()]
    return [sampler.gather(r.view(1))[keys.CLIP_PIXELS] for r in pick]


def make_train_clips(
    sampler: ClipSampler, rows: torch.Tensor, batch_size: int, fit_frames: int | None, generator: torch.Generator
) -> Iterator[torch.Tensor]:
    """Endless uint8 clip batches ``[B, fit_frames, V, 3, R, R]`` at uniformly drawn windows of ``rows``."""
    while True:
        starts = rows[torch.randint(rows.numel(), (batch_size,), generator=generator)]
        clips = sampler.gather(starts)[keys.CLIP_PIXELS]
        yield clips if fit_frames is None else clips[:, :fit_frames]
