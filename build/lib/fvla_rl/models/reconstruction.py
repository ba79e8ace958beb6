"""Visual reconstruction branch (paper section 3.1 "Visual Reconstruction", eq. 2, and appendix
"Architecture Overview"): QueryPool -> 3-layer Transformer decoder -> V_r.

    V_f [B, N/2, D] --QueryPool (N_t learnable queries, softmax weights over the visual tokens)-->
        [B, N_t, D] --+ target position embedding, 3 Transformer layers, D->C--> V_r [B, N_t, C]
    L_I = ||V_r - V_t||^2 with V_t the tokenizer's latent of the target frame (fvla_rl.objectives.pretrain);
          we take the mean squared error over tokens and channels (eq. 2 writes an L2 norm; the mean only
          rescales lambda).

N_t is the first-frame target's token count (392 for two 224x224 views; 32 at 64x64).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from fvla_rl.models.layers import TransformerStack


class QueryPool(nn.Module):
    """``[B, N, D] -> [B, num_queries, D]``: each learnable query's softmax attention weights over the
    N input tokens aggregate those tokens (a weighted average of the tokens themselves).
    """

    def __init__(self, width: int, num_queries: int):
        super().__init__()
        self.queries = nn.Parameter(torch.randn(num_queries, width) * 0.02)
        self.norm = nn.LayerNorm(width)
        self.key = nn.Linear(width, width)
        self.scale = 1.0 / math.sqrt(width)

    def attention_weights(self, tokens: torch.Tensor) -> torch.Tensor:
        """``[B, N, D] -> [B, num_queries, N]``, rows sum to one."""
        keys = self.key(self.norm(tokens))
        return torch.softmax(torch.einsum("qd,bnd->bqn", self.queries, keys) * self.scale, dim=-1)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return torch.einsum("bqn,bnd->bqd", self.attention_weights(tokens), tokens)


@dataclass
class ReconstructionConfig:
    """Config of :class:`ReconstructionDecoder`. Its width (the encoder's D), the token width C and the
    target token count N_t are derived from the encoder and the tokenizer, not configured."""

    heads: int = 4
    layers: int = 3
    mlp_ratio: float = 4.0
    dropout: float = 0.0

    def __post_init__(self):
        if self.layers < 0 or self.heads < 1:
            raise ValueError("decoder layers must be >= 0 and heads >= 1")


class ReconstructionDecoder(nn.Module):
    """``V_f [B, N/2, D] -> V_r [B, N_t, C]``."""

    def __init__(self, config: ReconstructionConfig, width: int, token_dim: int, num_target_tokens: int):
        super().__init__()
        self.config = config
        if width % config.heads:
            raise ValueError(f"decoder width {width} must be divisible by heads {config.heads}")
        self.pool = QueryPool(width, num_target_tokens)
        # The pooled tokens are averages of visual tokens; this tells the decoder which target slot each is.
        self.target_pos = nn.Parameter(torch.randn(1, num_target_tokens, width) * 0.02)
        self.decoder = TransformerStack(width, config.layers, config.heads, config.mlp_ratio, config.dropout)
        self.out = nn.Linear(width, token_dim)

    def forward(self, visual_embedding: torch.Tensor) -> torch.Tensor:
        return self.out(self.decoder(self.pool(visual_embedding) + self.target_pos))
