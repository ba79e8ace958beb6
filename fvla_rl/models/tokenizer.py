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
:func:`fvla_rl.models.tokenizer_fit.fit_compact_vae` and saved with ``save_pretrained`` so one
loading path serves both presets.
The Wan2.2 weights come from a local directory or an offline Hugging Face cache, never the network.

The 4N+1 rule: the VAE encodes frames in causal blocks of 1, 4, 4, ...; diffusers silently drops the
frames that do not fill a block, so the clip length is validated here instead.

Encodings (Table 12): ``clip`` (the default) encodes each view's clip jointly, 4x compressed in time; ``per_frame``
encodes every frame on its own (a 1-frame clip: the causal VAE's first block, its image mode) and concatenates the
frames' latents in time, so T' = T and the clip has 4x-ish more tokens. The paper's single-frame baseline is a
pretrained VQ-GAN; here the same VAE weights serve both, so the comparison isolates joint temporal encoding from the
encoder's weights (``per_frame``'s first latent equals ``clip``'s, by causality).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch
from torch import nn

log = logging.getLogger(__name__)

WAN22_REPO = "Wan-AI/Wan2.2-TI2V-5B-Diffusers"
SPATIAL_FACTOR = 16
TEMPORAL_FACTOR = 4
ENCODINGS = ("clip", "per_frame")  # Table 12: the 3D VAE over the clip, or each frame on its own


def check_encoding(encoding: str) -> None:
    if encoding not in ENCODINGS:
        raise ValueError(
            f"encoding must be one of {list(ENCODINGS)} (Table 12: 'clip' encodes each clip with the 3D VAE, "
            f"'per_frame' each frame on its own), got {encoding!r}"
        )


def temporal_factor(encoding: str) -> int:
    """Frames per latent frame of an ``encoding`` (past the first): 4 for ``clip``, 1 for ``per_frame``."""
    check_encoding(encoding)
    return TEMPORAL_FACTOR if encoding == "clip" else 1


def recorded_options(extra: dict) -> dict:
    """The tokenizer options a pretrained teacher's model directory records in its ``extra`` (``recon_frame``,
    ``encoding``), as :class:`TokenizerConfig` keywords; a directory from before an option existed gets its default."""
    return {k: extra.get(k, getattr(TokenizerConfig, k)) for k in ("recon_frame", "encoding")}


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
            return AutoencoderKLWan.from_pretrained(path, low_cpu_mem_usage=False)  # no `accelerate` nag
        if (path / "vae" / "config.json").exists():
            return AutoencoderKLWan.from_pretrained(path, subfolder="vae", low_cpu_mem_usage=False)
        raise FileNotFoundError(
            f"no AutoencoderKLWan at {path} (expected {path}/config.json or {path}/vae/config.json). "
            + (
                f"Download the Wan2.2 VAE on a machine with network access: `huggingface-cli download {WAN22_REPO} "
                f"--include 'vae/*' --local-dir {path}`."
                if preset == "wan2.2"
                else "Fit one with `fvla tokenizer store=STORE` (fvla_rl.models.tokenizer_fit.fit_compact_vae)."
            )
        )
    if preset == "wan2.2":
        try:
            return AutoencoderKLWan.from_pretrained(
                WAN22_REPO, subfolder="vae", local_files_only=True, low_cpu_mem_usage=False
            )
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
            "`fvla tokenizer store=STORE` (fvla_rl.models.tokenizer_fit.fit_compact_vae) and set pretrained_path=DIR "
            "(allow_random=True builds an unfitted one for tests)."
        )
    log.warning("building an unfitted compact VAE: its tokens carry no meaning")
    return AutoencoderKLWan(**wan_vae_config("compact", **widths))


@dataclass
class TokenizerConfig:
    """What :func:`build_tokenizer` builds; validated here, once."""

    preset: Literal["wan2.2", "compact"] = "compact"
    pretrained_path: str | None = None
    clip_frames: int = 17
    recon_frame: Literal["first", "last"] = "first"  # Table 13: first (default) or last frame as V_t
    num_views: int = 2
    encoding: Literal["clip", "per_frame"] = "clip"  # Table 12 (module docstring)
    allow_random: bool = False
    base_dim: int = 16  # compact widths only
    decoder_base_dim: int = 16
    num_res_blocks: int = 1

    def __post_init__(self):
        check_clip_frames(self.clip_frames)
        if self.recon_frame not in ("first", "last"):
            raise ValueError(f"recon_frame must be 'first' or 'last', got {self.recon_frame!r}")
        check_encoding(self.encoding)


def check_clip_frames(frames: int) -> None:
    if frames < 1 or (frames - 1) % TEMPORAL_FACTOR:
        raise ValueError(
            f"clip length must be 4N+1 frames (1, 5, 9, 13, 17, ...) for the causal 3D VAE, got {frames}: "
            "diffusers' AutoencoderKLWan would silently drop the frames past the last full block."
        )


