"""The process-global random state (torch, CUDA, numpy, python), saved and restored as one dict.

A checkpoint stores it so that a resumed run repeats the uninterrupted one (:mod:`fvla_rl.runs.checkpoint`), and a
closed-loop evaluation in the middle of training restores it so that evaluating changes no training draw
(:class:`fvla_rl.collectors.evaluation.PolicyEvaluator`). A leaf module: it imports nothing from fvla_rl, so both
may use it without importing each other (docs/architecture.md).
"""

from __future__ import annotations

import random

import numpy as np
import torch


def rng_state() -> dict:
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
