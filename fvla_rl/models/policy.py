"""The env-facing FutureVLA policy: a ``torchrl.modules.vla.VLAWrapperBase`` around the student (or around the plain
reference policy of :mod:`fvla_rl.models.reference`, which acts through the same wrapper, normaliser and evaluator).

    pixels [*B, V, 3, R, R] uint8, language_instruction (+ proprio [*B, P])
      -> proprio normalised -> VLM backbone (last layer / action queries) -> action head
      -> chunk denormalised into the env's units -> ("vla_action", "chunk") [*B, k, A]

``execute_steps`` (k, default the whole chunk H) is how many steps of each predicted chunk the env
executes before the policy replans; a ``torchrl.envs.transforms.MultiAction.from_vla()`` on the env runs
them as one macro-step (evaluation and RL do this). Unbatched env outputs (ManiSkill's CPU envs have
batch size ``[]``) are handled by adding and removing the batch dimension here.

The flow head samples its chunk from noise; ``generator`` makes that reproducible (evaluation seeds it).

``temporal_ensemble`` (m, ACT's temporal ensembling, Zhao et al. 2023): the policy replans at every env step
(``execute_steps`` = 1) and acts with the weighted mean of every prediction of the current step among the last H
chunks, the chunk predicted i steps before the oldest weighted ``exp(-m i)`` (ACT's m = 0.01: nearly uniform, older
slightly more); :meth:`FutureVLAPolicy.reset` starts an episode. None: off (the first k steps of one chunk).

The normaliser's statistics are saved inside the student's model directory (``save``: ``config.json``'s
``extra.normalizer``, or ``extra.store_normalizers`` for a student trained on a mixture of stores) and
:meth:`FutureVLAPolicy.from_pretrained` restores them with the weights, so a checkpoint evaluated on another
store acts with the statistics it was trained with. A mixture's policy acts on one ``task`` with the statistics
of the store that holds it (:meth:`fvla_rl.models.normalizer.StoreNormalizers.for_task`: a task in several
stores takes the largest-weight one; ``normalizer_store`` names a store for a task in none).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torchrl.modules.vla import VLAWrapperBase

from fvla_rl import keys
from fvla_rl.models.checkpoint import CheckpointError, read_config
from fvla_rl.models.graphs import student_head_keys
from fvla_rl.models.heads import FlowMatchingHead
from fvla_rl.models.normalizer import Normalizer, StoreNormalizers, normalizer_extra, normalizer_from_extra
from fvla_rl.models.reference import ReferencePolicyNet
from fvla_rl.models.student import StudentVLA

# the model kinds a policy directory may hold, and the class that loads each
POLICY_MODELS: dict[str, type] = {StudentVLA.KIND: StudentVLA, ReferencePolicyNet.KIND: ReferencePolicyNet}
POLICY_KINDS = tuple(POLICY_MODELS)


def check_temporal_ensemble(execute_steps: int, temporal_ensemble: float | None) -> None:
    """Refuse a ``temporal_ensemble`` the policy cannot act with (evaluate checks it before any worker starts)."""
    if temporal_ensemble is not None and (execute_steps != 1 or not math.isfinite(temporal_ensemble)):
        raise ValueError(
            f"temporal_ensemble (ACT's m, a finite number, e.g. 0.01) replans at every env step: it needs "
            f"execute_steps=1, got execute_steps={execute_steps} and temporal_ensemble={temporal_ensemble} "
            "(or temporal_ensemble=null)"
        )


class FutureVLAPolicy(VLAWrapperBase):
    def __init__(
        self,
        student: StudentVLA | ReferencePolicyNet,
        normalizer: Normalizer | StoreNormalizers,
        execute_steps: int | None = None,
        generator: torch.Generator | None = None,
        task: str | None = None,
        normalizer_store: str | None = None,
        temporal_ensemble: float | None = None,
    ):
        head = student.head if isinstance(student, StudentVLA) else student  # what sizes the chunk
        k = head.horizon if execute_steps is None else int(execute_steps)
        if not 1 <= k <= head.horizon:
            raise ValueError(f"execute_steps must be in 1..{head.horizon} (the chunk length), got {execute_steps}")
        check_temporal_ensemble(k, temporal_ensemble)
        super().__init__(
            model=student,
            action_dim=head.action_dim,
            chunk_size=k,
            image_key=keys.PIXELS,
            wrist_image_key=None,
            state_key=keys.PROPRIO,
            instruction_key=keys.INSTRUCTION,
            use_state=head.proprio_dim > 0,
            return_vla_action_container=False,
        )
        self.proprio_dim = head.proprio_dim
        self.normalizers, self.generator = normalizer, generator  # what save() writes (every store's statistics)
        self.temporal_ensemble, self._chunks = temporal_ensemble, []  # the last H chunks, oldest first
        # the statistics it acts with; a mixture's policy needs the task to choose them (None: it cannot act)
        self.normalizer = (
            normalizer
            if isinstance(normalizer, Normalizer)
            else (
                normalizer.for_task(task, normalizer_store)
                if task is not None or normalizer_store is not None
                else None
            )
        )

    def save(self, directory) -> None:
        """The student and this policy's normaliser statistics, in one model directory."""
        self.model.save_pretrained(directory, extra=normalizer_extra(self.normalizers))

    @classmethod
    def from_pretrained(
        cls,
        directory,
        execute_steps: int | None = None,
        generator: torch.Generator | None = None,
        task: str | None = None,
        normalizer_store: str | None = None,
        temporal_ensemble: float | None = None,
    ) -> "FutureVLAPolicy":
        """``task``: the task it will act on, which picks a mixture's statistics (ignored for one store). The directory
        holds a student or a reference policy (:data:`POLICY_KINDS`)."""
        raw = read_config(directory, POLICY_KINDS)
        normalizer = normalizer_from_extra(raw.get("extra", {}))
        if normalizer is None:
            raise CheckpointError(
                f"{directory} has no normaliser statistics (config.json extra.normalizer): it was not "
                "saved by a training stage or FutureVLAPolicy.save; a policy cannot act in env units without them."
            )
        return cls(
            POLICY_MODELS[raw["kind"]].from_pretrained(directory),
            normalizer,
            execute_steps,
            generator,
            task,
            normalizer_store,
            temporal_ensemble,
        )

    def reset(self) -> None:
        """Forget the chunks predicted so far (a new episode); only ``temporal_ensemble`` keeps any."""
        self._chunks = []

    def _act(self, chunk: torch.Tensor) -> torch.Tensor:
        """The whole predicted chunk [B, H, A] (normalised) -> what the env executes [B, k, A] in its units: the
        chunk's first k steps, or with ``temporal_ensemble`` the weighted mean of the current step's predictions
        [B, 1, A]."""
        if self.temporal_ensemble is None:
            return self.normalizer.denormalize_actions(chunk[:, : self.chunk_size].float())
        chunk = self.normalizer.denormalize_actions(chunk.float())
        if self._chunks and self._chunks[-1].shape != chunk.shape:
            raise ValueError(
                f"temporal_ensemble keeps one episode's chunks: got a batch of shape {tuple(chunk.shape)} after "
                f"{tuple(self._chunks[-1].shape)}; call reset() at each episode's start"
            )
        self._chunks = [*self._chunks, chunk][-chunk.shape[1] :]
        n = len(self._chunks)
        # the chunk predicted n-1-i steps ago holds the current step at its index n-1-i
        preds = torch.stack([c[:, n - 1 - i] for i, c in enumerate(self._chunks)], 1)  # [B, n, A], oldest first
        w = torch.exp(-self.temporal_ensemble * torch.arange(n, dtype=preds.dtype))
        return (preds * (w / w.sum())[None, :, None]).sum(1, keepdim=True)

    @torch.no_grad()
    def _predict_chunk(self, tensordict: TensorDictBase) -> torch.Tensor:
        if self.normalizer is None:
            raise ValueError(
                f"this policy was trained on a mixture of stores {self.normalizers.names}: build it with task=... "
                "(FutureVLAPolicy.from_pretrained(dir, task=TASK)) so that it acts with that task's store statistics"
            )
        student = self.model
        pixels, instructions, proprio, unbatched = read_observation(tensordict, self.proprio_dim)
        if proprio is not None:
            proprio = self.normalizer.normalize_proprio(proprio)
        if not isinstance(student, StudentVLA):
            chunk = student.predict_chunk(pixels, instructions, proprio, generator=self.generator)
            chunk = self._act(chunk)
            return chunk[0] if unbatched else chunk
        cond, mask, _ = head_conditioning(student, pixels, instructions)
        if isinstance(student.head, FlowMatchingHead):
            chunk = student.head.sample(cond, mask, proprio, generator=self.generator)
        else:
            chunk = student.head(cond, mask, proprio)
        chunk = self._act(chunk)
        return chunk[0] if unbatched else chunk


