"""Transformer building blocks shared by the FutureVLA networks (no paper equation of their own).

All blocks are pre-norm (``norm_first=True``) and batch-first: ``[B, N, D] -> [B, N, D]``. They are
thin wrappers over ``torch.nn`` layers so every model file reads as the paper's diagram.
"""

from __future__ import annotations

import torch
from torch import nn


def _layer_kwargs(width: int, heads: int, mlp_ratio: float, dropout: float) -> dict:
    """The one configuration of every torch Transformer layer here: pre-norm, GELU, batch-first."""
    return dict(
        d_model=width,
        nhead=heads,
        dim_feedforward=int(width * mlp_ratio),
        dropout=dropout,
        activation="gelu",
        batch_first=True,
        norm_first=True,
    )


def transformer_layer(
    width: int, heads: int, mlp_ratio: float = 4.0, dropout: float = 0.0
) -> nn.TransformerEncoderLayer:
    """One pre-norm self-attention + MLP layer, ``[B, N, D] -> [B, N, D]``."""
    return nn.TransformerEncoderLayer(**_layer_kwargs(width, heads, mlp_ratio, dropout))


class TransformerStack(nn.Module):
    """``depth`` self-attention layers followed by a LayerNorm: ``[B, N, D] -> [B, N, D]``.

    A ModuleList rather than ``nn.TransformerEncoder`` so that no nested-tensor fast path changes
    numerics between train and eval.
    """

    def __init__(self, width: int, depth: int, heads: int, mlp_ratio: float = 4.0, dropout: float = 0.0):
        super().__init__()
        self.layers = nn.ModuleList(transformer_layer(width, heads, mlp_ratio, dropout) for _ in range(depth))
        self.norm = nn.LayerNorm(width) if depth > 0 else nn.Identity()

    def forward(self, x: torch.Tensor, key_padding_mask: torch.Tensor | None = None) -> torch.Tensor:
        """``x [B, N, D]``; ``key_padding_mask [B, N]`` True where padded (torch's convention)."""
        for layer in self.layers:
            x = layer(x, src_key_padding_mask=key_padding_mask)
        return self.norm(x)


class CrossAttention(nn.Module):
    """Pre-norm multi-head cross-attention: queries ``[B, Nq, D]`` attend to ``[B, Nk, Dk]`` -> ``[B, Nq, D]``.

    Returns the attention output only (no residual): callers add it the way their equation says.
    """

    def __init__(self, width: int, heads: int, kv_dim: int | None = None, dropout: float = 0.0):
        super().__init__()
        kv_dim = kv_dim or width
        self.norm_q = nn.LayerNorm(width)
        self.norm_kv = nn.LayerNorm(kv_dim)
        self.attn = nn.MultiheadAttention(width, heads, dropout=dropout, batch_first=True, kdim=kv_dim, vdim=kv_dim)

    def forward(
        self, queries: torch.Tensor, context: torch.Tensor, context_valid: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``context_valid [B, Nk]`` bool, True at real tokens (fvla_rl's mask convention)."""
        kv = self.norm_kv(context)
        pad = None if context_valid is None else ~context_valid.bool()
        out, _ = self.attn(self.norm_q(queries), kv, kv, key_padding_mask=pad, need_weights=False)
        return out


class CrossAttentionStack(nn.Module):
    """Learned-query style decoder: ``depth`` x (self-attn over queries, cross-attn to context, MLP).

    ``x [B, Nq, D]``, ``context [B, Nk, D]`` -> ``[B, Nq, D]``. The context must already be at width D.
    """

    def __init__(self, width: int, depth: int, heads: int, mlp_ratio: float = 4.0, dropout: float = 0.0):
        super().__init__()
        self.layers = nn.ModuleList(
            nn.TransformerDecoderLayer(**_layer_kwargs(width, heads, mlp_ratio, dropout)) for _ in range(depth)
        )
        self.norm = nn.LayerNorm(width)

    def forward(
        self, x: torch.Tensor, context: torch.Tensor, context_valid: torch.Tensor | None = None
    ) -> torch.Tensor:
        pad = None if context_valid is None else ~context_valid.bool()
        for layer in self.layers:
            x = layer(x, context, memory_key_padding_mask=pad)
        return self.norm(x)


def count_parameters(module: nn.Module) -> int:
    """Number of parameters (works on the meta device)."""
    return sum(p.numel() for p in module.parameters())
