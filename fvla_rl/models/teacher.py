"""Teacher of post-training (paper section 3.2, fig. 2b): the frozen pretrained JVPM model
(tokenizer + gated encoder) producing the joint visuomotor embeddings M_f of the *future* clip,
the alignment target of ``beta * ||M_f - F_a||^2``.

Pooling to the student's size (ours; the paper does not say how M_f and F_a are matched): if the
student's adapter outputs fewer tokens (N_a) than M_f has (N_m), M_f is average-pooled along the token
axis into N_a contiguous groups (``adaptive_avg_pool1d``): motor tokens are ordered view-major / time /
space, so each pooled token averages neighbouring positions. ``target_tokens=None`` keeps all N_m tokens.

:meth:`Teacher.fingerprint` names what M_f depends on (weights, config, ``target_tokens``): it keys the
teacher-embedding cache (:mod:`fvla_rl.data.teacher_cache`).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch
from torch import nn

from fvla_rl.models.checkpoint import read_config
from fvla_rl.models.gating import JointVisuomotorEncoder
from fvla_rl.models.jvpm import JVPModel


def pool_tokens(x: torch.Tensor, num_tokens: int | None) -> torch.Tensor:
    """``[B, N, D] -> [B, num_tokens, D]`` by averaging contiguous token groups (identity if equal/None)."""
    if num_tokens is None or num_tokens == x.shape[1]:
        return x
    if num_tokens > x.shape[1]:
        raise ValueError(f"cannot pool {x.shape[1]} teacher tokens up to {num_tokens}")
    return nn.functional.adaptive_avg_pool1d(x.transpose(1, 2), num_tokens).transpose(1, 2)


class Teacher(nn.Module):
    """Frozen gated encoder: ``clip_tokens [B, N, C] -> teacher_embedding [B, N_a, D]``.

    The tokenizer is a separate module in the teacher graph (or the latent cache replaces it).
    """

    def __init__(self, encoder: JointVisuomotorEncoder, target_tokens: int | None = None):
        super().__init__()
        self.encoder = encoder.requires_grad_(False).eval()
        self.target_tokens = target_tokens
        self.source: dict | None = None  # {"weights", "config"} of the model directory it was loaded from

    def train(self, mode: bool = True):
        super().train(mode)
        self.encoder.eval()  # frozen
        return self

    @torch.no_grad()
    def forward(self, clip_tokens: torch.Tensor) -> torch.Tensor:
        _, m_f = self.encoder(clip_tokens)
        return pool_tokens(m_f, self.target_tokens)

    def fingerprint(self) -> str:
        """Hash of what M_f is a function of, besides the input tokens: the weights and config, and ``target_tokens``.

        Loaded from a model directory, the weights are named by its file's content digest
        (``model-<sha>.safetensors``, :mod:`fvla_rl.models.checkpoint`) and its config; otherwise every
        encoder weight is hashed (names, shapes, values).
        """
        if self.source is not None:
            weights = json.dumps(self.source, sort_keys=True, default=str)
        else:
            h = hashlib.sha256(repr(getattr(self.encoder, "config", None)).encode())
            for name, t in sorted(self.encoder.state_dict().items()):
                h.update(f"{name}{tuple(t.shape)}".encode())
                h.update(t.detach().float().cpu().numpy().tobytes())
            weights = h.hexdigest()
        return hashlib.sha256(json.dumps([weights, self.target_tokens]).encode()).hexdigest()[:20]

    @classmethod
    def from_pretrained(cls, directory: str | Path, target_tokens: int | None = None, device: str = "cpu") -> "Teacher":
        """The encoder of a pretrain model directory (:class:`fvla_rl.models.jvpm.JVPModel`)."""
        raw = read_config(directory, JVPModel.KIND)
        teacher = cls(JVPModel.from_pretrained(directory, device).encoder, target_tokens)
        teacher.source = {"weights": raw["weights"], "config": raw["config"]}
        return teacher
