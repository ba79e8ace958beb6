"""Joint Visuomotor Predictive model: the gated encoder (paper section 3.1 "Joint Visuomotor Gating",
eq. 1, and appendix "Architecture Overview").

    clip_tokens [B, N, C] --proj C->D + pos(view, latent time, spatial)--> 2-layer encoder
        --even split--> V_n [B, N/2, D], M_n [B, N/2, D]
    visual stream:  V_f = Transformer_3(V_n)
    motor stream, n = 0..2:
        M'_n    = SelfAttnLayer_n(M_n)
        M_{n+1} = sigmoid(r_n) * CrossAttn_n(M'_n, V_f, V_f) + M'_n        (eq. 1, one scalar r_n each;
                  share_iterations=True: one layer, one cross-attention and one r for all three)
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

Choices of ours where the paper is silent (marked in the code too): the width D and head count (presets),
factorised learned positional embeddings, per-iteration weights by default (``share_iterations``), the
final LayerNorm on M_f, gate_init = 0, and ``detach_visual_kv`` (off: L_A may reach V_f through the
cross-attention keys/values).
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
LETTERS: dict[str, str] = {"no_future": "a", "motor_only": "b", "split_no_gate": "c", "full": "d"}  # Table 5's rows,
# the options of the `ablation` config group (conf/ablation/<letter>.yaml sets the name)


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
    def from_clip(
        cls, frames: int, resolution: int, views: int = 2, spatial_factor: int = 16, temporal_factor: int = 4
    ) -> "TokenLayout":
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
    """Config of :class:`JointVisuomotorEncoder`. The token geometry (views, latent frames, spatial
    tokens) and the token width C are not here: they come from the tokenizer (:class:`TokenLayout`)."""

    width: int = 64
    heads: int = 4
    mlp_ratio: float = 4.0
    encoder_layers: int = 2
    visual_layers: int = 3
    motor_iterations: int = 3
    ablation: Ablation = "full"
    gate_init: float = 0.0  # r at init; sigmoid(0) = 0.5 lets both paths train from the start (ours)
    dropout: float = 0.0
    # The paper (appendix "Joint Visuomotor Gating") describes "a single Transformer" for the motor stream
    # and "a learnable scalar coefficient", applied three times: share_iterations=True reuses one motor
    # layer, one cross-attention and one r for all iterations. Our default gives each iteration its own
    # weights and r_n (eq. 1 per iteration); both are readings of the text.
    share_iterations: bool = False
    # Whether L_A may reach the visual stream through the cross-attention keys/values (the paper does not
    # say). True detaches V_f inside the gate, so only L_I trains the visual stream.
    detach_visual_kv: bool = False

    def __post_init__(self):
        if self.ablation == "no_future":
            raise ValueError(
                "ablation 'no_future' (Table 5 variant a) has no pretraining model: skip pretraining and "
                "train the student with align_weight=0."
            )
        if self.ablation not in ABLATIONS:
            raise ValueError(f"ablation must be one of {sorted(ABLATIONS)}, got {self.ablation!r}")
        if self.width % self.heads:
            raise ValueError(f"width {self.width} must be divisible by heads {self.heads}")
        if self.motor_iterations < 1 or self.encoder_layers < 0 or self.visual_layers < 0:
            raise ValueError("motor_iterations must be >= 1 and layer counts >= 0")


class JointVisuomotorEncoder(nn.Module):
    """Gated encoder: ``clip_tokens [B, N, C] -> (V_f [B, N/2, D], M_f [B, N/2, D])``.

    For ``ablation="motor_only"`` the output is ``(None, M_f [B, N, D])``.
    """

    def __init__(self, config: GatedEncoderConfig, layout: TokenLayout, token_dim: int = 48):
        super().__init__()
        c = self.config = config
        self.layout, self.token_dim = layout, token_dim
        self.ablation = c.ablation
        self.num_tokens = layout.num_tokens
        if self.has_visual_stream and self.num_tokens % 2:
            raise ValueError(f"{self.num_tokens} tokens cannot be split evenly into visual and motor tokens")
        w = c.width
        self.proj = nn.Linear(token_dim, w)
        # Factorised learned positional embeddings (view, latent time, spatial), summed (ours: the paper
        # gives no positional scheme).
        self.pos_view = nn.Parameter(torch.zeros(layout.views, 1, 1, w))
        self.pos_time = nn.Parameter(torch.zeros(1, layout.latent_frames, 1, w))
        self.pos_space = nn.Parameter(torch.zeros(1, 1, layout.spatial_tokens, w))
        for p in (self.pos_view, self.pos_time, self.pos_space):
            nn.init.normal_(p, std=0.02)
        self.encoder = TransformerStack(w, c.encoder_layers, c.heads, c.mlp_ratio, c.dropout)
        if self.has_visual_stream:
            self.visual_stream = TransformerStack(w, c.visual_layers, c.heads, c.mlp_ratio, c.dropout)
        n_weights = 1 if c.share_iterations else c.motor_iterations
        self.motor_self = nn.ModuleList(transformer_layer(w, c.heads, c.mlp_ratio, c.dropout) for _ in range(n_weights))
        if self.has_gate:
            self.motor_cross = nn.ModuleList(CrossAttention(w, c.heads, dropout=c.dropout) for _ in range(n_weights))
            self.gate_logits = nn.Parameter(torch.full((n_weights,), float(c.gate_init)))  # r (or r_n)
        # Final LayerNorm on M_f: ours (the paper does not say), it keeps the alignment target's scale fixed.
        self.motor_norm = nn.LayerNorm(w)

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

    def streams(
        self, visual_tokens: torch.Tensor | None, motor_tokens: torch.Tensor
    ) -> tuple[torch.Tensor | None, torch.Tensor]:
        """The two streams after the split: ``(V_n, M_n) -> (V_f, M_f)``, each ``[B, N/2, D]``."""
        v_f = self.visual_stream(visual_tokens) if self.has_visual_stream else None
        kv = v_f.detach() if v_f is not None and self.config.detach_visual_kv else v_f
        m = motor_tokens
        for n in range(self.config.motor_iterations):
            i = 0 if self.config.share_iterations else n
            m_prime = self.motor_self[i](m)  # M'_n = SelfAttn(M_n)
            if self.has_gate:
                m = self.gates()[i] * self.motor_cross[i](m_prime, kv) + m_prime  # eq. 1
            else:
                m = m_prime
        return v_f, self.motor_norm(m)

    def gates(self) -> torch.Tensor:
        """sigma(r) per distinct gate ``[n_weights]`` (one value with ``share_iterations``); logged by pretrain."""
        return torch.sigmoid(self.gate_logits)

    def forward(self, clip_tokens: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor]:
        x = self.embed(clip_tokens)
        if not self.has_visual_stream:
            return self.streams(None, x)
        half = self.num_tokens // 2
        return self.streams(x[:, :half], x[:, half:])
