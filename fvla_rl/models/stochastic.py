"""Stochastic action heads and a value head for PPO fine-tuning (issue 10, docs/models.md "Stochastic heads for RL").

PPO needs a policy with a tractable log-probability; the student's heads are a regressor (OFT) and a
deterministic Euler sampler (flow). :class:`StochasticHead` wraps either, in the head's NORMALISED action space.
Only the chunk steps the env executes are random and scored: the first ``k = execute_steps`` of the H steps, and
of those only the ``n`` a macro-step ran when its episode ended inside the chunk (``executed [B]``, 1..k,
``fvla_rl.envs.chunks.executed_steps``; None: all k). The log-probability of a macro-step is one term per
scored (step, action dim) entry, n*A terms for both heads, so the two heads' PPO ratios live on one scale:

    OFT   a ~ N(mean[:, :k], diag(std^2))        learnable log_std [A]
          log pi = sum_{j<n, a} log N(a_ja; mean_ja, std_a^2)          the exact density of the n steps run
                   (steps n..k-1 are independent of them given the state, so leaving them out is exact marginalising)
    flow  x_0 ~ N(0, I) [H, A];   for i = 0 .. S-1 (ReinFlow / piRL "Flow-Noise", learnable log_sigma [S]):
             m_i = x_i + dt v(x_i, tau_i | cond)
             x_{i+1}[:k] = m_i[:k] + sigma_i eps_i       the executed steps: a Gaussian transition
             x_{i+1}[k:] = m_i[k:]                        the steps the env never runs: no noise (deterministic)
          The stored sample is the chain x_0 .. x_S [B, S+1, H, A]; the executed chunk is x_S[:, :k].
          log pi = sum_{j<n, a} (1/S) sum_i log N(x_{i+1,ja}; m_{i,ja}, sigma_i^2)

Why the flow head is scored this way (and not over every Euler step x all H steps x A dims, S*H*A terms):

* **Noise only where it is scored.** The unexecuted steps carry no reward, so they get no noise; every random
  number the sampler draws is then in the log-probability, and for a full chunk (n = k) it is the exact density
  of the chain (x_0's standard normal, which does not depend on the weights, left out: it cancels in the ratio).
  The log-probability recomputes x_{i+1}[k:] = m_i[k:] from the current weights instead of reading the stored
  values, so those stored values are never scored (tested: changing them leaves the log-prob unchanged).
* **A chunk cut at n < k** (the episode ended inside it): only its n steps are scored. Its steps n..k-1 were
  sampled but never run; the chain's density of the n steps alone would integrate over their intermediate values
  x_1..x_{S-1}[n:k], which feed the later velocity calls, and has no closed form. The log-prob conditions on the
  stored values instead (a surrogate; at most one chunk per episode, the last).
* **The mean over the S denoising steps** (RLinf's flow-noise PPO): (1/S) times the chain's log-density, so the
  flow ratio is the geometric mean of its S transition ratios and has n*A terms as the OFT Gaussian's has. The
  policy gradient at ratio 1 is 1/S times the exact one (a constant the learning rate absorbs); the clip range
  acts per transition. Summing the S transitions instead gave ratios S times as sensitive to the same update, and
  a clip fraction of 0.7 in the first long run (docs/results.md).

The entropy uses the same terms: OFT sum_{j<n, a} (0.5 log(2 pi e) + log std_a); flow n*A*(0.5 log(2 pi e) + mean_i
log sigma_i), the mean over denoising steps of the scored transitions' entropies (sigma does not depend on the
state). The KL anchor (fvla_rl.objectives.ppo) reads the same log-probabilities, so ratio, entropy and KL agree.

std / sigma are clamped to [min_std, max_std] in log space with a straight-through gradient: the
clamped value acts, the unclamped gradient reaches the parameter, so a parameter that an update pushed
past a bound comes back as soon as the objective asks for it (a plain clamp would freeze it there).

:class:`RLActor` is what the RL stage trains: the student, its stochastic head, a :class:`ValueHead` critic
on the backbone's last-layer states, and the normaliser (proprio in, chunk out in env units). The critic
reads those states DETACHED: it does not move the backbone (docs/models.md says why). It predicts values in the
units of its running value-target statistics (PopArt-style, :meth:`ValueHead.update_target_stats`).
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
from fvla_rl.models.policy import FutureVLAPolicy, head_conditioning, read_observation
from fvla_rl.models.student import StudentVLA

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def _clamped_log(raw: torch.Tensor, low: float, high: float) -> torch.Tensor:
    """``raw`` clamped to [low, high] in the forward pass, with the identity as its gradient (straight-through)."""
    return raw + (raw.clamp(low, high) - raw).detach()


def executed_mask(executed: torch.Tensor | None, batch: int, k: int, device) -> torch.Tensor:
    """``[B, k]`` float: 1 at the chunk steps each sample's macro-step ran (``executed [B]`` in 1..k; None: all k)."""
    if executed is None:
        return torch.ones(batch, k, device=device)
    n = executed.reshape(-1).to(device)
    if n.shape[0] != batch or (n < 1).any() or (n > k).any():
        raise ValueError(
            f"executed steps must be [B] = [{batch}] in 1..{k} (execute_steps), got shape "
            f"{tuple(executed.shape)} and values {n.unique().tolist()}"
        )
    return (torch.arange(k, device=device) < n.unsqueeze(-1)).float()


