"""Action heads conditioned on a token sequence (paper section 3.1 "Predict Motor Chunking", eqs. 3-5).

Both heads read conditioning tokens ``cond [B, L, Dc]`` (see "What each head reads" below) with an optional validity
mask ``cond_valid [B, L]`` and optional proprio ``[B, P]`` (appended as one extra conditioning token), and predict an
action chunk ``[B, H, A]``.

* :class:`OFTHead` (eq. 3): H per-step features (learned queries pooling the conditioning tokens by
  cross-attention, or the student's action-query tokens), the paper's two residual MLP blocks, a linear
  read-out; trained with the masked L1 (MAE) loss.
* :class:`FlowMatchingHead` (eqs. 4-5): a GR00T-style conditional flow-matching head; a DiT-style
  velocity network (timestep embedding with adaptive LayerNorm, self-attention over the noisy chunk,
  cross-attention to the conditioning tokens).

Flow-matching time direction (one convention, used in training and sampling alike):
    X^tau = tau * X + (1 - tau) * eps,   tau = 0 is pure noise, tau = 1 is the clean chunk (paper eq. 5)
    the network predicts the velocity  v = dX^tau / dtau = X - eps
    sampling integrates dX/dtau = v from tau = 0 (X^0 = eps) to tau = 1 with Euler steps.
The paper writes the target as u = eps - X, the same field with the opposite sign (it is the
velocity of the reverse time 1 - tau); we use X - eps so that training and the sampler share one
time axis. tau = time_max * (1 - s), s ~ Beta(alpha=1.5, beta=1.0) is pi0's formula (GR00T writes
(time_max - s) / time_max); the Beta's mass near s = 1 puts more training on the noisy end, and
time_max = 0.999 keeps tau < 1.

What the paper leaves open and we chose: the OFT head's reduction of M_f to H steps (learned-query
cross-attention pooling), the flow head's sinusoidal continuous time embedding and DiT blocks, the tau
law above and 4 Euler steps at inference.

What each head reads: in pretraining both read M_f (``joint_embedding``). In the student the flow head
cross-attends to the VLM's last-layer hidden states (GR00T conditions its DiT on the VLM's output
tokens) and the OFT head reads H action-query tokens appended to the VLM input and read at the last
layer (OpenVLA-OFT's parallel decoding), ``OFTHeadConfig.reads="queries"``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from fvla_rl.models.layers import CrossAttention


def masked_mean(values: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Mean of ``values [B, H, A]`` over positions where ``mask [B, H]`` is True (all if None)."""
    if mask is None:
        return values.mean()
    m = mask.to(values.dtype).unsqueeze(-1).expand_as(values)
    return (values * m).sum() / m.sum().clamp_min(1.0)


class _Conditioning(nn.Module):
    """Projects ``cond [B, L, Dc]`` (+ proprio ``[B, P]`` as one extra token) to ``[B, L(+1), W]``."""

    def __init__(self, cond_dim: int, width: int, proprio_dim: int = 0):
        super().__init__()
        self.proj = nn.Linear(cond_dim, width)
        self.proprio = nn.Linear(proprio_dim, width) if proprio_dim > 0 else None

    def forward(self, cond, cond_valid=None, proprio=None):
        x = self.proj(cond)
        if self.proprio is not None:
            if proprio is None:
                raise ValueError("this head was built with proprio_dim > 0 and needs proprio [B, P]")
            x = torch.cat([x, self.proprio(proprio).unsqueeze(1)], dim=1)
            if cond_valid is not None:
                cond_valid = torch.cat([cond_valid, cond_valid.new_ones(cond_valid.shape[0], 1)], dim=1)
        return x, cond_valid


class ResidualMLP(nn.Module):
    """``x + MLP(LN(x))``, ``[..., W] -> [..., W]``."""

    def __init__(self, width: int, hidden: int):
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, hidden), nn.GELU(), nn.Linear(hidden, width))

    def forward(self, x):
        return x + self.net(x)


