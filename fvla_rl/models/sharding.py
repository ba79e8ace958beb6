"""Our module classes that FSDP shards as one unit each (``parallel=fsdp``; docs/distributed.md "What is sharded").

A unit's weights are all-gathered just before its forward (and again for its backward) and freed after. The stages
pass :data:`FSDP_UNITS` to :func:`fvla_rl.runs.distributed.wrap`, which also takes the blocks a Hugging Face model names
in ``_no_split_modules``; the runner itself knows no model class. Each unit is entered through its ``forward`` (what
FSDP hooks), and the parameters it holds directly have one dtype (FSDP's requirement): the paper preset's VLM is
bf16, its adapter and action head fp32. The action heads are not units: the losses call ``head.loss``, not its
forward (their DiT blocks are).
"""

from __future__ import annotations

from torch import nn

from fvla_rl.models.heads import DiTBlock
from fvla_rl.models.layers import CrossAttention
from fvla_rl.models.student import Adapter, VLMBackbone

# our Transformer layers (fvla_rl.models.layers.transformer_layer), cross-attention and DiT blocks, the student's VLM
# backbone (the rest of it: embeddings, output head, action queries) and its adapter
FSDP_UNITS: tuple[type[nn.Module], ...] = (nn.TransformerEncoderLayer, CrossAttention, DiTBlock, Adapter, VLMBackbone)