class VideoTokenizer(nn.Module):
    """Frozen VAE tokenizer: ``clip_pixels [B, T, V, 3, R, R] uint8
    -> (clip_tokens [B, N, C], recon_target [B, N_t, C])``.

    Always in eval mode, no gradients; ``.train()`` does not unfreeze it.
    """

    def __init__(
        self,
        vae: nn.Module,
        clip_frames: int = 17,
        recon_frame: str = "first",
        num_views: int = 2,
        encoding: str = "clip",
    ):
        super().__init__()
        check_clip_frames(clip_frames)
        self.vae = vae
        self.clip_frames, self.recon_frame, self.num_views = clip_frames, recon_frame, num_views
        self.encoding, self.temporal_factor = encoding, temporal_factor(encoding)
        self.vae.requires_grad_(False).eval()
        cfg = vae.config
        self.register_buffer(
            "latents_mean", torch.tensor(cfg.latents_mean, dtype=torch.float32).view(1, -1, 1, 1, 1), persistent=False
        )
        self.register_buffer(
            "latents_std", torch.tensor(cfg.latents_std, dtype=torch.float32).view(1, -1, 1, 1, 1), persistent=False
        )
        self.token_dim = int(cfg.z_dim)
        self._weights_fp: tuple[tuple, str] | None = None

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
        z = self.encode(video) if self.encoding == "clip" else self.encode_frames(video)  # [B*V, C, T', h, w]
        tokens = self.flatten(z, b)
        if self.recon_frame == "first":
            target = self.flatten(z[:, :, :1], b)  # causal: equals encoding frame 0 alone
        elif self.encoding == "per_frame":
            target = self.flatten(z[:, :, -1:], b)  # already the last frame alone
        else:
            target = self.flatten(self.encode(video[:, :, -1:]), b)
        return tokens, target

    def encode_frames(self, video: torch.Tensor) -> torch.Tensor:
        """``per_frame``: every frame of ``[N, 3, T, R, R]`` encoded on its own -> ``[N, C, T, R/16, R/16]``."""
        n, c, t = video.shape[:3]
        frames = video.permute(0, 2, 1, 3, 4).reshape(n * t, c, 1, *video.shape[-2:])
        z = self.encode(frames)  # [N*T, C, 1, h, w]
        return z.reshape(n, t, *z.shape[1:2], *z.shape[-2:]).permute(0, 2, 1, 3, 4)

    def flatten(self, z: torch.Tensor, batch: int) -> torch.Tensor:
        """``[B*V, C, T', h, w] -> [B, V*T'*h*w, C]`` (view-major, then time, then spatial)."""
        bv, c = z.shape[:2]
        return z.reshape(batch, bv // batch, c, -1).permute(0, 1, 3, 2).reshape(batch, -1, c)

    def weights_fingerprint(self) -> str:
        """Hash of the VAE config and weights (not the tokenizer's options), memoised.

        Hashing reads every weight (2.8 GB for Wan2.2), so it runs once; the memo is keyed by each
        tensor's storage and in-place version counter, so a ``load_state_dict`` or any in-place edit
        of the weights is seen.
        """
        state = self.vae.state_dict()
        key = tuple((name, t.data_ptr(), t._version) for name, t in state.items())
        if self._weights_fp is None or self._weights_fp[0] != key:
            h = hashlib.sha256()
            h.update(
                json.dumps(
                    {k: v for k, v in dict(self.vae.config).items() if not k.startswith("_")},
                    sort_keys=True,
                    default=str,
                ).encode()
            )
            for name, tensor in sorted(state.items()):
                h.update(name.encode())
                h.update(tensor.detach().float().cpu().numpy().tobytes())
            self._weights_fp = (key, h.hexdigest()[:20])
        return self._weights_fp[1]

    def fingerprint(self) -> str:
        """Hash of the VAE config, weights and the tokenizer's options: keys the latent cache."""
        options = [self.weights_fingerprint(), self.clip_frames, self.recon_frame, self.num_views]
        # the default encoding is left out, so the caches built before encodings existed keep their fingerprint
        options = json.dumps(options + ([self.encoding] if self.encoding != "clip" else []))
        return hashlib.sha256(options.encode()).hexdigest()[:20]


def build_tokenizer(config: TokenizerConfig) -> VideoTokenizer:
    """The :class:`VideoTokenizer` of ``config`` (validated by :class:`TokenizerConfig`)."""
    vae = load_vae(
        config.pretrained_path,
        config.preset,
        config.allow_random,
        base_dim=config.base_dim,
        decoder_base_dim=config.decoder_base_dim,
        num_res_blocks=config.num_res_blocks,
    )
    return VideoTokenizer(vae, config.clip_frames, config.recon_frame, config.num_views, config.encoding)
