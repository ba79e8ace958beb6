"""Behaviour-cloning objective of the reference policy (:mod:`fvla_rl.models.reference`): the masked L1 between its
chunk and the demonstration's, in the normaliser's units, the OFT head's L_A without a VLM.

    pixels [B, V, 3, R, R] uint8 + proprio [B, P] -> ReferencePolicyNet -> chunk [B, H, A]
    loss_action = mean over valid steps of |chunk - action_chunk|
"""

from __future__ import annotations

from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import LossModule

from fvla_rl import keys


class BCLoss(LossModule):
    """``policy``: a :class:`~fvla_rl.models.reference.ReferencePolicyNet`; ``normalizer``: the store's statistics
    (actions and proprio normalised before the forward). Returns ``loss_action``."""

    def __init__(self, policy, normalizer=None):
        super().__init__()
        self.policy, self.normalizer = policy, normalizer
        self.in_keys = [keys.PIXELS, keys.ACTION_CHUNK, keys.ACTION_MASK] + (
            [keys.PROPRIO] if policy.proprio_dim else []
        )
        self.out_keys = ["loss_action"]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        td = tensordict.copy()
        if self.normalizer is not None:
            self.normalizer.normalize_batch(td)
        proprio = td.get(keys.PROPRIO) if self.policy.proprio_dim else None
        loss = self.policy.loss(td.get(keys.PIXELS), proprio, td.get(keys.ACTION_CHUNK), td.get(keys.ACTION_MASK))
        return TensorDict({"loss_action": loss}, batch_size=[])
