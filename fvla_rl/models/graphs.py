"""TensorDict graphs of FutureVLA (docs/architecture.md "The graphs"). Only this file and the losses know keys.

    tokenizer        [clip_pixels]                          -> [clip_tokens, recon_target]
    pretrain graph   [clip_pixels | clip_tokens] (+proprio)  -> [visual_embedding, joint_embedding, recon, action_pred]
    teacher graph    [clip_pixels | clip_tokens]             -> [teacher_embedding]
    student graph    [pixels, language_instruction] (+proprio)
                         -> [vlm_states, vlm_mask, vlm_output (, action_query_states), adapted_embedding, action_pred]
    rollout policy   [pixels, language_instruction] (+proprio) -> [action_pred]   (current frame only; see
                     fvla_rl.models.policy for the env-facing policy with normalisation)

``*_representation`` graphs stop before the action head: the losses call the head's own training
objective (flow matching needs noise and tau, not the sampled chunk).
"""

from __future__ import annotations

from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn

from fvla_rl import keys
from fvla_rl.models.gating import JointVisuomotorEncoder
from fvla_rl.models.jvpm import JVPModel
from fvla_rl.models.heads import ActionHead
from fvla_rl.models.reconstruction import ReconstructionDecoder
from fvla_rl.models.student import StudentVLA
from fvla_rl.models.teacher import Teacher
from fvla_rl.models.tokenizer import VideoTokenizer


class _EncoderOut(nn.Module):
    """Adapts the encoder's ``(V_f | None, M_f)`` to a fixed number of outputs."""

    def __init__(self, encoder: JointVisuomotorEncoder):
        super().__init__()
        self.encoder = encoder

    def forward(self, clip_tokens):
        v_f, m_f = self.encoder(clip_tokens)
        return (v_f, m_f) if self.encoder.has_visual_stream else m_f


def make_tokenizer_module(tokenizer: VideoTokenizer) -> TensorDictModule:
    return TensorDictModule(tokenizer, in_keys=[keys.CLIP_PIXELS], out_keys=[keys.CLIP_TOKENS, keys.RECON_TARGET])


def make_encoder_module(encoder: JointVisuomotorEncoder) -> TensorDictModule:
    out = [keys.VISUAL_EMBEDDING, keys.JOINT_EMBEDDING] if encoder.has_visual_stream else [keys.JOINT_EMBEDDING]
    return TensorDictModule(_EncoderOut(encoder), in_keys=[keys.CLIP_TOKENS], out_keys=out)


def make_decoder_module(decoder: ReconstructionDecoder) -> TensorDictModule:
    return TensorDictModule(decoder, in_keys=[keys.VISUAL_EMBEDDING], out_keys=[keys.RECON])


def head_in_keys(head: ActionHead, cond_key: str, cond_mask_key: str | None = None) -> list[str]:
    """Keys an action head reads, in the order of its forward's arguments."""
    in_keys = [cond_key] + ([cond_mask_key] if cond_mask_key is not None else [])
    if head.proprio_dim > 0:
        in_keys.append(keys.PROPRIO)
    return in_keys


class _HeadCall(nn.Module):
    """Calls ``head(cond, cond_valid, proprio)`` from the keys present in its TensorDictModule."""

    def __init__(self, head: ActionHead, has_mask: bool):
        super().__init__()
        self.head, self.has_mask = head, has_mask

    def forward(self, cond, *rest):
        cond_valid = rest[0] if self.has_mask else None
        proprio = rest[1 if self.has_mask else 0] if self.head.proprio_dim > 0 else None
        return self.head(cond, cond_valid, proprio)


def make_head_module(head: ActionHead, cond_key: str, cond_mask_key: str | None = None) -> TensorDictModule:
    """Inference head: regression (OFT) or Euler sampling (flow) -> ``action_pred [B, H, A]``."""
    in_keys = head_in_keys(head, cond_key, cond_mask_key)
    return TensorDictModule(_HeadCall(head, cond_mask_key is not None), in_keys=in_keys, out_keys=[keys.ACTION_PRED])