@dataclass
class OFTHeadConfig:
    """Config of :class:`OFTHead`. ``cond_dim`` is not here: it is the width of what the head reads (derived)."""

    kind: Literal["oft"] = "oft"
    width: int = 64
    horizon: int = 16
    action_dim: int = 7
    heads: int = 4
    proprio_dim: int = 0
    # What the head reads (our reading of "map M_f to the chunk"; the paper does not say how the tokens
    # are reduced): "pool" - H learned queries cross-attend to any number of conditioning tokens (M_f in
    # pretraining); "queries" - the conditioning *is* H per-step features (the student's action-query
    # tokens read at the VLM's last layer, OpenVLA-OFT's parallel decoding).
    reads: Literal["pool", "queries"] = "pool"

    def __post_init__(self):
        if self.kind != "oft":
            raise ValueError(f"OFTHeadConfig.kind is 'oft', got {self.kind!r}")
        if self.reads not in ("pool", "queries"):
            raise ValueError(f"OFT head reads must be 'pool' or 'queries', got {self.reads!r}")
        if self.width % self.heads:
            raise ValueError(f"OFT head width {self.width} must be divisible by heads {self.heads}")
        if min(self.width, self.horizon, self.action_dim) <= 0 or self.proprio_dim < 0:
            raise ValueError("OFT head width, horizon and action_dim must be positive and proprio_dim >= 0")


class OFTHead(nn.Module):
    """OFT-style regression head (eq. 3): ``cond [B, L, Dc] -> action chunk [B, H, A]``.

    ``reads="pool"``: H learned queries pool the conditioning tokens by cross-attention, then the paper's
    two residual MLP blocks and a linear read-out. ``reads="queries"``: ``cond`` is ``[B, H, Dc]`` (one
    feature per chunk step), projected and passed through the same two blocks. Proprio, if configured,
    is one extra conditioning token (pool) or added to every step (queries).
    """

    def __init__(self, config: OFTHeadConfig, cond_dim: int):
        super().__init__()
        self.config = config
        c = config
        self.horizon, self.action_dim, self.proprio_dim = c.horizon, c.action_dim, c.proprio_dim
        self.cond = _Conditioning(cond_dim, c.width, c.proprio_dim if c.reads == "pool" else 0)
        if c.reads == "pool":
            self.queries = nn.Parameter(torch.randn(c.horizon, c.width) * 0.02)
            self.pool = CrossAttention(c.width, c.heads)
        else:
            self.step_proprio = nn.Linear(c.proprio_dim, c.width) if c.proprio_dim > 0 else None
        self.blocks = nn.Sequential(ResidualMLP(c.width, 4 * c.width), ResidualMLP(c.width, 4 * c.width))
        self.out = nn.Sequential(nn.LayerNorm(c.width), nn.Linear(c.width, c.action_dim))

    def features(self, cond, cond_valid=None, proprio=None) -> torch.Tensor:
        """``[B, H, W]`` per-step features before the residual blocks."""
        if self.config.reads == "queries":
            if cond.shape[1] != self.horizon:
                raise ValueError(f"this OFT head reads {self.horizon} action-query features, got {cond.shape[1]}")
            x = self.cond.proj(cond)
            if self.step_proprio is not None:
                if proprio is None:
                    raise ValueError("this head was built with proprio_dim > 0 and needs proprio [B, P]")
                x = x + self.step_proprio(proprio).unsqueeze(1)
            return x
        ctx, cond_valid = self.cond(cond, cond_valid, proprio)
        q = self.queries.unsqueeze(0).expand(ctx.shape[0], -1, -1)
        return q + self.pool(q, ctx, cond_valid)

    def forward(
        self, cond: torch.Tensor, cond_valid: torch.Tensor | None = None, proprio: torch.Tensor | None = None
    ) -> torch.Tensor:
        return self.out(self.blocks(self.features(cond, cond_valid, proprio)))

    def loss(self, cond, actions, action_mask=None, cond_valid=None, proprio=None) -> torch.Tensor:
        """Masked L1 between the predicted and the target chunk ``[B, H, A]`` (mask ``[B, H]``)."""
        return masked_mean((self(cond, cond_valid, proprio) - actions).abs(), action_mask)


