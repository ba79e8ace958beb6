"""Schedules of the training recipe (paper appendix "Training Protocol"); a leaf module that models
(the tokenizer fit) and stages both use.

* learning rate: linear warm-up over ``warmup_steps`` (the paper: 5,000), then cosine decay to
  ``min_ratio`` x the base rate at ``total_steps`` (the decay after warm-up is ours; the paper names
  only the warm-up);
* beta (the alignment weight): cosine decay from ``start`` to ``end`` over training (the paper: "a
  cosine decay schedule to the latent alignment loss coefficient"; it gives no values).
"""

from __future__ import annotations

import math

import torch


def warmup_cosine(step: int, warmup_steps: int, total_steps: int, min_ratio: float = 0.0) -> float:
    """Multiplier of the base learning rate after ``step`` optimizer steps (0-based)."""
    if warmup_steps > 0 and step < warmup_steps:
        return (step + 1) / warmup_steps
    span = max(1, total_steps - warmup_steps)
    progress = min(1.0, (step - warmup_steps) / span)
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


def make_lr_scheduler(optimizer: torch.optim.Optimizer, warmup_steps: int, total_steps: int, min_ratio: float = 0.0):
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: warmup_cosine(s, warmup_steps, total_steps, min_ratio)
    )


def cosine_decay(step: int, total_steps: int, start: float, end: float = 0.0) -> float:
    """``start`` at step 0 to ``end`` at ``total_steps`` along half a cosine."""
    progress = min(1.0, max(0, step) / max(1, total_steps))
    return end + (start - end) * 0.5 * (1 + math.cos(math.pi * progress))