def make_pretrain_representation(
    encoder: JointVisuomotorEncoder, decoder: ReconstructionDecoder | None, tokenizer: VideoTokenizer | None = None
) -> TensorDictSequential:
    """(tokenizer ->) gated encoder -> reconstruction decoder. Without a tokenizer, reads cached ``clip_tokens``."""
    mods = [make_tokenizer_module(tokenizer)] if tokenizer is not None else []
    mods.append(make_encoder_module(encoder))
    if encoder.has_visual_stream:
        if decoder is None:
            raise ValueError(f"ablation {encoder.ablation!r} has a visual stream and needs a reconstruction decoder")
        mods.append(make_decoder_module(decoder))
    return TensorDictSequential(*mods)


def make_pretrain_graph(model: JVPModel, tokenizer: VideoTokenizer | None = None) -> TensorDictSequential:
    """Full pretraining graph: representation -> action head on M_f (``joint_embedding``)."""
    return TensorDictSequential(
        make_pretrain_representation(model.encoder, model.decoder, tokenizer),
        make_head_module(model.head, keys.JOINT_EMBEDDING),
    )


def make_teacher_graph(teacher: Teacher, tokenizer: VideoTokenizer | None = None) -> TensorDictSequential:
    """(tokenizer ->) frozen gated encoder -> ``teacher_embedding`` (pooled to the adapter's size)."""
    mods = [make_tokenizer_module(tokenizer)] if tokenizer is not None else []
    mods.append(TensorDictModule(teacher, in_keys=[keys.CLIP_TOKENS], out_keys=[keys.TEACHER_EMBEDDING]))
    return TensorDictSequential(*mods, selected_out_keys=[keys.TEACHER_EMBEDDING])


def student_head_keys(student: StudentVLA) -> tuple[str, str | None]:
    """(conditioning key, mask key) of the student's head: flow -> last-layer states; OFT -> action queries."""
    if student.backbone.num_action_queries:
        return keys.ACTION_QUERY_STATES, None
    return keys.VLM_OUTPUT, keys.VLM_MASK


def make_backbone_module(student: StudentVLA) -> TensorDictModule:
    out = [keys.VLM_STATES, keys.VLM_MASK, keys.VLM_OUTPUT]
    if student.backbone.num_action_queries:
        out.append(keys.ACTION_QUERY_STATES)
    return TensorDictModule(student.backbone, in_keys=[keys.PIXELS, keys.INSTRUCTION], out_keys=out)


def make_adapter_module(student: StudentVLA) -> TensorDictModule:
    return TensorDictModule(
        student.adapter, in_keys=[keys.VLM_STATES, keys.VLM_MASK], out_keys=[keys.ADAPTED_EMBEDDING]
    )


def make_student_head_module(student: StudentVLA) -> TensorDictModule:
    return make_head_module(student.head, *student_head_keys(student))


def make_student_representation(student: StudentVLA) -> TensorDictSequential:
    """VLM backbone -> adapter:
    ``[pixels, instruction] -> [vlm_states, vlm_mask, vlm_output, ..., adapted_embedding]``."""
    return TensorDictSequential(make_backbone_module(student), make_adapter_module(student))


def make_student_graph(student: StudentVLA) -> TensorDictSequential:
    """Backbone -> adapter -> F_a, and backbone (last layer) -> action head -> ``action_pred``: one VLM pass."""
    return TensorDictSequential(make_student_representation(student), make_student_head_module(student))


def make_rollout_policy(student: StudentVLA) -> TensorDictSequential:
    """Current observation -> action chunk ``action_pred [B, H, A]`` (no adapter, no future frames)."""
    return TensorDictSequential(
        make_backbone_module(student), make_student_head_module(student), selected_out_keys=[keys.ACTION_PRED]
    )
