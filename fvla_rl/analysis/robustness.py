"""Robustness of the joint visuomotor embeddings to task-irrelevant visual perturbations (paper appendix,
"Robustness against Visually-Dominated Entanglement", Table 14 and Fig. 11): tensors in, tensors (or floats) out.

Perturbations act on the clip PIXELS (uint8 ``[B, T, V, 3, R, R]``, the tokenizer's input), so a model sees them
through its frozen tokenizer, as the paper's "noise injection" on the video frames; a latent cache holds clean tokens
only. Both are deterministic given a ``torch.Generator`` and return uint8 of the input's shape; a zero strength
returns an exact copy.

* :func:`color_jitter` - brightness, contrast, saturation and a hue rotation, torchvision ``ColorJitter``'s
  factor laws (brightness/contrast/saturation factor ~ U[1 - s, 1 + s], hue shift ~ U[-h, h] of a turn) written in
  torch (no torchvision). Ours where the paper is silent: one factor set per clip and view, shared by the clip's
  frames (a change of lighting or camera, not a flicker that would look like motion), the fixed order brightness ->
  contrast -> saturation -> hue (torchvision shuffles it), and the hue as a rotation of the chroma plane in YIQ space
  (a linear stand-in for torchvision's HSV hue shift: same intent, no HSV round trip).
* :func:`gaussian_noise` - i.i.d. N(0, std²) per pixel, channel, frame and view, ``std`` in units of the full range
  (0.05 = 12.75 of 255 levels), rounded and clipped to [0, 255].

The paper names the perturbations ("e.g. color jittering, Gaussian noise") but gives no strengths (its Fig. 11 has no
image in the source), so the defaults are ours: :data:`DEFAULTS`, torchvision's common ``ColorJitter(0.4, 0.4, 0.4,
0.1)`` (SimCLR's colour distortion at strength 0.5) and a noise std of 0.05; the command takes each strength as an
option.

Metrics (Table 14's rows; the table's caption is the paper's only definition):

* **Embedding MSE** - "the discrepancy between latent embeddings before and after noise injection":
  ``mean((M_f(clean) - M_f(perturbed))²)`` over windows, tokens and channels (:func:`embedding_mse`). M_f ends in a
  LayerNorm (ours, :mod:`fvla_rl.models.gating`), so every variant's tokens have unit scale; ``embedding_spread``
  (the same MSE between the clean embeddings of two *different* windows, averaged over pairs) puts the number on a
  scale: what a perturbation moves, as a fraction of how far windows lie apart.
* **Origin / Noise Action MSE** - "the error between predicted actions and ground-truth actions under clean and
  perturbed observations": the masked mean squared error of the predicted chunk against the demonstration's chunk,
  in normalised action units, over the valid chunk steps (``action_mask``) and action dimensions.
* **Action Bias** - "the action deviation induced by visual perturbations". The caption says no more, but the
  table's numbers do: in all three of its columns Action Bias equals Noise Action MSE minus Origin Action MSE to the
  last printed digit (0.0752 - 0.0691 = 0.0061, 0.0435 - 0.0399 = 0.0036, 0.0398 - 0.0371 = 0.0027), so that is
  ``action_bias`` here. It can be negative (a perturbation that happens to help). Two direct measures of the
  deviation are reported beside it: ``prediction_shift_mse``, the masked MSE between the perturbed and the clean
  prediction (0 iff the perturbation changes nothing), and ``mean_signed_shift``, the masked mean of perturbed minus
  clean (a systematic drift of the commands).
"""

from __future__ import annotations

import math
from typing import Callable

import torch

from fvla_rl.models.heads import masked_mean

