"""Video tokenizer: the frozen 3D causal VAE of Wan2.2 (paper section 3.1 "Visual Tokenization" and
appendix "Architecture Overview"), through diffusers' ``AutoencoderKLWan``.

    clip_pixels [B, T, V, 3, R, R] uint8, T = 4N+1
      -> per view: [-1, 1] floats, encode (posterior mean), (z - latents_mean) / latents_std
      -> [B, V, C, T', R/16, R/16] with T' = 1 + (T-1)/4, C = 48
      -> clip_tokens  [B, V*T'*(R/16)^2, C]   order: view-major, then latent time, then spatial row-major
      -> recon_target [B, V*(R/16)^2, C]      latent of the target frame (first by default, last for Table 13)

Causality (checked numerically, ``tests/models/test_tokenizer.py``): the first latent frame of a clip
equals the encoding of the first frame alone (max abs difference 0.0), so the first-frame target V_t
is the clip latents' time slice 0 and costs nothing extra. The last latent frame mixes frames
4k-3..4k with the causal history, so the last-frame target is the encoding of the last frame alone.

Presets: ``wan2.2`` is the exact Wan2.2-TI2V-5B VAE config (z_dim 48, 16x spatial, 4x temporal);
``compact`` has the same geometry with small widths, fitted on the episode store's frames with
:func:`fit_compact_vae` and saved with ``save_pretrained`` so one loading path serves both presets.
The Wan2.2 weights come from a local directory or an offline Hugging Face cache, never the network.

The 4N+1 rule: the VAE encodes frames in causal blocks of 1, 4, 4, ...; diffusers silently drops the
frames that do not fill a block, so the clip length is validated here instead.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Literal

import torch
from torch import nn

log = logging.getLogger(__name__)

WAN22_REPO = "Wan-AI/Wan2.2-TI2V-5B-Diffusers"
SPATIAL_FACTOR = 16
TEMPORAL_FACTOR = 4


def wan_vae_config(preset: str, base_dim: int = 16, decoder_base_dim: int = 16, num_res_blocks: int = 1) -> dict:
    """``AutoencoderKLWan`` constructor arguments for ``preset`` ("wan2.2" or "compact").

    The wan2.2 values reproduce the hub config of Wan2.2-TI2V-5B-Diffusers (subfolder ``vae``) except
    ``latents_mean`` / ``latents_std``, which come with the weights (zeros/ones until loaded).
    """
    geometry = dict(
        z_dim=48,
        dim_mult=[1, 2, 4, 4],
        attn_scales=[],
        temperal_downsample=[False, True, True],
        in_channels=12,
        out_channels=12,
        patch_size=2,
        is_residual=True,
        scale_factor_spatial=SPATIAL_FACTOR,
        scale_factor_temporal=TEMPORAL_FACTOR,
        latents_mean=[0.0] * 48,
        latents_std=[1.0] * 48,
    )
    if preset == "wan2.2":
        return dict(base_dim=160, decoder_base_dim=256, num_res_blocks=2, **geometry)
    if preset == "compact":
        return dict(base_dim=base_dim, decoder_base_dim=decoder_base_dim, num_res_blocks=num_res_blocks, **geometry)
    raise ValueError(f"tokenizer preset must be 'wan2.2' or 'compact', got {preset!r}")


def _import_wan():
    try:
        from diffusers import AutoencoderKLWan
    except ImportError as e:  # pragma: no cover - dependency of the project
        raise ImportError("the video tokenizer needs diffusers>=0.35 (pip install diffusers)") from e
    return AutoencoderKLWan


def load_vae(pretrained_path: str | os.PathLike | None, preset: str = "compact", allow_random: bool = False, **widths):
    """Load an ``AutoencoderKLWan`` saved with ``save_pretrained``.

    ``pretrained_path`` may be the VAE directory itself (``config.json`` inside) or a pipeline
    directory with a ``vae/`` subfolder. With no path, ``wan2.2`` looks in the offline Hugging Face
    cache; ``compact`` builds a random (unfitted) VAE only when ``allow_random`` (tests, benchmarks).
    """
    AutoencoderKLWan = _import_wan()
    if pretrained_path is not None:
        path = Path(pretrained_path)
        if (path / "config.json").exists():
            return AutoencoderKLWan.from_pretrained(path)
        if (path / "vae" / "config.json").exists():
            return AutoencoderKLWan.from_pretrained(path, subfolder="vae")
        raise FileNotFoundError(
            f"no AutoencoderKLWan at {path} (expected {path}/config.json or {path}/vae/config.json). "
            + (
                f"Download the Wan2.2 VAE on a machine with network access: `huggingface-cli download {WAN22_REPO} "
                f"--include 'vae/*' --local-dir {path}`."
                if preset == "wan2.2"
                else "Fit one with fvla_rl.models.tokenizer.fit_compact_vae(..., save_dir=...)."
            )
        )
    if preset == "wan2.2":
        try:
            return AutoencoderKLWan.from_pretrained(WAN22_REPO, subfolder="vae", local_files_only=True)
        except Exception as e:
            raise FileNotFoundError(
                f"the wan2.2 tokenizer needs the Wan2.2 VAE weights and none were found in the offline Hugging Face "
                f"cache ({e.__class__.__name__}). On a machine with network access run "
                f"`huggingface-cli download {WAN22_REPO} --include 'vae/*' --local-dir <dir>` (about 2.8 GB) and set "
                f"the tokenizer's pretrained_path=<dir>, or populate HF_HOME with that repository."
            ) from e
    if not allow_random:
        raise FileNotFoundError(
            "the compact tokenizer has no weights: fit one on the episode store's frames with "
            "fvla_rl.models.tokenizer.fit_compact_vae(..., save_dir=DIR) and set pretrained_path=DIR "
            "(allow_random=True builds an unfitted one for tests)."
        )
    log.warning("building an unfitted compact VAE: its tokens carry no meaning")
    return AutoencoderKLWan(**wan_vae_config("compact", **widths))


@dataclass
class TokenizerConfig:
    """Config of :func:`build_tokenizer` (field names = its arguments)."""

    preset: Literal["wan2.2", "compact"] = "compact"
    pretrained_path: str | None = None
    clip_frames: int = 17
    recon_frame: Literal["first", "last"] = "first"  # Table 13: first (default) or last frame as V_t
    num_views: int = 2
    allow_random: bool = False
    base_dim: int = 16  # compact widths only
    decoder_base_dim: int = 16
    num_res_blocks: int = 1

    def __post_init__(self):
        check_clip_frames(self.clip_frames)
        if self.recon_frame not in ("first", "last"):
            raise ValueError(f"recon_frame must be 'first' or 'last', got {self.recon_frame!r}")


def check_clip_frames(frames: int) -> None:
    if frames < 1 or (frames - 1) % TEMPORAL_FACTOR:
        raise ValueError(
            f"clip length must be 4N+1 frames (1, 5, 9, 13, 17, ...) for the causal 3D VAE, got {frames}: "
            "diffusers' AutoencoderKLWan would silently drop the frames past the last full block."
        )


class VideoTokenizer(nn.Module):
    """Frozen VAE tokenizer: ``clip_pixels [B, T, V, 3, R, R] uint8 -> (clip_tokens [B, N, C], recon_target [B, N_t, C])``.

    Always in eval mode, no gradients; ``.train()`` does not unfreeze it.
    """

    def __init__(self, vae: nn.Module, clip_frames: int = 17, recon_frame: str = "first", num_views: int = 2):
        super().__init__()
        check_clip_frames(clip_frames)
        self.vae = vae
        self.clip_frames, self.recon_frame, self.num_views = clip_frames, recon_frame, num_views
        self.vae.requires_grad_(False).eval()
        cfg = vae.config
        self.register_buffer("latents_mean", torch.tensor(cfg.latents_mean, dtype=torch.float32).view(1, -1, 1, 1, 1), persistent=False)
        self.register_buffer("latents_std", torch.tensor(cfg.latents_std, dtype=torch.float32).view(1, -1, 1, 1, 1), persistent=False)
        self.token_dim = int(cfg.z_dim)

    def train(self, mode: bool = True):
        super().train(mode)
        self.vae.eval()  # frozen (paper: "the parameters of the 3D-VAE are kept frozen")
        return self

    @torch.no_grad()
    def encode(self, video: torch.Tensor) -> torch.Tensor:
        """``[B, 3, T, R, R]`` floats in [-1, 1] -> normalised latents ``[B, C, T', R/16, R/16]``."""
        check_clip_frames(video.shape[2])
        if video.shape[-1] % SPATIAL_FACTOR or video.shape[-2] % SPATIAL_FACTOR:
            raise ValueError(f"frame size {tuple(video.shape[-2:])} must be a multiple of {SPATIAL_FACTOR}")
        dtype = next(self.vae.parameters()).dtype
        z = self.vae.encode(video.to(dtype)).latent_dist.mode().float()
        return (z - self.latents_mean) / self.latents_std

    @staticmethod
    def to_unit_range(pixels: torch.Tensor) -> torch.Tensor:
        """uint8 [0, 255] -> float [-1, 1]."""
        return pixels.float() / 127.5 - 1.0

    @torch.no_grad()
    def forward(self, clip_pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, t, v = clip_pixels.shape[:3]
        if t != self.clip_frames:
            check_clip_frames(t)
            raise ValueError(f"this tokenizer was configured for {self.clip_frames}-frame clips, got {t}")
        if v != self.num_views:
            raise ValueError(f"expected {self.num_views} views, got {v}")
        r_h, r_w = clip_pixels.shape[-2:]
        # [B, T, V, 3, R, R] -> [B*V, 3, T, R, R]
        video = self.to_unit_range(clip_pixels.permute(0, 2, 3, 1, 4, 5).reshape(b * v, 3, t, r_h, r_w))
        z = self.encode(video)  # [B*V, C, T', h, w]
        tokens = self.flatten(z, b)
        if self.recon_frame == "first":
            target = self.flatten(z[:, :, :1], b)  # causal: equals encoding frame 0 alone
        else:
            target = self.flatten(self.encode(video[:, :, -1:]), b)
        return tokens, target

    def flatten(self, z: torch.Tensor, batch: int) -> torch.Tensor:
        """``[B*V, C, T', h, w] -> [B, V*T'*h*w, C]`` (view-major, then time, then spatial)."""
        bv, c = z.shape[:2]
        return z.reshape(batch, bv // batch, c, -1).permute(0, 1, 3, 2).reshape(batch, -1, c)

    def fingerprint(self) -> str:
        """Hash of the VAE config, weights and the tokenizer's options: keys the latent cache."""
        h = hashlib.sha256()
        h.update(json.dumps({k: v for k, v in dict(self.vae.config).items() if not k.startswith("_")}, sort_keys=True, default=str).encode())
        h.update(json.dumps([self.clip_frames, self.recon_frame, self.num_views]).encode())
        for name, tensor in sorted(self.vae.state_dict().items()):
            h.update(name.encode())
            h.update(tensor.detach().float().cpu().numpy().tobytes())
        return h.hexdigest()[:20]


def build_tokenizer(
    preset: str = "compact",
    pretrained_path: str | None = None,
    clip_frames: int = 17,
    recon_frame: str = "first",
    num_views: int = 2,
    allow_random: bool = False,
    base_dim: int = 16,
    decoder_base_dim: int = 16,
    num_res_blocks: int = 1,
) -> VideoTokenizer:
    vae = load_vae(pretrained_path, preset, allow_random, base_dim=base_dim, decoder_base_dim=decoder_base_dim, num_res_blocks=num_res_blocks)
    return VideoTokenizer(vae, clip_frames, recon_frame, num_views)


@dataclass
class FitResult:
    vae: nn.Module
    psnr: float  # dB on [0, 1] pixels, over the last ``eval_batches`` clips, after fitting
    psnr_before: float
    losses: list[float] = field(default_factory=list)


def _clips_to_video(clip_pixels: torch.Tensor) -> torch.Tensor:
    """``[B, T, V, 3, R, R] uint8 -> [B*V, 3, T, R, R]`` in [-1, 1]."""
    b, t, v = clip_pixels.shape[:3]
    return VideoTokenizer.to_unit_range(clip_pixels.permute(0, 2, 3, 1, 4, 5).reshape(b * v, 3, t, *clip_pixels.shape[-2:]))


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

    def factor(step: int) -> float:
        if step < warmup_steps:
            return (step + 1) / warmup_steps
        if schedule == "constant":
            return 1.0
        t = min(1.0, (step - warmup_steps) / max(1, steps - warmup_steps))
        return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * t))

    return factor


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
        recent = (recent + [clips])[-max(eval_batches, 1):]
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
        (Path(save_dir) / "fit_report.json").write_text(json.dumps({"psnr_db": psnr, "psnr_before_db": psnr_before, "steps": len(losses)}, indent=1))
    return FitResult(vae=vae, psnr=psnr, psnr_before=psnr_before, losses=losses)
