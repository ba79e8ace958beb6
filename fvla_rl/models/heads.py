"""Action heads conditioned on a token sequence (paper section 3.1 "Predict Motor Chunking", eqs. 3-5).

Both heads read conditioning tokens ``cond [B, L, Dc]`` (M_f in pretraining, the VLM states F_r in
the student) with an optional validity mask ``cond_valid [B, L]`` and optional proprio ``[B, P]``
(appended as one extra conditioning token), and predict an action chunk ``[B, H, A]``.

* :class:`OFTHead` (eq. 3): H learned action queries pool the conditioning tokens by cross-attention,
  two residual MLP blocks, a linear read-out; trained with the masked L1 (MAE) loss.
* :class:`FlowMatchingHead` (eqs. 4-5): a GR00T-style conditional flow-matching head; a DiT-style
  velocity network (timestep embedding with adaptive LayerNorm, self-attention over the noisy chunk,
  cross-attention to the conditioning tokens).

Flow-matching time direction (one convention, used in training and sampling alike):
    X^tau = tau * X + (1 - tau) * eps,   tau = 0 is pure noise, tau = 1 is the clean chunk (paper eq. 5)
    the network predicts the velocity  v = dX^tau / dtau = X - eps
    sampling integrates dX/dtau = v from tau = 0 (X^0 = eps) to tau = 1 with Euler steps.
The paper writes the target as u = eps - X, the same field with the opposite sign (it is the
velocity of the reverse time 1 - tau); we use X - eps so that training and the sampler share one
time axis. tau = time_max * (1 - s), s ~ Beta(alpha=1.5, beta=1.0): as in GR00T, the Beta's mass near
s = 1 puts more training on the noisy end, and time_max = 0.999 keeps tau < 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from fvla_rl.models.layers import CrossAttention, CrossAttentionStack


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
    """Config of :class:`OFTHead` (field names = constructor arguments)."""

    cond_dim: int = 64
    width: int = 64
    horizon: int = 16
    action_dim: int = 7
    heads: int = 4
    proprio_dim: int = 0


class OFTHead(nn.Module):
    """OFT-style regression head: ``cond [B, L, Dc] -> action chunk [B, H, A]`` (eq. 3)."""

    def __init__(self, cond_dim: int = 64, width: int = 64, horizon: int = 16, action_dim: int = 7, heads: int = 4, proprio_dim: int = 0):
        super().__init__()
        self.horizon, self.action_dim, self.proprio_dim = horizon, action_dim, proprio_dim
        self.cond = _Conditioning(cond_dim, width, proprio_dim)
        self.queries = nn.Parameter(torch.randn(horizon, width) * 0.02)
        self.pool = CrossAttention(width, heads)
        self.blocks = nn.Sequential(ResidualMLP(width, 4 * width), ResidualMLP(width, 4 * width))
        self.out = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, action_dim))

    def forward(self, cond: torch.Tensor, cond_valid: torch.Tensor | None = None, proprio: torch.Tensor | None = None) -> torch.Tensor:
        ctx, cond_valid = self.cond(cond, cond_valid, proprio)
        q = self.queries.unsqueeze(0).expand(ctx.shape[0], -1, -1)
        return self.out(self.blocks(q + self.pool(q, ctx, cond_valid)))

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
        self.mlp = nn.Sequential(nn.Linear(width, int(width * mlp_ratio)), nn.GELU(), nn.Linear(int(width * mlp_ratio), width))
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
    """Config of :class:`FlowMatchingHead` (field names = constructor arguments)."""

    cond_dim: int = 64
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
    # Documented convention, not a switch: tau=0 noise, tau=1 data, velocity target X - eps.
    time_direction: str = "noise_to_data"

    def __post_init__(self):
        if self.time_direction != "noise_to_data":
            raise ValueError("only time_direction='noise_to_data' (tau=0 noise, tau=1 data, target X - eps) is implemented")


class FlowMatchingHead(nn.Module):
    """GR00T-style flow-matching head (eqs. 4-5); ``forward`` samples a chunk ``[B, H, A]`` with Euler steps."""

    def __init__(
        self,
        cond_dim: int = 64,
        width: int = 64,
        depth: int = 2,
        heads: int = 4,
        horizon: int = 16,
        action_dim: int = 7,
        proprio_dim: int = 0,
        num_inference_steps: int = 4,
        time_beta_alpha: float = 1.5,
        time_beta_beta: float = 1.0,
        time_max: float = 0.999,
        time_direction: str = "noise_to_data",
    ):
        super().__init__()
        if time_direction != "noise_to_data":
            raise ValueError("only time_direction='noise_to_data' is implemented")
        self.horizon, self.action_dim, self.proprio_dim = horizon, action_dim, proprio_dim
        self.num_inference_steps, self.time_max = num_inference_steps, time_max
        self.register_buffer("beta_params", torch.tensor([time_beta_alpha, time_beta_beta]), persistent=False)
        self.cond = _Conditioning(cond_dim, width, proprio_dim)
        self.action_in = nn.Linear(action_dim, width)
        self.action_pos = nn.Parameter(torch.randn(1, horizon, width) * 0.02)
        self.time = TimestepEmbedding(width)
        self.blocks = nn.ModuleList(DiTBlock(width, heads) for _ in range(depth))
        self.out = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, action_dim))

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

    def loss(self, cond, actions, action_mask=None, cond_valid=None, proprio=None, noise=None, tau=None, generator=None) -> torch.Tensor:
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
    def sample(self, cond, cond_valid=None, proprio=None, noise=None, steps: int | None = None, generator=None) -> torch.Tensor:
        """Euler integration of dX/dtau = v from tau=0 (X = noise) to tau=1: ``-> [B, H, A]``."""
        steps = steps or self.num_inference_steps
        b = cond.shape[0]
        x = noise if noise is not None else torch.randn(b, self.horizon, self.action_dim, generator=generator, device=cond.device, dtype=cond.dtype)
        dt = 1.0 / steps
        for k in range(steps):
            tau = torch.full((b,), k * dt, device=x.device, dtype=x.dtype)
            x = x + dt * self.velocity(x, tau, cond, cond_valid, proprio)
        return x

    def forward(self, cond: torch.Tensor, cond_valid: torch.Tensor | None = None, proprio: torch.Tensor | None = None) -> torch.Tensor:
        return self.sample(cond, cond_valid, proprio)


ActionHead = OFTHead | FlowMatchingHead


def build_action_head(kind: str, config) -> ActionHead:
    """``kind`` is "oft" or "flow"; ``config`` the matching dataclass."""
    from dataclasses import asdict

    if kind == "oft":
        return OFTHead(**asdict(config))
    if kind == "flow":
        return FlowMatchingHead(**asdict(config))
    raise ValueError(f"action head kind must be 'oft' or 'flow', got {kind!r}")