class ExecutedGaussian(Independent):
    """The OFT head's Gaussian over the executed chunk ``[B, k, A]`` (batch shape ``[B]``), scored on each sample's
    first n steps: :meth:`step_log_prob` ``[B, k]`` per chunk step, :meth:`log_prob` their sum over the steps run."""

    def __init__(self, loc: torch.Tensor, scale: torch.Tensor, executed: torch.Tensor | None = None):
        super().__init__(Normal(loc, scale), 2, validate_args=False)
        self.mask = executed_mask(executed, loc.shape[0], loc.shape[1], loc.device)

    def step_log_prob(self, value: torch.Tensor) -> torch.Tensor:
        return self.base_dist.log_prob(value).sum(-1)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        return (self.step_log_prob(value) * self.mask).sum(-1)

    def entropy(self) -> torch.Tensor:
        return (self.base_dist.entropy().sum(-1) * self.mask).sum(-1)


class FlowChainDistribution(Distribution):
    """The noise-injected Euler chain of a flow head as a distribution over chains ``[*B, S+1, H, A]``
    (batch shape ``[B]``), noisy on the first ``execute_steps`` chunk steps only; :meth:`log_prob` recomputes the
    S velocity calls on the given chain, with gradients, and scores the steps run (module docstring)."""

    arg_constraints: dict = {}
    support = constraints.real
    has_rsample = False

    def __init__(
        self,
        head: FlowMatchingHead,
        log_sigma: torch.Tensor,
        execute_steps: int,
        cond,
        cond_valid=None,
        proprio=None,
        executed: torch.Tensor | None = None,
    ):
        self.head, self.log_sigma = head, log_sigma  # log_sigma [S], already clamped
        self.cond, self.cond_valid, self.proprio = cond, cond_valid, proprio
        self.steps, self.execute_steps = int(log_sigma.shape[0]), int(execute_steps)
        self._dtype = next(head.parameters()).dtype
        super().__init__(
            batch_shape=torch.Size([cond.shape[0]]),
            event_shape=torch.Size([self.steps + 1, head.horizon, head.action_dim]),
            validate_args=False,
        )
        self.mask = executed_mask(executed, cond.shape[0], self.execute_steps, cond.device)

    def _tau(self, i: int, like: torch.Tensor) -> torch.Tensor:
        return torch.full((like.shape[0],), i / self.steps, device=like.device, dtype=like.dtype)

    def _mean(self, i: int, x: torch.Tensor) -> torch.Tensor:
        """The mean of step i's transition, ``x_i + dt v(x_i, tau_i)`` ``[B, H, A]`` (float32 for the density)."""
        v = self.head.velocity(x.to(self._dtype), self._tau(i, x), self.cond, self.cond_valid, self.proprio)
        return x + v.float() / self.steps

    def _transition_log_prob(self, i: int, mean: torch.Tensor, nxt: torch.Tensor) -> torch.Tensor:
        """``[B, k, A]`` executed entries -> ``[B, k]``: step i's Gaussian log-density per chunk step."""
        log_s = self.log_sigma[i]
        z = (nxt - mean) * torch.exp(-log_s)
        return (-0.5 * z.pow(2) - log_s - _HALF_LOG_2PI).sum(-1)

    def _next(self, executed_part: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
        """x_{i+1}: the executed steps as drawn (or stored), the others the transition's mean (no noise there)."""
        return torch.cat([executed_part, mean[:, self.execute_steps :]], 1)

    def step_log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """``value [B, S+1, H, A] -> [B, k]``: per executed chunk step, the mean over the S denoising steps of the
        transition log-densities summed over A. Reads x_0 and the executed steps of x_1..x_S; recomputes the rest."""
        if tuple(value.shape) != (*self.batch_shape, *self.event_shape):
            raise ValueError(
                f"a flow chain sample is [B, S+1, H, A] = {(*self.batch_shape, *self.event_shape)}, got "
                f"{tuple(value.shape)}: store the whole chain (RLActor writes it to {keys.ACTION_SAMPLE!r})"
            )
        value, k = value.float(), self.execute_steps
        x, total = value[:, 0], value.new_zeros(value.shape[0], k)
        for i in range(self.steps):
            mean, nxt = self._mean(i, x), value[:, i + 1, :k]
            total = total + self._transition_log_prob(i, mean[:, :k], nxt)
            x = self._next(nxt, mean)
        return total / self.steps

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """``value [B, S+1, H, A] -> [B]``: :meth:`step_log_prob` summed over the chunk steps each sample ran."""
        return (self.step_log_prob(value) * self.mask).sum(-1)

    def entropy(self) -> torch.Tensor:
        per_entry = 0.5 + _HALF_LOG_2PI + self.log_sigma.float().mean()
        return self.event_shape[2] * per_entry * self.mask.sum(-1)

    def sample_with_log_prob(
        self,
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """A chain ``[B, S+1, H, A]`` and its :meth:`step_log_prob` ``[B, k]`` (accumulated while sampling, no
        recompute). ``noise``: x_0 ``[B, H, A]`` (default: drawn from ``generator``)."""
        b, (_, h, a), k = self.batch_shape[0], self.event_shape, self.execute_steps
        dev = self.cond.device
        x = noise.float() if noise is not None else torch.randn(b, h, a, generator=generator, device=dev)
        chain, log_p = [x], x.new_zeros(b, k)
        for i in range(self.steps):
            mean = self._mean(i, x)
            drawn = mean[:, :k] + torch.exp(self.log_sigma[i]) * torch.randn(b, k, a, generator=generator, device=dev)
            log_p = log_p + self._transition_log_prob(i, mean[:, :k], drawn)
            x = self._next(drawn, mean)
            chain.append(x)
        return torch.stack(chain, dim=1), log_p / self.steps

    @torch.no_grad()
    def sample(self, sample_shape=torch.Size()) -> torch.Tensor:
        n = int(torch.Size(sample_shape).numel())
        chains = [self.sample_with_log_prob()[0] for _ in range(n)]
        return chains[0] if not sample_shape else torch.stack(chains).view(*sample_shape, *chains[0].shape)

    @property
    def deterministic_sample(self) -> torch.Tensor:
        """The noise-free chain from x_0 = 0 (the greedy chain: each transition at its mean; not the exact joint
        mode)."""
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

    def __init__(
        self, head: ActionHead, execute_steps: int, init_std: float = 0.1, min_std: float = 1e-3, max_std: float = 1.0
    ):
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

    @property
    def log_scale(self) -> nn.Parameter:
        """The learnable noise parameter: ``log_sigma`` [S] (flow) or ``log_std`` [A] (OFT); the RL stage gives it
        its own optimiser group (``sigma_lr``)."""
        return self.log_sigma if self.is_flow else self.log_std

    def _log_scale(self) -> torch.Tensor:
        return _clamped_log(self.log_scale, self.min_log, self.max_log)

    def noise_scale(self) -> float:
        """The mean std (OFT) or per-step sigma (flow) that acts, for logging."""
        return float(self._log_scale().detach().exp().mean())

    def dist(
        self,
        cond: torch.Tensor,
        cond_valid: torch.Tensor | None = None,
        proprio: torch.Tensor | None = None,
        executed: torch.Tensor | None = None,
    ) -> Distribution:
        """The action distribution, batch shape ``[B]``: OFT :class:`ExecutedGaussian` over ``[B, k, A]``;
        flow :class:`FlowChainDistribution` over ``[B, S+1, H, A]``. ``executed [B]``: env steps each sample's
        macro-step ran (1..k; None: all k), the chunk steps its log-probability and entropy score."""
        if self.is_flow:
            return FlowChainDistribution(
                self.head, self._log_scale(), self.execute_steps, cond, cond_valid, proprio, executed
            )
        mean = self.head(cond, cond_valid, proprio)[:, : self.execute_steps].float()
        return ExecutedGaussian(mean, self._log_scale().exp().expand_as(mean), executed)

    @torch.no_grad()
    def sample(
        self,
        cond: torch.Tensor,
        cond_valid: torch.Tensor | None = None,
        proprio: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(sample, log_prob [B], chunk [B, k, A], step_log_prob [B, k])``: ``log_prob`` scores all k executed steps,
        ``step_log_prob`` per chunk step (the learner sums the steps a macro-step ran). Reproducible with ``generator``
        (None: the global RNG)."""
        d = self.dist(cond, cond_valid, proprio)
        if self.is_flow:
            sample, step_log_prob = d.sample_with_log_prob(generator)
        else:
            mean, std = d.base_dist.loc, d.base_dist.scale
            sample = mean + std * torch.randn(mean.shape, generator=generator, device=mean.device)
            step_log_prob = d.step_log_prob(sample)
        return sample, step_log_prob.sum(-1), self.chunk_from_sample(sample), step_log_prob

    def chunk_from_sample(self, sample: torch.Tensor) -> torch.Tensor:
        """The executed chunk ``[B, k, A]`` (normalised) of a stored sample."""
        return sample[:, -1, : self.execute_steps] if self.is_flow else sample


class ValueHead(nn.Module):
    """Critic: ``features [B, L, D] (+ mask [B, L]) -> [B, 1]``, masked mean over L, LayerNorm, a 2-layer MLP.
    The last layer starts at zero, so a fresh critic predicts 0 (no arbitrary initial values in the advantages).

    Value normalisation (PopArt-style, van Hasselt et al. 2016): the MLP predicts the value in units of running
    value-target statistics (``target_mean``, ``target_std``, buffers: checkpointed and pushed with the weights), and
    :meth:`forward` returns ``target_mean + target_std * mlp``. The critic loss compares :meth:`normalized` with
    :meth:`normalize` (target), so its scale does not depend on the return's (a dense chunk return sums up to
    100 per-step rewards, a sparse one is 0 or 1). :meth:`update_target_stats` moves the statistics and rescales
    the last layer so that :meth:`forward` is unchanged by the move."""

    MIN_STD = 1e-2  # a batch of equal targets (all 0: no success yet under a sparse reward) does not blow up the scale

    def __init__(self, in_dim: int, hidden: int = 256):
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(in_dim), nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, 1))
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)
        self.register_buffer("target_mean", torch.zeros(()))
        self.register_buffer("target_std", torch.ones(()))
        self.register_buffer("target_batches", torch.zeros((), dtype=torch.long))

    def normalized(self, features: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """The MLP's output ``[B, 1]``: the value in units of the target statistics."""
        x = features.to(self.net[1].weight.dtype)
        if mask is None:
            pooled = x.mean(1)
        else:
            m = mask.to(x.dtype).unsqueeze(-1)
            pooled = (x * m).sum(1) / m.sum(1).clamp_min(1.0)
        return self.net(pooled)

    def forward(self, features: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        return self.target_mean + self.target_std * self.normalized(features, mask).float()

    def normalize(self, value: torch.Tensor) -> torch.Tensor:
        """A value (target) in the units :meth:`normalized` predicts."""
        return (value - self.target_mean) / self.target_std

    @torch.no_grad()
    def update_target_stats(self, targets: torch.Tensor, min_weight: float = 0.1) -> None:
        """Blend this batch's target mean and second moment into the statistics with weight max(1/n, ``min_weight``),
        n counting the batches so far (the plain average of the first 1/min_weight batches, then an exponential
        average over about as many: the returns grow as the policy learns), and rescale the last layer so that every
        :meth:`forward` output stays what it was (PopArt's "preserving outputs")."""
        t = targets.detach().float().reshape(-1)
        n = int(self.target_batches) + 1
        w = max(1.0 / n, min_weight)
        mean, std = self.target_mean.clone(), self.target_std.clone()
        new_mean = (1 - w) * mean + w * t.mean()
        second = (1 - w) * (std.pow(2) + mean.pow(2)) + w * t.pow(2).mean()
        new_std = (second - new_mean.pow(2)).clamp_min(self.MIN_STD**2).sqrt()
        last = self.net[-1]
        last.weight.mul_((std / new_std).to(last.weight.dtype))
        last.bias.copy_(((std * last.bias.float() + mean - new_mean) / new_std).to(last.bias.dtype))
        self.target_mean.copy_(new_mean)
        self.target_std.copy_(new_std)
        self.target_batches.fill_(n)


class RLActor(nn.Module):
    """Student + stochastic head + critic + normaliser: the module the RL stage trains (module docstring).

    ``forward(td)`` is the collection policy (no grad; a batched ``[B]`` or unbatched ``[]`` observation) and
    writes ``action_sample``, ``action_log_prob`` (all k executed steps), ``action_step_log_prob`` (per chunk step),
    ``state_value`` and the executed chunk in env units under ``("vla_action", "chunk")``. ``get_dist(td)`` /
    ``value_of(td)`` recompute on a batch ``[B]`` at update time (what ``torchrl.objectives.ClipPPOLoss`` calls);
    ``get_dist`` scores the steps ``td["executed_steps"]`` says each macro-step ran (all k without it). ``generator``
    seeds collection's sampling (None: global RNG; it must live on the actor's device). :meth:`critic` is ``value_of``
    as a TensorDict module for ClipPPOLoss / GAE.

    The head is registered twice (``student.head`` and ``stochastic.head``, the same tensors), so ``state_dict()``
    names its weights under both prefixes; ``load_state_dict`` and safetensors' ``save_model`` handle the sharing.
    """

    def __init__(
        self,
        student: StudentVLA,
        normalizer: Normalizer,
        execute_steps: int,
        init_std: float = 0.1,
        value_hidden: int = 256,
    ):
        super().__init__()
        if isinstance(normalizer, StoreNormalizers):
            raise TypeError(
                f"RLActor acts on one task with one store's statistics; this student has a mixture's "
                f"{normalizer.names}: pass normalizer.for_task(TASK) (RLActor.from_policy_dir(dir, k, task=TASK))"
            )
        self.student, self.normalizer = student, normalizer
        self.stochastic = StochasticHead(student.head, execute_steps, init_std)
        p = next(student.head.parameters())
        with torch.device(p.device):
            self.value = ValueHead(student.backbone.hidden_size, value_hidden)
        self.execute_steps = self.stochastic.execute_steps
        self.proprio_dim = student.head.proprio_dim
        self.use_state = self.proprio_dim > 0
        self.generator: torch.Generator | None = None
        # what TorchRL's losses read from an actor (ClipPPOLoss picks its action / log-prob keys from these)
        self.in_keys = [keys.PIXELS, keys.INSTRUCTION] + ([keys.PROPRIO] if self.use_state else [])
        self.out_keys = [
            keys.ACTION_SAMPLE,
            keys.SAMPLE_LOG_PROB,
            keys.STEP_LOG_PROB,
            keys.STATE_VALUE,
            keys.ACTION_CHUNK,
        ]
        self.dist_sample_keys, self.log_prob_keys = [keys.ACTION_SAMPLE], [keys.SAMPLE_LOG_PROB]

    @classmethod
    def from_policy_dir(
        cls, directory, execute_steps: int, init_std: float = 0.1, task: str | None = None, value_hidden: int = 256
    ) -> "RLActor":
        """From a student model directory with normaliser statistics (as :meth:`FutureVLAPolicy.from_pretrained`;
        a mixture's student needs ``task`` to pick its store's statistics)."""
        policy = FutureVLAPolicy.from_pretrained(directory, task=task)
        if policy.normalizer is None:
            raise ValueError(
                f"{directory} was trained on a mixture of stores {policy.normalizers.names}: pass task=... "
                "(the task RL fine-tunes on) so that the actor acts with that task's store statistics"
            )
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
            raise ValueError(
                f"get_dist reads a flat batch [B], got batch size {tuple(td.batch_size)}: reshape(-1) the "
                "TensorDict first (the distribution's batch shape is [B])"
            )
        pixels, instructions, proprio, _ = read_observation(td, self.proprio_dim)
        return pixels, instructions, proprio

    def get_dist(self, td: TensorDictBase) -> Distribution:
        """The action distribution on a batch ``[B]`` (reads pixels, instruction, proprio and, when present,
        ``executed_steps``; writes nothing)."""
        cond, cond_valid, proprio, _, _ = self.features(*self._batch(td))
        return self.stochastic.dist(cond, cond_valid, proprio, td.get(keys.EXECUTED_STEPS, None))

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
        pixels, instructions, proprio, unbatched = read_observation(td, self.proprio_dim)
        cond, cond_valid, proprio, feats, mask = self.features(pixels, instructions, proprio)
        sample, log_prob, chunk, step_log_prob = self.stochastic.sample(
            cond, cond_valid, proprio, generator=self.generator
        )
        value = self.value(feats, mask)
        chunk = self.normalizer.denormalize_actions(chunk.float())
        for key, t in (
            (keys.ACTION_SAMPLE, sample),
            (keys.SAMPLE_LOG_PROB, log_prob),
            (keys.STEP_LOG_PROB, step_log_prob),
            (keys.STATE_VALUE, value),
            (keys.ACTION_CHUNK, chunk),
        ):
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