# Paper, appendix Table 14 (\label{Tab.14}: "Performance comparison of LAPA-style, Villa-X-style, and our method under
# visual perturbations"), copied from the tex. Its columns are two latent-action baselines re-implemented on the
# paper's backbone and FutureVLA; it reports one number per metric (no perturbation breakdown, strengths or N).
PAPER_TABLE_14: dict[str, dict[str, float]] = {
    "LAPA-style": {
        "embedding_mse": 0.3047,
        "origin_action_mse": 0.0691,
        "noise_action_mse": 0.0752,
        "action_bias": 0.0061,
    },
    "Villa-X-style": {
        "embedding_mse": 0.0188,
        "origin_action_mse": 0.0399,
        "noise_action_mse": 0.0435,
        "action_bias": 0.0036,
    },
    "Ours": {"embedding_mse": 0.0054, "origin_action_mse": 0.0371, "noise_action_mse": 0.0398, "action_bias": 0.0027},
}
METRICS = ("embedding_mse", "origin_action_mse", "noise_action_mse", "action_bias")
METRIC_NAMES = {
    "embedding_mse": "Embedding MSE",
    "origin_action_mse": "Origin Action MSE",
    "noise_action_mse": "Noise Action MSE",
    "action_bias": "Action Bias",
}

# Gray and YIQ weights (ITU-R 601 luma, as torchvision's rgb_to_grayscale; the NTSC YIQ matrix)
_GRAY = (0.299, 0.587, 0.114)
_YIQ = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]], dtype=torch.float64)


def _check_clip(clip: torch.Tensor) -> None:
    if clip.dtype != torch.uint8 or clip.dim() != 6 or clip.shape[3] != 3:
        raise ValueError(f"expected a uint8 clip [B, T, V, 3, R, R], got {clip.dtype} {tuple(clip.shape)}")


def _to_uint8(x: torch.Tensor) -> torch.Tensor:
    return (x * 255.0).round().clamp(0, 255).to(torch.uint8)


def _gray(x: torch.Tensor) -> torch.Tensor:
    """``[..., 3, R, R] -> [..., 1, R, R]`` luma."""
    r, g, b = x.unbind(-3)
    return (_GRAY[0] * r + _GRAY[1] * g + _GRAY[2] * b).unsqueeze(-3)


def _rotate_hue(x: torch.Tensor, turns: torch.Tensor) -> torch.Tensor:
    """Rotate the chroma (I, Q) of ``x [B, T, V, 3, R, R]`` by ``turns [B, 1, V]`` of a full turn, luma Y kept."""
    yiq = _YIQ.to(x.dtype)
    theta = 2 * math.pi * turns
    cos, sin = theta.cos(), theta.sin()
    z = torch.einsum("ij,btvjhw->btvihw", yiq, x)
    i, q = z[:, :, :, 1], z[:, :, :, 2]
    c, s = cos[..., None, None], sin[..., None, None]
    z = torch.stack([z[:, :, :, 0], c * i - s * q, s * i + c * q], dim=3)
    return torch.einsum("ij,btvjhw->btvihw", torch.linalg.inv(yiq), z)


