"""PPO on action chunks (the `rl` stage, docs/stages/rl.md): TorchRL's ``ClipPPOLoss`` on macro-step advantages, plus an
optional KL anchor to the initial policy.

    batch [W, T] of macro-steps (one worker per row, time along T)
      -> :func:`score_batch` (no grad, the weights the batch was collected with): V(s_t), V(s_{t+1}) where it
         bootstraps, the behaviour log-prob of the steps each macro-step ran (from the workers' per-step record),
         the recomputed one (checked against it), the initial policy's
      -> :func:`add_advantages`: macro-step GAE (:func:`fvla_rl.objectives.macro.macro_gae`: gamma^n bootstrap),
         advantages standardised over the whole batch
      -> :func:`minibatch_buffer`: a TorchRL replay buffer that draws every sample once per epoch
      -> :class:`ChunkPPOLoss` on minibatches: loss_objective (clipped ratio), loss_critic (on normalised value
         targets), loss_entropy, loss_kl

Scored steps: a macro-step's log-probability covers the chunk steps the env ran (n = executed_steps, k or fewer
when the episode ended inside the chunk), for the behaviour policy, the current one and the KL anchor's initial
one alike (fvla_rl.models.stochastic says what the terms are and how the flow chain's are averaged).

Advantages are standardised once over the whole batch (``add_advantages(normalize=True)``), not per minibatch
(ClipPPOLoss's ``normalize_advantage`` is off): a 32-sample minibatch's own mean and std are noisy, and would
re-centre every minibatch to a zero-mean advantage whatever the batch says about it.

The critic (:class:`fvla_rl.models.stochastic.ValueHead`) reads the VLM's last-layer states *detached*, stored
in the batch by :func:`score_batch`: the critic never moves the backbone (so a critic warm-up leaves the policy
exactly as it was), and the loss needs no second VLM pass for the value.

KL anchor (``kl_coef > 0``): the k3 estimator E[r - 1 - log r], r = pi_0(a) / pi_theta(a), on the batch's
actions (sampled by the behaviour policy, which PPO keeps close to pi_theta). It is >= 0, 0 when pi_theta = pi_0,
and its gradient pulls pi_theta's log-probability of the actions towards the initial policy's; it works alike for
the Gaussian OFT head and the flow-noise chain, whose KL has no closed form.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn

from fvla_rl import keys
from fvla_rl.models.policy import read_observation
from fvla_rl.models.stochastic import executed_mask
from fvla_rl.objectives.macro import macro_gae_from_returns


def _rows(batch: TensorDictBase) -> TensorDictBase:
    """The batch, which must be ``[W, T]``: the functions here fill it in place, and what they set on an unsqueezed
    copy of a single worker's ``[T]`` batch would not reach the caller's (async collection yields those)."""
    if batch.ndim != 2:
        raise ValueError(
            f"expected a [W, T] batch of worker rows, got batch size {list(batch.batch_size)}: give a single "
            "worker's [T] batch as batch.unsqueeze(0) and keep that tensordict (the scores are written into it)"
        )
    return batch


@torch.no_grad()
def score_batch(actor, batch: TensorDictBase, chunk: int, reference=None, executed: torch.Tensor | None = None) -> dict:
    """Fill ``batch [W, T]`` in place with what the learner needs from the current weights (no grad):

    ``state_value [W, T, 1]``, ``("next", state_value)`` (V(s_{t+1}): the next row entry's value inside an episode,
    the next observation's own where an episode was cut or the batch ends; 0 after a termination), the detached
    value features (``vlm_output``, ``vlm_mask``, padded to one length) the critic trains on, and
    ``ref_log_prob`` (the ``reference`` policy's log-probability of the actions, for the KL anchor).

    ``executed [W, T]`` (env steps each macro-step ran, :func:`fvla_rl.envs.chunks.executed_steps`; None: all k) is
    stored as ``executed_steps``, and every log-probability scores only those steps: the behaviour policy's
    ``action_log_prob`` becomes the sum of the workers' ``action_step_log_prob`` over them (a cut chunk's
    unrun steps leave its ratio), and the recomputed and the reference's are taken on the same steps.

    Returns ``{"logprob_gap": max |recomputed - recorded| log-prob}``: 0 up to float noise when the batch was
    collected with these weights (sync collection), the check that workers and learner compute one policy."""
    b = _rows(batch)
    w, t = b.shape
    if executed is not None:
        b.set(keys.EXECUTED_STEPS, executed.reshape(w, t).to(b.device))
    flat = b.reshape(-1)
    n = flat.get(keys.EXECUTED_STEPS, None)
    if keys.STEP_LOG_PROB in flat.keys():  # the behaviour policy's log-prob of the steps run, from the workers' record
        steps = flat[keys.STEP_LOG_PROB]
        flat.set(keys.SAMPLE_LOG_PROB, (steps * executed_mask(n, steps.shape[0], steps.shape[1], steps.device)).sum(-1))
    feats, masks, values, logps, refs = [], [], [], [], []
    for i in range(0, flat.numel(), chunk):
        mb = flat[i : i + chunk]
        mb_n = None if n is None else n[i : i + chunk]
        obs = _observation(actor, mb)
        cond, cond_valid, proprio, vf, vm = actor.features(*obs)
        logps.append(actor.stochastic.dist(cond, cond_valid, proprio, executed=mb_n).log_prob(mb[keys.ACTION_SAMPLE]))
        values.append(actor.value(vf, vm))
        feats.append(vf)
        masks.append(vm)
        if reference is not None:
            rc, rv, rp, _, _ = reference.features(*obs)
            refs.append(reference.stochastic.dist(rc, rv, rp, executed=mb_n).log_prob(mb[keys.ACTION_SAMPLE]))
    length = max(f.shape[1] for f in feats)
    flat.set(keys.VLM_OUTPUT, torch.cat([_pad(f, length) for f in feats]))
    flat.set(keys.VLM_MASK, torch.cat([_pad(m, length) for m in masks]))
    values = torch.cat(values)
    flat.set(keys.STATE_VALUE, values)
    if refs:
        flat.set(keys.REF_LOG_PROB, torch.cat(refs))
    gap = (torch.cat(logps) - flat[keys.SAMPLE_LOG_PROB]).abs().max()
    scored = flat.reshape(w, t)
    for k in (keys.VLM_OUTPUT, keys.VLM_MASK, keys.STATE_VALUE, keys.REF_LOG_PROB, keys.SAMPLE_LOG_PROB):
        if k in scored.keys():
            b.set(k, scored[k])
    b.set((keys.NEXT, keys.STATE_VALUE), _next_values(actor, b, values.view(w, t, 1), chunk))
    return {"logprob_gap": float(gap)}


def _next_values(actor, b: TensorDictBase, values: torch.Tensor, chunk: int) -> torch.Tensor:
    """V(s_{t+1}) ``[W, T, 1]``: values[t + 1] inside an episode; the next observation's value where the episode was
    truncated or the row ends without a done (the observation after it is not in the batch); 0 after a termination."""
    done = b[keys.NEXT, keys.DONE].bool()
    terminated = b[keys.NEXT, keys.TERMINATED].bool()
    nxt = torch.zeros_like(values)
    nxt[:, :-1] = values[:, 1:]
    own = (done & ~terminated).clone()  # truncated: bootstrap from the cut observation itself
    own[:, -1] |= ~done[:, -1]  # the batch ends mid-episode
    own = own.squeeze(-1)
    if own.any():
        sub = b[own]
        nxt_td = sub[keys.NEXT].clone(False)
        if keys.INSTRUCTION not in nxt_td.keys():  # the same episode's instruction
            nxt_td.set(keys.INSTRUCTION, sub.get(keys.INSTRUCTION))
        vals = []
        for i in range(0, sub.numel(), chunk):
            *_, vf, vm = actor.features(*_observation(actor, nxt_td[i : i + chunk]))
            vals.append(actor.value(vf, vm))
        nxt[own] = torch.cat(vals)
    nxt[terminated.squeeze(-1)] = 0.0
    return nxt


def _observation(actor, td: TensorDictBase):
    """``(pixels, instructions, proprio)`` of a flat batch, as the actor's own forward reads them."""
    pixels, instructions, proprio, _ = read_observation(td, actor.proprio_dim)
    return pixels, instructions, proprio


def _pad(x: torch.Tensor, length: int) -> torch.Tensor:
    if x.shape[1] == length:
        return x
    pad = x.new_zeros(x.shape[0], length - x.shape[1], *x.shape[2:])
    return torch.cat([x, pad], 1)


def add_advantages(
    batch: TensorDictBase,
    executed: torch.Tensor,
    gamma: float,
    lmbda: float,
    chunk_length: int,
    normalize: bool = False,
) -> dict:
    """``advantage`` and ``value_target`` ``[W, T, 1]`` of a scored batch (:func:`score_batch`), in place:
    macro-step GAE over each row with gamma^n bootstraps (``executed [W, T]``: env steps per macro-step).

    ``normalize``: standardise the advantages over the whole batch (mean 0, std 1 over all W*T macro-steps; the
    value targets stay in return units). Returns the batch's diagnostics before any update: ``explained_variance``
    of the scored values for the targets (1 - Var(target - V) / Var(target); the critic has not seen this batch),
    and the raw advantages' ``advantage_mean`` and ``advantage_std``."""
    b = _rows(batch)
    nxt = b[keys.NEXT]
    adv, target = macro_gae_from_returns(
        nxt[keys.REWARD],
        executed.view(b.shape),
        b[keys.STATE_VALUE],
        nxt[keys.STATE_VALUE],
        nxt[keys.DONE].bool(),
        nxt[keys.TERMINATED].bool(),
        gamma,
        lmbda,
        chunk_length,
    )
    mean, std = adv.mean(), adv.std() if adv.numel() > 1 else adv.new_zeros(())
    b.set(keys.ADVANTAGE, (adv - mean) / (std + 1e-8) if normalize else adv)
    b.set(keys.VALUE_TARGET, target)
    var = target.var() if target.numel() > 1 else target.new_zeros(())
    resid = (target - b[keys.STATE_VALUE]).var() if target.numel() > 1 else var
    return {
        "explained_variance": float(1 - resid / var) if var > 0 else float("nan"),
        "advantage_mean": float(mean),
        "advantage_std": float(std),
    }


def minibatch_buffer(size: int, minibatch_size: int, generator: torch.Generator | None = None, device="cpu"):
    """A TorchRL replay buffer over one batch of ``size`` samples that draws minibatches without replacement: extend
    it with the flat batch and iterate it once per epoch, each sample comes exactly once per pass (the last
    minibatch holds the remainder), in an order drawn from ``generator`` (the stage checkpoints it). As TorchRL's
    PPO recipes: ``ReplayBuffer(LazyTensorStorage(N), SamplerWithoutReplacement(), batch_size=minibatch)``. The storage
    lives on ``device``, which must be the generator's (the sampler permutes there)."""
    from torchrl.data import LazyTensorStorage, ReplayBuffer, SamplerWithoutReplacement

    return ReplayBuffer(
        storage=LazyTensorStorage(size, device=device),
        sampler=SamplerWithoutReplacement(),
        batch_size=minibatch_size,
        generator=generator,
    )


class _RecordingActor(nn.Module):
    """The actor as ClipPPOLoss sees it (``get_dist``), keeping the last distribution for the KL anchor (one
    backbone pass per minibatch serves both)."""

    def __init__(self, actor):
        super().__init__()
        self.actor = actor
        self.last_dist = None
        self.in_keys = [keys.PIXELS, keys.INSTRUCTION, keys.PROPRIO]
        self.out_keys = [keys.ACTION_SAMPLE]

    def get_dist(self, td):
        self.last_dist = self.actor.get_dist(td)
        return self.last_dist

    def forward(self, td):
        return self.actor(td)


class _NormalizedValue(nn.Module):
    """The critic as its loss sees it: the value head's output in the units of its target statistics."""

    def __init__(self, value):
        super().__init__()
        self.value = value

    def forward(self, features, mask=None):
        return self.value.normalized(features, mask)


class ChunkPPOLoss(nn.Module):
    """``ClipPPOLoss`` over the actor's chunk distribution and the detached-feature critic, plus ``loss_kl``.

    ``forward(minibatch) -> dict``: the ``loss_*`` terms to sum and the diagnostics (``clip_fraction``,
    ``kl_approx`` (to the behaviour policy), ``entropy``, ``explained_variance``, ``ESS``, ``kl_initial``).
    ``actor_loss=False`` (the critic warm-up) keeps only ``loss_critic``. The advantages are used as given
    (:func:`add_advantages` standardises them over the batch); the critic's loss compares the value head's normalised
    output with the value target normalised by the same statistics (``ValueHead.normalize``)."""

    def __init__(
        self,
        actor,
        clip_epsilon: float = 0.2,
        entropy_coef: float = 0.0,
        critic_coef: float = 0.5,
        kl_coef: float = 0.0,
    ):
        super().__init__()
        from tensordict.nn import TensorDictModule
        from torchrl.objectives import ClipPPOLoss

        self.recording = _RecordingActor(actor)
        self.value = actor.value
        critic = TensorDictModule(
            _NormalizedValue(actor.value), in_keys=[keys.VLM_OUTPUT, keys.VLM_MASK], out_keys=[keys.STATE_VALUE]
        )
        self.ppo = ClipPPOLoss(
            self.recording,
            critic,
            clip_epsilon=clip_epsilon,
            entropy_bonus=entropy_coef > 0,
            entropy_coeff=entropy_coef if entropy_coef > 0 else None,
            critic_coeff=critic_coef,
            loss_critic_type="l2",
            normalize_advantage=False,
            functional=False,
        )
        self.ppo.set_keys(
            action=keys.ACTION_SAMPLE,
            sample_log_prob=keys.SAMPLE_LOG_PROB,
            value=keys.STATE_VALUE,
            advantage=keys.ADVANTAGE,
            value_target=keys.VALUE_TARGET,
        )
        self.kl_coef = kl_coef

    def forward(self, td: TensorDictBase, actor_loss: bool = True) -> dict:
        td = td.clone(False)
        td.set(keys.VALUE_TARGET, self.value.normalize(td[keys.VALUE_TARGET]))
        if not actor_loss:
            loss_critic, _, ev = self.ppo.loss_critic(td)
            out = {"loss_critic": loss_critic.mean()}
            if ev is not None:
                out["explained_variance"] = ev.detach().mean()
            return out
        res = self.ppo(td)
        out = {k: v.mean() if k.startswith("loss_") else v.detach().float().mean() for k, v in res.items()}
        if keys.REF_LOG_PROB in td.keys():
            # clamped: a log-probability sums over every executed (step, dim) entry, so an exp of the raw gap could
            # overflow
            log_r = (td[keys.REF_LOG_PROB] - self.recording.last_dist.log_prob(td[keys.ACTION_SAMPLE])).clamp(
                -20.0, 20.0
            )
            kl = (log_r.exp() - 1 - log_r).mean()  # k3: >= 0, unbiased under pi_theta
            out["kl_initial"] = kl.detach()
            if self.kl_coef > 0:
                out["loss_kl"] = self.kl_coef * kl
        return out
