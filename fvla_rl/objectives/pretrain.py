"""Pretraining objective (paper eq. 6): L_1 = lambda * L_I + L_A.

    L_I = mean ||V_r - V_t||^2 over tokens and channels (eq. 2; ``recon`` vs ``recon_target``)
    L_A = the action head's objective on M_f (``joint_embedding``): masked L1 (OFT, eq. 3) or masked
          flow-matching MSE (GR00T-style, eq. 4); padded chunk steps (``action_mask`` False) are excluded.

With a ``normalizer`` (:class:`~fvla_rl.models.normalizer.Normalizer`), the chunk and proprio are
normalised before the loss (the rollout policy denormalises with the same statistics).

Returns ``loss_recon`` (= recon_weight * L_I, absent for ablation "motor_only"), ``loss_action`` (= L_A)
and the unweighted diagnostic ``recon_mse``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.objectives import LossModule

from fvla_rl import keys
from fvla_rl.models.heads import ActionHead
from fvla_rl.models.normalizer import Normalizer


class PretrainLoss(LossModule):
    """``representation`` writes ``joint_embedding`` (and ``recon``); ``action_head`` is the head's plain module.

    in_keys: the representation's in_keys + ``recon_target`` + ``action_chunk``, ``action_mask`` (+``proprio``).
    """

    _schedulable_buffers = frozenset({"recon_weight"})

    def __init__(
        self,
        representation: TensorDictModuleBase,
        action_head: ActionHead,
        recon_weight: float = 1.0,
        normalizer: Normalizer | None = None,
    ):
        super().__init__()
        self.representation = representation
        self.normalizer = normalizer  # actions (and proprio) of the batch in normalised units for L_A
        self.action_head = action_head
        self.register_buffer("recon_weight", torch.tensor(float(recon_weight)))  # the paper's lambda
        self.has_recon = keys.RECON in representation.out_keys
        extra = [keys.ACTION_CHUNK, keys.ACTION_MASK] + ([keys.RECON_TARGET] if self.has_recon else [])
        extra += [keys.PROPRIO] if action_head.proprio_dim > 0 else []
        self.in_keys = list(
            dict.fromkeys([k for k in representation.in_keys if k not in representation.out_keys] + extra)
        )
        self.out_keys = ["loss_action"] + (["loss_recon", "recon_mse"] if self.has_recon else [])

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        td = tensordict.copy()
        if self.normalizer is not None:
            self.normalizer.normalize_batch(td)
        td = self.representation(td)
        proprio = td.get(keys.PROPRIO) if self.action_head.proprio_dim > 0 else None
        out = {
            "loss_action": self.action_head.loss(
                td.get(keys.JOINT_EMBEDDING), td.get(keys.ACTION_CHUNK), td.get(keys.ACTION_MASK), None, proprio
            )
        }
        if self.has_recon:
            mse = (td.get(keys.RECON) - td.get(keys.RECON_TARGET)).pow(2).mean()
            out["loss_recon"] = self.recon_weight * mse
            out["recon_mse"] = mse.detach()
        return TensorDict(out, batch_size=[])