class TimestepEmbedding(nn.Module):
    """Sinusoidal embedding of tau in [0, 1] (scaled by 1000, as in DiT) followed by an MLP: ``[B] -> [B, W]``."""

    def __init__(self, width: int, freq_dim: int = 256):
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = nn.Sequential(nn.Linear(freq_dim, width), nn.SiLU(), nn.Linear(width, width))

    def forward(self, tau: torch.Tensor) -> torch.Tensor:
        half = self.freq_dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=tau.device, dtype=torch.float32) / half)
        args = tau.float().unsqueeze(-1) * 1000.0 * freqs
        return self.mlp(torch.cat([torch.cos(args), torch.sin(args)], dim=-1).to(self.mlp[0].weight.dtype))


class DiTBlock(nn.Module):
    """adaLN-modulated self-attention over the chunk, cross-attention to the conditioning, MLP."""

    def __init__(self, width: int, heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False)
        self.self_attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.cross = CrossAttention(width, heads)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False)
        self.mlp = nn.Sequential(
            nn.Linear(width, int(width * mlp_ratio)), nn.GELU(), nn.Linear(int(width * mlp_ratio), width)
        )
        self.ada = nn.Linear(width, 6 * width)
        nn.init.zeros_(self.ada.weight)
        nn.init.zeros_(self.ada.bias)

    def forward(self, x, t_emb, ctx, ctx_valid=None):
        s1, b1, g1, s2, b2, g2 = self.ada(nn.functional.silu(t_emb)).unsqueeze(1).chunk(6, dim=-1)
        h = self.norm1(x) * (1 + s1) + b1
        x = x + (1 + g1) * self.self_attn(h, h, h, need_weights=False)[0]
        x = x + self.cross(x, ctx, ctx_valid)
        h = self.norm2(x) * (1 + s2) + b2
        return x + (1 + g2) * self.mlp(h)


@dataclass
class FlowHeadConfig:
    """Config of :class:`FlowMatchingHead`. ``cond_dim`` is derived from what the head reads.

    Choices of ours, not the paper's: the sinusoidal continuous time embedding, ``num_inference_steps=4``
    (GR00T's default), and tau = time_max * (1 - s), s ~ Beta(1.5, 1) (pi0's sampling formula; GR00T
    writes (time_max - s) / time_max). The time direction is fixed (module docstring), not a switch.
    """

    kind: Literal["flow"] = "flow"
    width: int = 64
    depth: int = 2
    heads: int = 4
    horizon: int = 16
    action_dim: int = 7
    proprio_dim: int = 0
    num_inference_steps: int = 4
    time_beta_alpha: float = 1.5
    time_beta_beta: float = 1.0
    time_max: float = 0.999

    def __post_init__(self):
        if self.kind != "flow":
            raise ValueError(f"FlowHeadConfig.kind is 'flow', got {self.kind!r}")
        if self.width % self.heads:
            raise ValueError(f"flow head width {self.width} must be divisible by heads {self.heads}")
        if self.num_inference_steps < 1:
            raise ValueError(f"num_inference_steps must be >= 1, got {self.num_inference_steps}")
        if not 0 < self.time_max <= 1 or self.time_beta_alpha <= 0 or self.time_beta_beta <= 0:
            raise ValueError("time_max must be in (0, 1] and the Beta parameters positive")


