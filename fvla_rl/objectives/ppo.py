"""PPO on action chunks (the `rl` stage, docs/rl.md): TorchRL's ``ClipPPOLoss`` on macro-step advantages, plus an
optional KL anchor to the initial policy.

    batch [W, T] of macro-steps (one worker per row, time along T)
      -> :func:`score_batch` (no grad, the weights the batch was collected with): V(s_t), V(s_{t+1}) where it
         bootstraps, the recomputed log-prob (checked against the workers'), the initial policy's log-prob
      -> :func:`add_advantages`: macro-step GAE (:func:`fvla_rl.objectives.macro.macro_gae`: gamma^n bootstrap)
      -> :class:`ChunkPPOLoss` on minibatches: loss_objective (clipped ratio), loss_critic, loss_entropy, loss_kl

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


def _rows(batch: TensorDictBase) -> TensorDictBase:
    """A batch as ``[W, T]`` (a single worker's ``[T]`` gets W = 1)."""
    return batch.unsqueeze(0) if batch.ndim == 1 else batch


@torch.no_grad()
def score_batch(actor, batch: TensorDictBase, chunk: int, reference=None) -> dict:
    """Fill ``batch [W, T]`` in place with what the learner needs from the current weights (no grad):

    ``state_value [W, T, 1]``, ``("next", state_value)`` (V(s_{t+1}): the next row entry's value inside an episode,
    the next observation's own where an episode was cut or the batch ends; 0 after a termination), the detached
    value features (``vlm_output``, ``vlm_mask``, padded to one length) the critic trains on, and
    ``ref_log_prob`` (the ``reference`` policy's log-probability of the actions, for the KL anchor).

    Returns ``{"logprob_gap": max |recomputed - recorded| log-prob}``: 0 up to float noise when the batch was
    collected with these weights (sync collection), the check that workers and learner compute one policy."""
    b = _rows(batch)
    w, t = b.shape
    flat = b.reshape(-1)
    feats, masks, values, logps, refs = [], [], [], [], []
    for i in range(0, flat.numel(), chunk):
        mb = flat[i: i + chunk]
        obs = _observation(actor, mb)
        cond, cond_valid, proprio, vf, vm = actor.features(*obs)
        logps.append(actor.stochastic.dist(cond, cond_valid, proprio).log_prob(mb[keys.ACTION_SAMPLE]))
        values.append(actor.value(vf, vm))
        feats.append(vf)
        masks.append(vm)
        if reference is not None:
            rc, rv, rp, _, _ = reference.features(*obs)
            refs.append(reference.stochastic.dist(rc, rv, rp).log_prob(mb[keys.ACTION_SAMPLE]))
    length = max(f.shape[1] for f in feats)
    flat.set(keys.VLM_OUTPUT, torch.cat([_pad(f, length) for f in feats]))
    flat.set(keys.VLM_MASK, torch.cat([_pad(m, length) for m in masks]))
    values = torch.cat(values)
    flat.set(keys.STATE_VALUE, values)
    if refs:
        flat.set(keys.REF_LOG_PROB, torch.cat(refs))
    gap = (torch.cat(logps) - flat[keys.SAMPLE_LOG_PROB]).abs().max()
    scored = flat.reshape(w, t)
    for k in (keys.VLM_OUTPUT, keys.VLM_MASK, keys.STATE_VALUE, keys.REF_LOG_PROB):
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
            *_, vf, vm = actor.features(*_observation(actor, nxt_td[i: i + chunk]))
            vals.append(actor.value(vf, vm))
        nxt[own] = torch.cat(vals)
    nxt[terminated.squeeze(-1)] = 0.0
    return nxt


def _observation(actor, td: TensorDictBase):
    """``(pixels, instructions, proprio)`` of a flat batch, as the actor's own forward reads them."""
    from fvla_rl.models.policy import read_observation

    pixels, instructions, proprio, _ = read_observation(td, actor.use_state)
    return pixels, instructions, proprio


def _pad(x: torch.Tensor, length: int) -> torch.Tensor:
    if x.shape[1] == length:
        return x
    pad = x.new_zeros(x.shape[0], length - x.shape[1], *x.shape[2:])
    return torch.cat([x, pad], 1)


def add_advantages(batch: TensorDictBase, executed: torch.Tensor, gamma: float, lmbda: float, chunk_length: int) -> None:
    """``advantage`` and ``value_target`` ``[W, T, 1]`` of a scored batch (:func:`score_batch`), in place:
    macro-step GAE over each row with gamma^n bootstraps (``executed [W, T]``: env steps per macro-step)."""
    from fvla_rl.objectives.macro import macro_gae_from_returns

    b = _rows(batch)
    nxt = b[keys.NEXT]
    adv, target = macro_gae_from_returns(nxt[keys.REWARD], executed.view(b.shape), b[keys.STATE_VALUE],
                                         nxt[keys.STATE_VALUE], nxt[keys.DONE].bool(), nxt[keys.TERMINATED].bool(),
                                         gamma, lmbda, chunk_length)
    b.set(keys.ADVANTAGE, adv)
    b.set(keys.VALUE_TARGET, target)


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


class ChunkPPOLoss(nn.Module):
    """``ClipPPOLoss`` over the actor's chunk distribution and the detached-feature critic, plus ``loss_kl``.

    ``forward(minibatch) -> dict``: the ``loss_*`` terms to sum and the diagnostics (``clip_fraction``,
    ``kl_approx`` (to the behaviour policy), ``entropy``, ``explained_variance``, ``ESS``, ``kl_initial``).
    ``actor_loss=False`` (the critic warm-up) keeps only ``loss_critic``."""

    def __init__(self, actor, clip_epsilon: float = 0.2, entropy_coef: float = 0.0, critic_coef: float = 0.5,
                 kl_coef: float = 0.0):
        super().__init__()
        from tensordict.nn import TensorDictModule
        from torchrl.objectives import ClipPPOLoss

        self.recording = _RecordingActor(actor)
        critic = TensorDictModule(actor.value, in_keys=[keys.VLM_OUTPUT, keys.VLM_MASK], out_keys=[keys.STATE_VALUE])
        self.ppo = ClipPPOLoss(self.recording, critic, clip_epsilon=clip_epsilon, entropy_bonus=entropy_coef > 0,
                               entropy_coeff=entropy_coef if entropy_coef > 0 else None, critic_coeff=critic_coef,
                               loss_critic_type="l2", normalize_advantage=True, functional=False)
        self.ppo.set_keys(action=keys.ACTION_SAMPLE, sample_log_prob=keys.SAMPLE_LOG_PROB, value=keys.STATE_VALUE,
                          advantage=keys.ADVANTAGE, value_target=keys.VALUE_TARGET)
        self.kl_coef = kl_coef

    def forward(self, td: TensorDictBase, actor_loss: bool = True) -> dict:
        if not actor_loss:
            loss_critic, _, ev = self.ppo.loss_critic(td.clone(False))
            out = {"loss_critic": loss_critic.mean()}
            if ev is not None:
                out["explained_variance"] = ev.detach().mean()
            return out
        res = self.ppo(td.clone(False))
        out = {k: v.mean() if k.startswith("loss_") else v.detach().float().mean() for k, v in res.items()}
        if keys.REF_LOG_PROB in td.keys():
            # clamped: a chain's log-probability sums over every dim and step, so an exp of the raw gap could overflow
            log_r = (td[keys.REF_LOG_PROB] - self.recording.last_dist.log_prob(td[keys.ACTION_SAMPLE])).clamp(-20.0, 20.0)
            kl = (log_r.exp() - 1 - log_r).mean()  # k3: >= 0, unbiased under pi_theta
            out["kl_initial"] = kl.detach()
            if self.kl_coef > 0:
                out["loss_kl"] = self.kl_coef * kl
        return out