def color_jitter(
    clip: torch.Tensor,
    brightness: float = 0.4,
    contrast: float = 0.4,
    saturation: float = 0.4,
    hue: float = 0.1,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Colour jitter of ``clip`` uint8 ``[B, T, V, 3, R, R]`` -> uint8, same shape.

    One factor set per clip and view, shared over its T frames: brightness ``x * f``, contrast
    ``f x + (1 - f) mean(gray)`` (the frame's mean luma), saturation ``f x + (1 - f) gray``, each with
    ``f ~ U[1 - s, 1 + s]`` and clipped to [0, 1] as torchvision does, then a hue rotation by ``U[-hue, hue]`` of a
    turn. The four uniforms are always drawn, so one strength set to 0 leaves the other factors of the same generator
    unchanged; an op of strength 0 is skipped (exact).
    """
    _check_clip(clip)
    for name, s, top in (
        ("brightness", brightness, 1.0),
        ("contrast", contrast, 1.0),
        ("saturation", saturation, 1.0),
        ("hue", hue, 0.5),
    ):
        if not 0.0 <= s <= top:
            raise ValueError(f"colour-jitter {name} must be in [0, {top}], got {s}")
    b, _, v = clip.shape[:3]
    u = (
        2.0 * torch.rand(b, 1, v, 4, generator=generator, dtype=torch.float64) - 1.0
    )  # U[-1, 1]: one set per clip and view
    x = clip.double() / 255.0

    def f(k: int, s: float) -> torch.Tensor:  # the k-th factor U[1 - s, 1 + s], [B, 1, V, 1, 1, 1]
        return (1.0 + s * u[..., k])[..., None, None, None]

    if brightness:
        x = (x * f(0, brightness)).clamp(0, 1)
    if contrast:
        mean = _gray(x).mean(dim=(-3, -2, -1), keepdim=True)
        x = (f(1, contrast) * x + (1 - f(1, contrast)) * mean).clamp(0, 1)
    if saturation:
        x = (f(2, saturation) * x + (1 - f(2, saturation)) * _gray(x)).clamp(0, 1)
    if hue:
        x = _rotate_hue(x, hue * u[..., 3]).clamp(0, 1)
    return _to_uint8(x) if (brightness or contrast or saturation or hue) else clip.clone()


def gaussian_noise(clip: torch.Tensor, std: float = 0.05, generator: torch.Generator | None = None) -> torch.Tensor:
    """``clip`` uint8 ``[B, T, V, 3, R, R]`` plus i.i.d. N(0, (255 std)²) per pixel, rounded and clipped -> uint8, same
    shape."""
    _check_clip(clip)
    if not 0.0 <= std <= 1.0:
        raise ValueError(f"Gaussian-noise std must be in [0, 1] (a fraction of the 0-255 range), got {std}")
    if not std:
        return clip.clone()
    noise = torch.randn(clip.shape, generator=generator, dtype=torch.float32)
    return (clip.float() + 255.0 * std * noise).round().clamp(0, 255).to(torch.uint8)


PERTURBATIONS: dict[str, Callable[..., torch.Tensor]] = {"jitter": color_jitter, "noise": gaussian_noise}
DEFAULTS: dict[str, dict[str, float]] = {
    "jitter": {"brightness": 0.4, "contrast": 0.4, "saturation": 0.4, "hue": 0.1},
    "noise": {"std": 0.05},
}


def perturb(
    name: str, clip: torch.Tensor, settings: dict[str, float], generator: torch.Generator | None = None
) -> torch.Tensor:
    """The perturbation ``name`` of :data:`PERTURBATIONS` with its strengths ``settings``."""
    if name not in PERTURBATIONS:
        raise ValueError(f"unknown perturbation {name!r}: one of {sorted(PERTURBATIONS)}")
    return PERTURBATIONS[name](clip, **settings, generator=generator)


# --- metrics


def embedding_mse(clean: torch.Tensor, perturbed: torch.Tensor) -> float:
    """Mean over windows, tokens and channels of ``(clean - perturbed)²``, ``[N, ...]`` each."""
    if clean.shape != perturbed.shape:
        raise ValueError(f"embeddings of different shapes: {tuple(clean.shape)} and {tuple(perturbed.shape)}")
    return float((clean.double() - perturbed.double()).pow(2).mean())


def embedding_spread(clean: torch.Tensor) -> float:
    """The embedding MSE between two different windows, averaged over all pairs i != j of ``clean [N, ...]``.

    Equal to twice the across-window (unbiased) variance, averaged over tokens and channels:
    ``mean_{i != j} mean((x_i - x_j)²) = 2 mean(var_N(x))``.
    """
    if clean.shape[0] < 2:
        raise ValueError("the embedding spread needs at least two windows")
    return float(2.0 * clean.double().flatten(1).var(dim=0, unbiased=True).mean())


def masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """Mean of ``(pred - target)²`` ``[N, H, A]`` over the steps where ``mask [N, H]`` is True and every action
    dimension."""
    return float(masked_mean((pred.double() - target.double()).pow(2), mask))


def _per_window(values: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """``[N, H, A] -> [N]``: each window's mean over its valid steps and dimensions."""
    m = torch.ones(values.shape[:2], dtype=values.dtype) if mask is None else mask.to(values.dtype)
    return (values * m[..., None]).sum((1, 2)) / (m.sum(1) * values.shape[2]).clamp_min(1.0)


def _sem(x: torch.Tensor) -> float:
    return float(x.std(unbiased=True) / math.sqrt(x.numel())) if x.numel() > 1 else float("nan")


def action_metrics(
    clean_pred: torch.Tensor, perturbed_pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None
) -> dict[str, float]:
    """Table 14's action rows from chunks ``[N, H, A]`` (normalised units) and ``mask [N, H]`` (valid steps).

    ``action_bias`` = noise - origin action MSE (the paper's numbers; module docstring); ``action_bias_sem`` is the
    standard error of the per-window paired differences (each window's mean over its valid steps), a yardstick for
    whether a bias is larger than the spread between windows. ``prediction_shift_mse`` and ``mean_signed_shift``
    measure the deviation of the perturbed from the clean prediction directly.
    """
    if not clean_pred.shape == perturbed_pred.shape == target.shape:
        raise ValueError(
            f"chunks of different shapes: {tuple(clean_pred.shape)}, "
            f"{tuple(perturbed_pred.shape)}, {tuple(target.shape)}"
        )
    c, p, t = clean_pred.double(), perturbed_pred.double(), target.double()
    origin, noise = masked_mse(c, t, mask), masked_mse(p, t, mask)
    paired = _per_window((p - t).pow(2), mask) - _per_window((c - t).pow(2), mask)
    return {
        "origin_action_mse": origin,
        "noise_action_mse": noise,
        "action_bias": noise - origin,
        "action_bias_sem": _sem(paired),
        "prediction_shift_mse": masked_mse(p, c, mask),
        "mean_signed_shift": float(masked_mean(p - c, mask)),
    }


def mean_chunk_mse(target: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """The action MSE of always predicting the windows' mean chunk (per step and dimension, over the valid steps), from
    ``target [N, H, A]``: the floor a model must beat before its action MSEs say it predicts anything."""
    m = torch.ones(target.shape[:2], dtype=torch.bool) if mask is None else mask
    w = m.to(torch.float64)[..., None]
    mean = (target.double() * w).sum(0) / w.sum(0).clamp_min(1.0)  # [H, A]
    return masked_mse(mean.expand_as(target), target, m)


def robustness_metrics(
    clean_emb: torch.Tensor,
    perturbed_emb: torch.Tensor,
    clean_pred: torch.Tensor,
    perturbed_pred: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor | None = None,
) -> dict[str, float]:
    """Every number of one model under one perturbation: embeddings ``[N, ...]``, chunks ``[N, H, A]``,
    ``mask [N, H]``."""
    mse = embedding_mse(clean_emb, perturbed_emb)
    spread = embedding_spread(clean_emb)
    per_window = (clean_emb.double() - perturbed_emb.double()).pow(2).flatten(1).mean(1)
    return {
        "embedding_mse": mse,
        "embedding_mse_sem": _sem(per_window),
        "embedding_spread": spread,
        "embedding_mse_relative": mse / spread if spread > 0 else float("nan"),
        **action_metrics(clean_pred, perturbed_pred, target, mask),
    }


# --- the table


def _fmt(x: float | None) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{x:.4f}" if abs(x) >= 1e-3 or x == 0 else f"{x:.2e}"


def markdown_table(rows: list[dict], paper: dict[str, dict[str, float]] = PAPER_TABLE_14) -> str:
    """One row per (model, perturbation) of ``rows`` (each with ``label``, ``variant``, ``perturbation``, ``windows``
    and the metrics), then the paper's Table 14 rows (``paper``) under the same columns."""
    head = [
        "perturbation",
        "model",
        "variant",
        "N",
        *(METRIC_NAMES[m] for m in METRICS),
        "rel. emb. MSE",
        "pred. shift MSE",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * 3 + ["---:"] * (len(head) - 3)) + "|"]
    for r in rows:
        sem = r.get("action_bias_sem")
        bias = _fmt(r["action_bias"]) + (f" ± {_fmt(sem)}" if sem is not None and not math.isnan(sem) else "")
        cells = [
            r["perturbation"],
            r["label"],
            r["variant"],
            str(r["windows"]),
            _fmt(r["embedding_mse"]),
            _fmt(r["origin_action_mse"]),
            _fmt(r["noise_action_mse"]),
            bias,
            _fmt(r.get("embedding_mse_relative")),
            _fmt(r.get("prediction_shift_mse")),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    for name, p in paper.items():
        cells = ["paper Tab. 14 (mix unstated)", name, "paper", "-", *(_fmt(p[m]) for m in METRICS), "-", "-"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
