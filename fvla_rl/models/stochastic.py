"""Stochastic action heads and a value head for PPO fine-tuning (issue 10, docs/models.md "Stochastic heads for RL").

PPO needs a policy with a tractable log-probability; the student's heads are a regressor (OFT) and a
deterministic Euler sampler (flow). :class:`StochasticHead` wraps either, in the head's NORMALISED action space:

    OFT   a ~ N(mean[:, :k], diag(std^2))        learnable log_std [A]; only the k executed steps enter
                                                 the density (steps the env never runs carry no signal)
    flow  x_0 ~ N(0, I);  x_{i+1} = x_i + dt v(x_i, tau_i | cond) + sigma_i eps_i,   i = 0 .. S-1
          (ReinFlow / piRL "Flow-Noise": learnable log_sigma [S], one noise scale per denoising step, so each
          step is a Gaussian transition). The stored sample is the chain x_0 .. x_S [B, S+1, H, A]; the
          executed chunk is x_S[:, :k].
          log p(chain) = sum_i log N(x_{i+1}; x_i + dt v(x_i, tau_i), sigma_i^2 I)   over all H*A dims.
          The density of x_0 (a standard normal) is left out: it does not depend on the weights, so it
          cancels in PPO's ratio and has no gradient.
          entropy = sum_i H*A (0.5 log(2 pi e) + log sigma_i): the entropy of the transitions given their
          inputs (sigma does not depend on the state), i.e. the chain's entropy minus that of x_0.

std / sigma are clamped to [min_std, max_std] in log space with a straight-through gradient: the
clamped value acts, the unclamped gradient reaches the parameter, so a parameter that an update pushed
past a bound comes back as soon as the objective asks for it (a plain clamp would freeze it there).

:class:`RLActor` is what the RL stage trains: the student, its stochastic head, a :class:`ValueHead` critic
on the backbone's last-layer states, and the normaliser (proprio in, chunk out in env units). The critic
reads those states DETACHED: it does not move the backbone (docs/models.md says why).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torch.distributions import Distribution, Independent, Normal, constraints

from fvla_rl import keys
from fvla_rl.models.heads import ActionHead, FlowMatchingHead, OFTHead
from fvla_rl.models.normalizer import Normalizer, StoreNormalizers
from fvla_rl.models.policy import head_conditioning, read_observation
from fvla_rl.models.student import StudentVLA

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def _clamped_log(raw: torch.Tensor, low: float, high: float) -> torch.Tensor:
    """``raw`` clamped to [low, high] in the forward pass, with the identity as its gradient (straight-through)."""
    return raw + (raw.clamp(low, high) - raw).detach()


class FlowChainDistribution(Distribution):
    """The noise-injected Euler chain of a flow head as a distribution over chains ``[*B, S+1, H, A]``
    (batch shape ``[B]``); :meth:`log_prob` recomputes the S velocity calls on the given chain, with gradients."""

    arg_constraints: dict = {}
    support = constraints.real
    has_rsample = False

    def __init__(self, head: FlowMatchingHead, log_sigma: torch.Tensor, cond, cond_valid=None, proprio=None):
        self.head, self.log_sigma = head, log_sigma  # log_sigma [S], already clamped
        self.cond, self.cond_valid, self.proprio = cond, cond_valid, proprio
        self.steps = int(log_sigma.shape[0])
        self._dtype = next(head.parameters()).dtype
        super().__init__(batch_shape=torch.Size([cond.shape[0]]),
                         event_shape=torch.Size([self.steps + 1, head.horizon, head.action_dim]), validate_args=False)

    def _tau(self, i: int, like: torch.Tensor) -> torch.Tensor:
        return torch.full((like.shape[0],), i / self.steps, device=like.device, dtype=like.dtype)

    def _mean(self, i: int, x: torch.Tensor) -> torch.Tensor:
        """The mean of step i's transition, ``x_i + dt v(x_i, tau_i)`` (float32 for the density)."""
        v = self.head.velocity(x.to(self._dtype), self._tau(i, x), self.cond, self.cond_valid, self.proprio)
        return x + v.float() / self.steps

    def _step_log_prob(self, i: int, mean: torch.Tensor, nxt: torch.Tensor) -> torch.Tensor:
        log_s = self.log_sigma[i]
        z = (nxt - mean) * torch.exp(-log_s)
        return (-0.5 * z.pow(2) - log_s - _HALF_LOG_2PI).flatten(1).sum(-1)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """``value [B, S+1, H, A] -> [B]``: sum over steps of the Gaussian transition densities."""
        if tuple(value.shape) != (*self.batch_shape, *self.event_shape):
            raise ValueError(f"a flow chain sample is [B, S+1, H, A] = {(*self.batch_shape, *self.event_shape)}, got "
                             f"{tuple(value.shape)}: store the whole chain (RLActor writes it to {keys.ACTION_SAMPLE!r})")
        value = value.float()
        total = value.new_zeros(value.shape[0])
        for i in range(self.steps):
            total = total + self._step_log_prob(i, self._mean(i, value[:, i]), value[:, i + 1])
        return total

    def entropy(self) -> torch.Tensor:
        per_dim = self.event_shape[1] * self.event_shape[2]
        h = per_dim * (self.steps * (0.5 + _HALF_LOG_2PI) + self.log_sigma.float().sum())
        return h.expand(self.batch_shape)

    def sample_with_log_prob(self, generator: torch.Generator | None = None, noise: torch.Tensor | None = None,
                             ) -> tuple[torch.Tensor, torch.Tensor]:
        """A chain ``[B, S+1, H, A]`` and its log-probability ``[B]`` (accumulated while sampling, no recompute).
        ``noise``: x_0 ``[B, H, A]`` (default: drawn from ``generator``)."""
        b, (_, h, a) = self.batch_shape[0], self.event_shape
        dev = self.cond.device
        x = noise.float() if noise is not None else torch.randn(b, h, a, generator=generator, device=dev)
        chain, log_p = [x], x.new_zeros(b)
        for i in range(self.steps):
            mean = self._mean(i, x)
            x = mean + torch.exp(self.log_sigma[i]) * torch.randn(mean.shape, generator=generator, device=dev)
            log_p = log_p + self._step_log_prob(i, mean, x)
            chain.append(x)
        return torch.stack(chain, dim=1), log_p

    @torch.no_grad()
    def sample(self, sample_shape=torch.Size()) -> torch.Tensor:
        n = int(torch.Size(sample_shape).numel())
        chains = [self.sample_with_log_prob()[0] for _ in range(n)]
        return chains[0] if not sample_shape else torch.stack(chains).view(*sample_shape, *chains[0].shape)

    @property
    def deterministic_sample(self) -> torch.Tensor:
        """The noise-free chain from x_0 = 0 (the greedy chain: each transition at its mean; not the exact joint mode)."""
        with torch.no_grad():
            x = torch.zeros((*self.batch_shape, *self.event_shape[1:]), device=self.cond.device)
            chain = [x]
            for i in range(self.steps):
                x = self._mean(i, x)
                chain.append(x)
            return torch.stack(chain, dim=1)

    @property
    def mode(self) -> torch.Tensor:
        return self.deterministic_sample


