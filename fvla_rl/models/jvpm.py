"""The Joint Visuomotor Predictive model of pretraining (paper section 3.1, fig. 2a) as one saveable unit:
gated encoder + reconstruction decoder + action head on M_f.

    clip_tokens [B, N, C] -> JointVisuomotorEncoder -> V_f -> ReconstructionDecoder -> V_r   (L_I)
                                                    -> M_f -> action head           -> chunk (L_A)

Its model directory (:mod:`fvla_rl.models.checkpoint`, kind ``"jvpm"``) is what pretraining writes and what
post-training loads as the frozen teacher (:meth:`fvla_rl.models.teacher.Teacher.from_pretrained`). The
token layout and token width travel with it, so a teacher refuses clips of another geometry.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from torch import nn

from fvla_rl.models.checkpoint import load_weights, read_config, save_model
from fvla_rl.models.gating import GatedEncoderConfig, JointVisuomotorEncoder, TokenLayout
from fvla_rl.models.heads import FlowHeadConfig, HeadConfig, build_action_head, head_config
from fvla_rl.models.reconstruction import ReconstructionConfig, ReconstructionDecoder


@dataclass
class JVPMConfig:
    """The pretrain model's component configs (geometry comes from the tokenizer's :class:`TokenLayout`)."""

    encoder: GatedEncoderConfig = field(default_factory=GatedEncoderConfig)
    decoder: ReconstructionConfig = field(default_factory=ReconstructionConfig)
    head: HeadConfig = field(default_factory=FlowHeadConfig)

    def __post_init__(self):
        if isinstance(self.encoder, dict):
            self.encoder = GatedEncoderConfig(**self.encoder)
        if isinstance(self.decoder, dict):
            self.decoder = ReconstructionConfig(**self.decoder)
        if isinstance(self.head, dict):
            self.head = head_config(self.head)
        if getattr(self.head, "reads", "pool") != "pool":
            raise ValueError("the pretrain OFT head reads M_f tokens: set head.reads='pool'")


class JVPModel(nn.Module):
    """``encoder`` (V_f, M_f), ``decoder`` (None for ablation "motor_only") and ``head`` (on M_f)."""

    KIND = "jvpm"

    def __init__(
        self, config: JVPMConfig, layout: TokenLayout, token_dim: int = 48, device: str | torch.device | None = None
    ):
        super().__init__()
        self.config, self.layout, self.token_dim = config, layout, token_dim
        with torch.device(device or "cpu"):
            self.encoder = JointVisuomotorEncoder(config.encoder, layout, token_dim)
            width = config.encoder.width
            self.decoder = (
                ReconstructionDecoder(config.decoder, width, token_dim, layout.num_target_tokens)
                if self.encoder.has_visual_stream
                else None
            )
            self.head = build_action_head(config.head, width)

    def save_pretrained(self, directory: str | Path, extra: dict | None = None) -> Path:
        config = {"jvpm": asdict(self.config), "layout": asdict(self.layout), "token_dim": self.token_dim}
        return save_model(directory, self.KIND, config, self, extra)

    @classmethod
    def from_pretrained(cls, directory: str | Path, device: str = "cpu") -> "JVPModel":
        raw = read_config(directory, cls.KIND)["config"]
        model = cls(JVPMConfig(**raw["jvpm"]), TokenLayout(**raw["layout"]), raw["token_dim"])
        return load_weights(model, directory, device)
