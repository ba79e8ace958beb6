"""Post-training objective (paper eq. 7): L_2 = beta * ||M_f - F_a||^2 + L_A.

    M_f = ``teacher_embedding`` from the frozen teacher on the future clip (computed here from
          ``clip_tokens``/``clip_pixels`` by ``teacher`` when the batch does not already carry it)
    F_a = ``adapted_embedding`` from the student's adapter on F_r (``vlm_states``, the VLM's align_layer)
    L_A = the student's action-head objective on what the head reads (``vlm_output`` + ``vlm_mask`` for
          the flow head, ``action_query_states`` for the OFT head; ``graphs.student_head_keys``), from the
          same VLM forward pass

beta (``align_weight``) is set by the stage's schedule (cosine decay in the paper); it is a
schedulable buffer: ``loss.align_weight = 0.3``. With beta = 0 (the paper's "wo/ JVPM" baseline)
the teacher and the adapter are not run and ``loss_align`` is an exact zero.

With ``state_aux_weight > 0`` (and the student's ``state_head``) the mean action-query state also predicts the batch's
``state_target`` (privileged object positions, :mod:`fvla_rl.data.state_targets`): ``loss_state`` =
state_aux_weight * MSE over the targets the window's task has. An auxiliary loss, training only.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.objectives import LossModule

from fvla_rl import keys
from fvla_rl.models.heads import ActionHead
from fvla_rl.models.normalizer import Normalizer


class AlignLoss(LossModule):
    """``backbone``: [pixels, instruction] -> [vlm_states, vlm_mask, vlm_output, ...]; ``adapter``: ->
    adapted_embedding; ``teacher`` (optional): -> teacher_embedding; ``head_keys``: what the head reads.
    :meth:`from_student` wires them from a :class:`~fvla_rl.models.student.StudentVLA`.

    Returns ``loss_align`` (= beta * MSE), ``loss_action`` and the unweighted ``align_mse``.
    """

    _schedulable_buffers = frozenset({"align_weight"})

    def __init__(
        self,
        backbone: TensorDictModuleBase,
        adapter: TensorDictModuleBase,
        action_head: ActionHead,
        teacher: TensorDictModuleBase | None = None,
        align_weight: float = 1.0,
        head_keys: tuple[str, str | None] = (keys.VLM_OUTPUT, keys.VLM_MASK),
        normalizer: Normalizer | None = None,
        state_head: torch.nn.Module | None = None,
        state_aux_weight: float = 0.0,
    ):
        super().__init__()
        if state_aux_weight > 0 and state_head is None:
            raise ValueError("state_aux_weight > 0 needs the student's state_head (StudentConfig.state_aux_dim)")
        self.state_head, self.state_aux_weight = state_head, float(state_aux_weight)
        self.normalizer = normalizer  # actions (and proprio) in normalised units for L_A
        self.backbone, self.adapter, self.action_head = backbone, adapter, action_head
        self.head_keys = head_keys
        self.teacher = teacher
        if teacher is not None:
            teacher.requires_grad_(False)
        self.register_buffer("align_weight", torch.tensor(float(align_weight)))  # the paper's beta
        self.in_keys = (
            list(backbone.in_keys)
            + [keys.ACTION_CHUNK, keys.ACTION_MASK]
            + ([keys.PROPRIO] if action_head.proprio_dim > 0 else [])
            + ([keys.STATE_TARGET] if self.state_aux_weight > 0 else [])
        )
        self.out_keys = ["loss_align", "loss_action", "align_mse"] + (
            ["loss_state"] if self.state_aux_weight > 0 else []
        )

    @classmethod
    def from_student(
        cls,
        student,
        teacher: TensorDictModuleBase | None = None,
        align_weight: float = 1.0,
        normalizer: Normalizer | None = None,
        state_aux_weight: float = 0.0,
    ) -> "AlignLoss":
        from fvla_rl.models import graphs

        return cls(
            graphs.make_backbone_module(student),
            graphs.make_adapter_module(student),
            student.head,
            teacher,
            align_weight,
            graphs.student_head_keys(student),
            normalizer,
            student.state_head,
            state_aux_weight,
        )

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        td = tensordict.copy()
        if self.normalizer is not None:
            self.normalizer.normalize_batch(td)
        td = self.backbone(td)
        cond_key, mask_key = self.head_keys
        cond, mask = td.get(cond_key), (td.get(mask_key) if mask_key is not None else None)
        proprio = td.get(keys.PROPRIO) if self.action_head.proprio_dim > 0 else None
        loss_action = self.action_head.loss(cond, td.get(keys.ACTION_CHUNK), td.get(keys.ACTION_MASK), mask, proprio)
        extra = {"loss_state": self.state_loss(td)} if self.state_aux_weight > 0 else {}
        if float(self.align_weight) == 0.0:
            zero = loss_action.new_zeros(())
            return TensorDict(
                {"loss_align": zero, "loss_action": loss_action, "align_mse": zero, **extra}, batch_size=[]
            )
        td = self.adapter(td)
        if keys.TEACHER_EMBEDDING not in td.keys():
            if self.teacher is None:
                raise KeyError("no teacher_embedding in the batch and no teacher given to AlignLoss")
            with torch.no_grad():
                td = self.teacher(td)
        target = td.get(keys.TEACHER_EMBEDDING).detach()
        f_a = td.get(keys.ADAPTED_EMBEDDING)
        if target.shape != f_a.shape:
            raise ValueError(
                f"teacher_embedding {tuple(target.shape)} != adapted_embedding {tuple(f_a.shape)}: set the "
                "teacher's target_tokens to the adapter's num_queries and the adapter's out_dim to the teacher's width"
            )
        mse = (f_a - target).pow(2).mean()
        return TensorDict(
            {"loss_align": self.align_weight * mse, "loss_action": loss_action, "align_mse": mse.detach(), **extra},
            batch_size=[],
        )

    def state_loss(self, td: TensorDictBase) -> torch.Tensor:
        """state_aux_weight * the MSE of the state head's prediction from the mean action-query state, over the finite
        targets (a task without a field has NaN there)."""
        target = td.get(keys.STATE_TARGET)
        pred = self.state_head(td.get(keys.ACTION_QUERY_STATES).mean(1))
        have = torch.isfinite(target)
        err = (pred - target.nan_to_num()).pow(2) * have
        return self.state_aux_weight * err.sum() / have.sum().clamp(min=1)