class StochasticHead(nn.Module):
    """A student's head made stochastic (module docstring): ``dist`` for the update, ``sample`` for collection.

    ``execute_steps`` (k): how many steps of each chunk the env executes; ``init_std``: the initial std (OFT) or
    noise scale of every denoising step (flow), both in normalised action units.
    """

    def __init__(self, head: ActionHead, execute_steps: int, init_std: float = 0.1, min_std: float = 1e-3, max_std: float = 1.0):
        super().__init__()
        if not isinstance(head, (OFTHead, FlowMatchingHead)):
            raise TypeError(f"StochasticHead wraps an OFTHead or a FlowMatchingHead, got {type(head).__name__}")
        if not 1 <= int(execute_steps) <= head.horizon:
            raise ValueError(f"execute_steps must be in 1..{head.horizon} (the chunk length), got {execute_steps}")
        if not 0 < min_std <= init_std <= max_std:
            raise ValueError(f"need 0 < min_std <= init_std <= max_std, got {min_std}, {init_std}, {max_std}")
        self.head, self.execute_steps = head, int(execute_steps)
        self.min_log, self.max_log = math.log(min_std), math.log(max_std)
        self.is_flow = isinstance(head, FlowMatchingHead)
        p = next(head.parameters())
        size = head.num_inference_steps if self.is_flow else head.action_dim
        init = torch.full((size,), math.log(init_std), device=p.device, dtype=torch.float32)
        if self.is_flow:
            self.log_sigma = nn.Parameter(init)
        else:
            self.log_std = nn.Parameter(init)

    def _log_scale(self) -> torch.Tensor:
        return _clamped_log(self.log_sigma if self.is_flow else self.log_std, self.min_log, self.max_log)

    def noise_scale(self) -> float:
        """The mean std (OFT) or per-step sigma (flow) that acts, for logging."""
        return float(self._log_scale().detach().exp().mean())

    def dist(self, cond: torch.Tensor, cond_valid: torch.Tensor | None = None, proprio: torch.Tensor | None = None) -> Distribution:
        """The action distribution, batch shape ``[B]``: OFT ``Independent(Normal, 2)`` over ``[B, k, A]``;
        flow :class:`FlowChainDistribution` over ``[B, S+1, H, A]``."""
        if self.is_flow:
            return FlowChainDistribution(self.head, self._log_scale(), cond, cond_valid, proprio)
        mean = self.head(cond, cond_valid, proprio)[:, : self.execute_steps].float()
        return Independent(Normal(mean, self._log_scale().exp().expand_as(mean)), 2)

    @torch.no_grad()
    def sample(self, cond: torch.Tensor, cond_valid: torch.Tensor | None = None, proprio: torch.Tensor | None = None,
               generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(sample, log_prob [B], chunk [B, k, A])``; reproducible with ``generator`` (None: the global RNG)."""
        d = self.dist(cond, cond_valid, proprio)
        if self.is_flow:
            sample, log_prob = d.sample_with_log_prob(generator)
        else:
            mean, std = d.base_dist.loc, d.base_dist.scale
            sample = mean + std * torch.randn(mean.shape, generator=generator, device=mean.device)
            log_prob = d.log_prob(sample)
        return sample, log_prob, self.chunk_from_sample(sample)

    def chunk_from_sample(self, sample: torch.Tensor) -> torch.Tensor:
        """The executed chunk ``[B, k, A]`` (normalised) of a stored sample."""
        return sample[:, -1, : self.execute_steps] if self.is_flow else sample


class ValueHead(nn.Module):
    """Critic: ``features [B, L, D] (+ mask [B, L]) -> [B, 1]``, masked mean over L, LayerNorm, a 2-layer MLP.
    The last layer starts at zero, so a fresh critic predicts 0 (no arbitrary initial values in the advantages)."""

    def __init__(self, in_dim: int, hidden: int = 256):
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(in_dim), nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, 1))
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, features: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        x = features.to(self.net[1].weight.dtype)
        if mask is None:
            pooled = x.mean(1)
        else:
            m = mask.to(x.dtype).unsqueeze(-1)
            pooled = (x * m).sum(1) / m.sum(1).clamp_min(1.0)
        return self.net(pooled)


class RLActor(nn.Module):
    """Student + stochastic head + critic + normaliser: the module the RL stage trains (module docstring).

    ``forward(td)`` is the collection policy (no grad; a batched ``[B]`` or unbatched ``[]`` observation) and
    writes ``action_sample``, ``action_log_prob``, ``state_value`` and the executed chunk in env units under
    ``("vla_action", "chunk")``. ``get_dist(td)`` / ``value_of(td)`` recompute on a batch ``[B]`` at update time
    (what ``torchrl.objectives.ClipPPOLoss`` calls). ``generator`` seeds collection's sampling (None: global RNG; it
    must live on the actor's device). :meth:`critic` is ``value_of`` as a TensorDict module for ClipPPOLoss / GAE.

    The head is registered twice (``student.head`` and ``stochastic.head``, the same tensors), so ``state_dict()``
    names its weights under both prefixes; ``load_state_dict`` and safetensors' ``save_model`` handle the sharing.
    """

    def __init__(self, student: StudentVLA, normalizer: Normalizer, execute_steps: int, init_std: float = 0.1,
                 value_hidden: int = 256):
        super().__init__()
        if isinstance(normalizer, StoreNormalizers):
            raise TypeError(f"RLActor acts on one task with one store's statistics; this student has a mixture's "
                            f"{normalizer.names}: pass normalizer.for_task(TASK) (RLActor.from_policy_dir(dir, k, task=TASK))")
        self.student, self.normalizer = student, normalizer
        self.stochastic = StochasticHead(student.head, execute_steps, init_std)
        p = next(student.head.parameters())
        with torch.device(p.device):
            self.value = ValueHead(student.backbone.hidden_size, value_hidden)
        self.execute_steps = self.stochastic.execute_steps
        self.use_state = student.head.proprio_dim > 0
        self.generator: torch.Generator | None = None
        # what TorchRL's losses read from an actor (ClipPPOLoss picks its action / log-prob keys from these)
        self.in_keys = [keys.PIXELS, keys.INSTRUCTION] + ([keys.PROPRIO] if self.use_state else [])
        self.out_keys = [keys.ACTION_SAMPLE, keys.SAMPLE_LOG_PROB, keys.STATE_VALUE, keys.ACTION_CHUNK]
        self.dist_sample_keys, self.log_prob_keys = [keys.ACTION_SAMPLE], [keys.SAMPLE_LOG_PROB]

    @classmethod
    def from_policy_dir(cls, directory, execute_steps: int, init_std: float = 0.1, task: str | None = None,
                        value_hidden: int = 256) -> "RLActor":
        """From a student model directory with normaliser statistics (as :meth:`FutureVLAPolicy.from_pretrained`;
        a mixture's student needs ``task`` to pick its store's statistics)."""
        from fvla_rl.models.policy import FutureVLAPolicy

        policy = FutureVLAPolicy.from_pretrained(directory, task=task)
        if policy.normalizer is None:
            raise ValueError(f"{directory} was trained on a mixture of stores {policy.normalizers.names}: pass task=... "
                             "(the task RL fine-tunes on) so that the actor acts with that task's store statistics")
        return cls(policy.model, policy.normalizer, execute_steps, init_std, value_hidden)

    def features(self, pixels: torch.Tensor, instructions, proprio_raw: torch.Tensor | None = None):
        """``(cond, cond_valid, proprio_normalised, value_features [B, L, D] detached, value_mask [B, L])``."""
        proprio = self.normalizer.normalize_proprio(proprio_raw.float()) if proprio_raw is not None else None
        if self.use_state and proprio is None:
            raise ValueError(f"this student's head reads proprio: pass {keys.PROPRIO!r}")
        cond, cond_valid, named = head_conditioning(self.student, pixels, instructions)
        return cond, cond_valid, proprio, named[keys.VLM_OUTPUT].detach(), named[keys.VLM_MASK]

    def _batch(self, td: TensorDictBase):
        if td.batch_dims != 1:
            raise ValueError(f"get_dist reads a flat batch [B], got batch size {tuple(td.batch_size)}: reshape(-1) the "
                             "TensorDict first (the distribution's batch shape is [B])")
        pixels, instructions, proprio, _ = read_observation(td, self.use_state)
        return pixels, instructions, proprio

    def get_dist(self, td: TensorDictBase) -> Distribution:
        """The action distribution on a batch ``[B]`` (reads pixels, instruction, proprio; writes nothing)."""
        cond, cond_valid, proprio, _, _ = self.features(*self._batch(td))
        return self.stochastic.dist(cond, cond_valid, proprio)

    def value_of(self, td: TensorDictBase) -> torch.Tensor:
        """The critic's value ``[*batch, 1]`` of a TensorDict of any batch shape (GAE passes ``[B, T]``); the backbone
        runs without grad since the critic reads it detached."""
        shape = td.batch_size
        pixels, instructions, proprio = self._batch(td.reshape(-1))
        with torch.no_grad():
            _, _, _, feats, mask = self.features(pixels, instructions, proprio)
        return self.value(feats, mask).reshape(*shape, 1)

    @torch.no_grad()
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        pixels, instructions, proprio, unbatched = read_observation(td, self.use_state)
        cond, cond_valid, proprio, feats, mask = self.features(pixels, instructions, proprio)
        sample, log_prob, chunk = self.stochastic.sample(cond, cond_valid, proprio, generator=self.generator)
        value = self.value(feats, mask)
        chunk = self.normalizer.denormalize_actions(chunk.float())
        for key, t in ((keys.ACTION_SAMPLE, sample), (keys.SAMPLE_LOG_PROB, log_prob), (keys.STATE_VALUE, value), (keys.ACTION_CHUNK, chunk)):
            td.set(key, t[0] if unbatched else t)
        return td

    def critic(self) -> "TensorDictModuleBase":
        """:meth:`value_of` as a TensorDict module writing ``state_value`` (the critic network of ClipPPOLoss / GAE)."""
        return _Critic(self)


class _Critic(TensorDictModuleBase):
    """``td -> td[state_value] = actor.value_of(td)``; shares the actor's modules (its parameters are the actor's)."""

    def __init__(self, actor: RLActor):
        super().__init__()
        self.actor = actor
        self.in_keys, self.out_keys = list(actor.in_keys), [keys.STATE_VALUE]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td.set(keys.STATE_VALUE, self.actor.value_of(td))
        return td