class FlowMatchingHead(nn.Module):
    """GR00T-style flow-matching head (eqs. 4-5); ``forward`` samples a chunk ``[B, H, A]`` with Euler steps."""

    def __init__(self, config: FlowHeadConfig, cond_dim: int):
        super().__init__()
        self.config = c = config
        self.horizon, self.action_dim, self.proprio_dim = c.horizon, c.action_dim, c.proprio_dim
        self.num_inference_steps, self.time_max = c.num_inference_steps, c.time_max
        self.register_buffer("beta_params", torch.tensor([c.time_beta_alpha, c.time_beta_beta]), persistent=False)
        self.cond = _Conditioning(cond_dim, c.width, c.proprio_dim)
        self.action_in = nn.Linear(c.action_dim, c.width)
        self.action_pos = nn.Parameter(torch.randn(1, c.horizon, c.width) * 0.02)
        self.time = TimestepEmbedding(c.width)
        self.blocks = nn.ModuleList(DiTBlock(c.width, c.heads) for _ in range(c.depth))
        self.out = nn.Sequential(nn.LayerNorm(c.width), nn.Linear(c.width, c.action_dim))

    def sample_tau(self, batch: int, generator: torch.Generator | None = None, device=None) -> torch.Tensor:
        """``[batch]`` flow times, tau = time_max * (1 - s), s ~ Beta(alpha, beta)."""
        a, b = (float(v) for v in self.beta_params)
        # Beta via two Gammas so that a torch.Generator gives reproducible draws.
        ga = torch._standard_gamma(torch.full((batch,), a, device=device), generator=generator)
        gb = torch._standard_gamma(torch.full((batch,), b, device=device), generator=generator)
        return self.time_max * (1.0 - ga / (ga + gb))

    def velocity(self, x_tau, tau, cond, cond_valid=None, proprio=None) -> torch.Tensor:
        """v_theta(X^tau, tau | cond): ``[B, H, A], [B], [B, L, Dc] -> [B, H, A]``."""
        ctx, ctx_valid = self.cond(cond, cond_valid, proprio)
        t_emb = self.time(tau)
        x = self.action_in(x_tau) + self.action_pos
        for block in self.blocks:
            x = block(x, t_emb, ctx, ctx_valid)
        return self.out(x)

    def loss(
        self, cond, actions, action_mask=None, cond_valid=None, proprio=None, noise=None, tau=None, generator=None
    ) -> torch.Tensor:
        """Masked MSE between v_theta(X^tau) and X - eps (eq. 4 with our time direction)."""
        b = actions.shape[0]
        if noise is None:
            noise = torch.randn(actions.shape, generator=generator, device=actions.device, dtype=actions.dtype)
        if tau is None:
            tau = self.sample_tau(b, generator, actions.device).to(actions.dtype)
        t = tau.view(b, 1, 1)
        x_tau = t * actions + (1.0 - t) * noise  # eq. 5
        target = actions - noise
        return masked_mean((self.velocity(x_tau, tau, cond, cond_valid, proprio) - target).pow(2), action_mask)

    @torch.no_grad()
    def sample(
        self, cond, cond_valid=None, proprio=None, noise=None, steps: int | None = None, generator=None
    ) -> torch.Tensor:
        """Euler integration of dX/dtau = v from tau=0 (X = noise) to tau=1: ``-> [B, H, A]``."""
        steps = steps or self.num_inference_steps
        b = cond.shape[0]
        x = (
            noise
            if noise is not None
            else torch.randn(
                b, self.horizon, self.action_dim, generator=generator, device=cond.device, dtype=cond.dtype
            )
        )
        dt = 1.0 / steps
        for k in range(steps):
            tau = torch.full((b,), k * dt, device=x.device, dtype=x.dtype)
            x = x + dt * self.velocity(x, tau, cond, cond_valid, proprio)
        return x

    def forward(
        self, cond: torch.Tensor, cond_valid: torch.Tensor | None = None, proprio: torch.Tensor | None = None
    ) -> torch.Tensor:
        return self.sample(cond, cond_valid, proprio)


ActionHead = OFTHead | FlowMatchingHead
HeadConfig = OFTHeadConfig | FlowHeadConfig
HEADS: dict[str, tuple[type, type]] = {"oft": (OFTHeadConfig, OFTHead), "flow": (FlowHeadConfig, FlowMatchingHead)}


def head_config(kind_or_dict: str | dict, **overrides) -> HeadConfig:
    """The head config of a kind ("oft" / "flow"), or rebuilt from its ``asdict`` (which carries ``kind``)."""
    d = dict(kind_or_dict) if isinstance(kind_or_dict, dict) else {"kind": kind_or_dict}
    d.update(overrides)
    kind = d.get("kind")
    if kind not in HEADS:
        raise ValueError(f"action head kind must be one of {sorted(HEADS)}, got {kind!r}")
    return HEADS[kind][0](**d)


def build_action_head(config: HeadConfig, cond_dim: int) -> ActionHead:
    """The one place that maps a head config to its module."""
    for cfg_cls, head_cls in HEADS.values():
        if isinstance(config, cfg_cls):
            return head_cls(config, cond_dim)
    raise TypeError(f"not an action head config: {config!r}")