def read_observation(td: TensorDictBase, proprio_dim: int) -> tuple[torch.Tensor, list[str], torch.Tensor | None, bool]:
    """An env observation as a batch: ``(pixels [B, V, 3, R, R], instructions list[str], proprio [B, P] float | None,
    unbatched)``. An unbatched observation (ManiSkill's CPU envs, batch size ``[]``) becomes a batch of one.

    ``proprio_dim`` is what the policy's head reads (0: no proprio). A longer env proprio is cut to its first
    ``proprio_dim`` entries: the env's layout only ever appends (qpos, qvel, then the task goal,
    :data:`fvla_rl.envs.maniskill.PROPRIO_DIM`), so a policy trained on a store from before the goal was appended
    reads the qpos and qvel it was trained on. A shorter one is an error."""
    pixels = td.get(keys.PIXELS)
    if pixels is None or pixels.ndim not in (4, 5):
        raise ValueError(
            f"expected {keys.PIXELS!r} [V, 3, R, R] or [B, V, 3, R, R] in the observation, got "
            f"{None if pixels is None else tuple(pixels.shape)}"
        )
    unbatched = pixels.ndim == 4
    instruction = td.get(keys.INSTRUCTION, None)
    if instruction is None:
        raise KeyError(
            f"the observation has no {keys.INSTRUCTION!r}: "
            "the env needs the instruction transform of fvla_rl.envs.maniskill"
        )
    # NonTensorData / NonTensorStack -> the text (str() of a NonTensorData is its repr, not the text)
    instruction = instruction.tolist() if hasattr(instruction, "tolist") else instruction
    if unbatched:
        pixels = pixels.unsqueeze(0)
        instructions = [instruction if isinstance(instruction, str) else str(instruction)]
    else:
        instructions = [instruction] * pixels.shape[0] if isinstance(instruction, str) else list(instruction)
    proprio = None
    if proprio_dim:
        proprio = td.get(keys.PROPRIO, None)
        if proprio is None:
            raise KeyError(f"this policy's head reads proprio: the observation needs {keys.PROPRIO!r}")
        if proprio.shape[-1] < proprio_dim:
            raise ValueError(
                f"this policy reads {proprio_dim}-d proprio but the observation's {keys.PROPRIO!r} has "
                f"{proprio.shape[-1]}: evaluate it on the kind of env its store was collected from"
            )
        proprio = (proprio.unsqueeze(0) if unbatched else proprio)[..., :proprio_dim].float()
    return pixels, instructions, proprio, unbatched


def head_conditioning(
    student: StudentVLA, pixels: torch.Tensor, instructions
) -> tuple[torch.Tensor, torch.Tensor | None, dict]:
    """One backbone pass -> ``(cond, cond_valid, outputs)``: what the student's head reads (action-query states for
    OFT, last-layer states and their mask for flow; :func:`~fvla_rl.models.graphs.student_head_keys`) and every
    backbone output by key (``vlm_output`` / ``vlm_mask`` feed the RL value head)."""
    outs = student.backbone(pixels, instructions)
    named = dict(zip((keys.VLM_STATES, keys.VLM_MASK, keys.VLM_OUTPUT, keys.ACTION_QUERY_STATES), outs))
    cond_key, mask_key = student_head_keys(student)
    return named[cond_key], (named[mask_key] if mask_key else None), named
