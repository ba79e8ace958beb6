"""The plain visuomotor reference policy: a small CNN per camera view, an MLP over both views' features and the
proprioception, one action chunk out (no language, no future guidance, no pretraining).

    pixels [B, V, 3, R, R] uint8, proprio [B, P] (normalised)
      -> per view: 4 conv layers (3x3, stride 2, GELU) -> flatten -> linear   [B, V, F]
      -> MLP over [views..., proprio]                                         [B, H, A] (normalised units)

It is the floor every results table reads the students against (design "evaluate"): trained by the same loop
(:func:`fvla_rl.runs.train.fit`), on the same store, windows, normaliser and augmentation as the students, saved in
the same model-directory format and evaluated by the same evaluator through
:class:`fvla_rl.models.policy.FutureVLAPolicy`. The loss is the OFT head's masked L1 on the chunk. It ignores the
instruction: a table of one task per store loses nothing by that, a multi-task store makes the gap visible.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from torch import nn

from fvla_rl.models.checkpoint import load_weights, read_config, save_model
from fvla_rl.models.heads import masked_mean


@dataclass
class ReferenceConfig:
    """Sizes of :class:`ReferencePolicyNet` (``resolution``, ``num_views`` and ``proprio_dim`` are the store's)."""

    channels: list[int] = field(default_factory=lambda: [32, 64, 128, 128])  # conv layers per view, stride 2 each
    view_features: int = 256
    width: int = 512  # MLP hidden width
    layers: int = 2  # hidden MLP layers
    horizon: int = 16
    action_dim: int = 7
    proprio_dim: int = (
        21  # the env's (envs.maniskill.PROPRIO_DIM: qpos, qvel, goal); the stage sets the store's; 0: none
    )
    num_views: int = 2
    resolution: int = 64

    def __post_init__(self):
        if not self.channels or min(self.channels) < 1:
            raise ValueError(f"channels must list at least one positive conv width, got {self.channels}")
        if (
            min(
                self.view_features,
                self.width,
                self.layers,
                self.horizon,
                self.action_dim,
                self.num_views,
                self.resolution,
            )
            < 1
        ):
            raise ValueError("view_features, width, layers, horizon, action_dim, num_views and resolution must be >= 1")
        if self.proprio_dim < 0:
            raise ValueError(f"proprio_dim must be >= 0, got {self.proprio_dim}")


class ViewEncoder(nn.Module):
    """``[B, 3, R, R]`` float in [-1, 1] -> ``[B, F]``."""

    def __init__(self, channels: list[int], features: int, resolution: int):
        super().__init__()
        layers, c_in, size = [], 3, resolution
        for c in channels:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.GELU()]
            c_in, size = c, (size + 1) // 2
        self.conv = nn.Sequential(*layers)
        self.out = nn.Sequential(nn.Flatten(), nn.Linear(c_in * size * size, features), nn.LayerNorm(features))

    def forward(self, x):
        return self.out(self.conv(x))


class ReferencePolicyNet(nn.Module):
    """The reference policy's network (module docstring): ``(pixels, proprio) -> chunk [B, H, A]``."""

    KIND = "reference"

    def __init__(self, config: ReferenceConfig):
        super().__init__()
        self.config = c = config
        self.horizon, self.action_dim, self.proprio_dim = c.horizon, c.action_dim, c.proprio_dim
        self.views = nn.ModuleList(ViewEncoder(c.channels, c.view_features, c.resolution) for _ in range(c.num_views))
        dims = [c.num_views * c.view_features + c.proprio_dim] + [c.width] * c.layers
        mlp = []
        for a, b in zip(dims[:-1], dims[1:]):
            mlp += [nn.Linear(a, b), nn.GELU()]
        self.mlp = nn.Sequential(*mlp, nn.Linear(dims[-1], c.horizon * c.action_dim))

    def forward(self, pixels: torch.Tensor, proprio: torch.Tensor | None = None) -> torch.Tensor:
        if pixels.ndim != 5 or pixels.shape[1] != len(self.views):
            raise ValueError(f"expected pixels [B, {len(self.views)}, 3, R, R], got {tuple(pixels.shape)}")
        x = pixels.float() / 127.5 - 1.0
        feats = [enc(x[:, v]) for v, enc in enumerate(self.views)]
        if self.proprio_dim:
            if proprio is None:
                raise ValueError(f"this reference policy reads proprio [B, {self.proprio_dim}]")
            feats.append(proprio.float())
        return self.mlp(torch.cat(feats, -1)).view(-1, self.horizon, self.action_dim)

    def predict_chunk(self, pixels, instructions, proprio=None, generator=None) -> torch.Tensor:
        """What :class:`~fvla_rl.models.policy.FutureVLAPolicy` calls: the chunk in normalised units (the
        instruction is not read)."""
        return self(pixels, proprio)

    def loss(self, pixels, proprio, actions, action_mask=None) -> torch.Tensor:
        """Masked L1 between the predicted and the target chunk ``[B, H, A]`` (the OFT head's loss)."""
        return masked_mean((self(pixels, proprio) - actions).abs(), action_mask)

    def save_pretrained(self, directory: str | Path, extra: dict | None = None) -> Path:
        return save_model(directory, self.KIND, {"reference": asdict(self.config)}, self, extra)

    @classmethod
    def from_pretrained(cls, directory: str | Path, device: str = "cpu") -> "ReferencePolicyNet":
        raw = read_config(directory, cls.KIND)
        return load_weights(cls(ReferenceConfig(**raw["config"]["reference"])), directory, device)
