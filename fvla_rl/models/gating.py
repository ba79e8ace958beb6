"""Joint Visuomotor Predictive model: the gated encoder (paper section 3.1 "Joint Visuomotor Gating",
eq. 1, and appendix "Architecture Overview").

    clip_tokens [B, N, C] --proj C->D + pos(view, latent time, spatial)--> 2-layer encoder
        --even split--> V_n [B, N/2, D], M_n [B, N/2, D]
    visual stream:  V_f = Transformer_3(V_n)
    motor stream, n = 0..2:
        M'_n    = SelfAttnLayer_n(M_n)
        M_{n+1} = sigmoid(r_n) * CrossAttn_n(M'_n, V_f, V_f) + M'_n        (eq. 1, one scalar r_n each)
    M_f = M_3  (joint visuomotor embeddings)

Token order (input and split): view-major, then latent time, then spatial row-major, as produced by
``fvla_rl.models.tokenizer.VideoTokenizer``. The even split is contiguous: the first N/2 positions
are the visual tokens, the last N/2 the motor tokens. With the paper's two views that puts view 0's
positions in V_n and view 1's in M_n, but every token has attended to all N tokens in the 2-layer
encoder first, so both streams carry both views; the paper states only "evenly divided".

Table 5 ablations (one ``ablation`` option):
    "no_future"      (a) no future guidance: there is no pretraining model at all; the student is
                     trained with ``align_weight = 0``. Building an encoder with it is an error.
    "motor_only"     (b) all N tokens through Transformer layers to motor tokens; no split, no
                     reconstruction, no cross-attention: M_f is [B, N, D].
    "split_no_gate"  (c) split + reconstruction, motor stream is self-attention only (no path from
                     visual to motor tokens after the split).
    "full"           (d) the paper's model.

Deviation: the paper does not give the width D or the head count; the presets choose them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from fvla_rl.models.layers import CrossAttention, TransformerStack, transformer_layer

Ablation = Literal["no_future", "motor_only", "split_no_gate", "full"]
ABLATIONS: dict[str, str] = {
    "no_future": "(a) no future guidance",
    "motor_only": "(b) motor tokens only",
    "split_no_gate": "(c) split + reconstruction, no cross-attention/gate",
    "full": "(d) full FutureVLA",
}


@dataclass(frozen=True)
class TokenLayout:
    """Token geometry of a tokenized clip (derived from the clip and tokenizer, never configured).

    ``num_tokens = views * latent_frames * spatial_h * spatial_w``; the first-frame target has
    ``views * spatial_h * spatial_w`` tokens.
    """

    views: int
    latent_frames: int
    spatial_h: int
    spatial_w: int

    @classmethod
    def from_clip(cls, frames: int, resolution: int, views: int = 2, spatial_factor: int = 16, temporal_factor: int = 4) -> "TokenLayout":
        if (frames - 1) % temporal_factor:
            raise ValueError(f"clip length must be {temporal_factor}N+1 frames for the causal VAE, got {frames}")
        if resolution % spatial_factor:
            raise ValueError(f"resolution {resolution} is not a multiple of the VAE's {spatial_factor}x spatial factor")
        side = resolution // spatial_factor
        return cls(views, 1 + (frames - 1) // temporal_factor, side, side)

    @property
    def spatial_tokens(self) -> int:
        return self.spatial_h * self.spatial_w

    @property
    def num_tokens(self) -> int:
        return self.views * self.latent_frames * self.spatial_tokens

    @property
    def num_target_tokens(self) -> int:
        return self.views * self.spatial_tokens


@dataclass
class GatedEncoderConfig:
    """Config of :class:`JointVisuomotorEncoder` (field names = constructor arguments)."""

    token_dim: int = 48
    width: int = 64
    heads: int = 4
    mlp_ratio: float = 4.0
    encoder_layers: int = 2
    visual_layers: int = 3
    motor_iterations: int = 3
    num_views: int = 2
    latent_frames: int = 5
    spatial_tokens: int = 16
    ablation: Ablation = "full"
    gate_init: float = 0.0  # r_n at init; sigmoid(0) = 0.5 lets both paths train from the start
    dropout: float = 0.0

    def __post_init__(self):
        if self.ablation not in ABLATIONS:
            raise ValueError(f"ablation must be one of {sorted(ABLATIONS)}, got {self.ablation!r}")
        if self.width % self.heads:
            raise ValueError(f"width {self.width} must be divisible by heads {self.heads}")


class JointVisuomotorEncoder(nn.Module):
    """Gated encoder: ``clip_tokens [B, N, C] -> (V_f [B, N/2, D], M_f [B, N/2, D])``.

    For ``ablation="motor_only"`` the output is ``(None, M_f [B, N, D])``.
    """

    def __init__(
        self,
        token_dim: int = 48,
        width: int = 64,
        heads: int = 4,
        mlp_ratio: float = 4.0,
        encoder_layers: int = 2,
        visual_layers: int = 3,
        motor_iterations: int = 3,
        num_views: int = 2,
        latent_frames: int = 5,
        spatial_tokens: int = 16,
        ablation: Ablation = "full",
        gate_init: float = 0.0,
        dropout: float = 0.0,
    ):
        super().__init__()
        if ablation == "no_future":
            raise ValueError(
                "ablation 'no_future' (Table 5 variant a) has no pretraining model: skip pretraining and "
                "train the student with align_weight=0."
            )
        if ablation not in ABLATIONS:
            raise ValueError(f"ablation must be one of {sorted(ABLATIONS)}, got {ablation!r}")
        self.ablation = ablation
        self.num_tokens = num_views * latent_frames * spatial_tokens
        if self.has_visual_stream and self.num_tokens % 2:
            raise ValueError(f"{self.num_tokens} tokens cannot be split evenly into visual and motor tokens")
        self.proj = nn.Linear(token_dim, width)
        # Factorised learned positional embeddings (view, latent time, spatial), summed.
        self.pos_view = nn.Parameter(torch.zeros(num_views, 1, 1, width))
        self.pos_time = nn.Parameter(torch.zeros(1, latent_frames, 1, width))
        self.pos_space = nn.Parameter(torch.zeros(1, 1, spatial_tokens, width))
        for p in (self.pos_view, self.pos_time, self.pos_space):
            nn.init.normal_(p, std=0.02)
        self.encoder = TransformerStack(width, encoder_layers, heads, mlp_ratio, dropout)
        if self.has_visual_stream:
            self.visual_stream = TransformerStack(width, visual_layers, heads, mlp_ratio, dropout)
        self.motor_self = nn.ModuleList(transformer_layer(width, heads, mlp_ratio, dropout) for _ in range(motor_iterations))
        if self.has_gate:
            self.motor_cross = nn.ModuleList(CrossAttention(width, heads, dropout=dropout) for _ in range(motor_iterations))
            self.gate_logits = nn.Parameter(torch.full((motor_iterations,), float(gate_init)))  # r_n
        self.motor_norm = nn.LayerNorm(width)

    @property
    def has_visual_stream(self) -> bool:
        return self.ablation in ("split_no_gate", "full")

    @property
    def has_gate(self) -> bool:
        return self.ablation == "full"

    @property
    def num_joint_tokens(self) -> int:
        return self.num_tokens // 2 if self.has_visual_stream else self.num_tokens

    def embed(self, clip_tokens: torch.Tensor) -> torch.Tensor:
        """``[B, N, C] -> [B, N, D]``: projection + positional embeddings + 2-layer encoder."""
        if clip_tokens.shape[1] != self.num_tokens:
            raise ValueError(f"expected {self.num_tokens} clip tokens, got {clip_tokens.shape[1]}")
        pos = (self.pos_view + self.pos_time + self.pos_space).reshape(1, self.num_tokens, -1)
        return self.encoder(self.proj(clip_tokens) + pos)

    def streams(self, visual_tokens: torch.Tensor | None, motor_tokens: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor]:
        """The two streams after the split: ``(V_n, M_n) -> (V_f, M_f)``, each ``[B, N/2, D]``."""
        v_f = self.visual_stream(visual_tokens) if self.has_visual_stream else None
        m = motor_tokens
        for n, self_attn in enumerate(self.motor_self):
            m_prime = self_attn(m)  # M'_n = SelfAttn(M_n)
            if self.has_gate:
                gate = torch.sigmoid(self.gate_logits[n])
                m = gate * self.motor_cross[n](m_prime, v_f) + m_prime  # eq. 1
            else:
                m = m_prime
        return v_f, self.motor_norm(m)

    def forward(self, clip_tokens: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor]:
        x = self.embed(clip_tokens)
        if not self.has_visual_stream:
            return self.streams(None, x)
        half = self.num_tokens // 2
        return self.streams(x[:, :half], x[:, half:])
