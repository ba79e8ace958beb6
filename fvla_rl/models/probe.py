"""Linear probe: ridge regression from features to targets, scored by R^2 on held-out samples.

Used to check that tokens carry the task (``fvla probe``): features of a frame (tokenizer latents,
downsampled pixels) -> the positions of the objects in it. Pure tensors in and out.

Features are standardised with the training statistics (constant features are left unscaled); the
ridge penalty ``alpha`` is chosen from a grid by grouped K-fold cross-validation on the training
samples (groups = episodes, so neighbouring frames of one episode never sit on both sides of a
fold), then the probe is refitted on all training samples. One SVD per fit serves every alpha.

R^2 of a target (a group of columns, e.g. the xyz of an object) is the variance-weighted one,
``1 - sum(SSE) / sum(SST)`` over its columns with SST around the held-out mean; a column that does
not vary (a cube's height on the table) adds nothing to either sum. 1 is perfect, 0 is what
predicting the held-out mean gives, negative is worse than that.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

ALPHAS = tuple(10.0**k for k in range(-2, 6))


def r2_score(y_true: torch.Tensor, y_pred: torch.Tensor) -> float:
    """Variance-weighted R^2 of ``[N, K]`` predictions (NaN when no column varies)."""
    y_true, y_pred = y_true.double().reshape(len(y_true), -1), y_pred.double().reshape(len(y_pred), -1)
    sst = (y_true - y_true.mean(0)).pow(2).sum()
    if float(sst) <= 1e-12 * max(len(y_true), 1):
        return float("nan")
    return float(1.0 - (y_true - y_pred).pow(2).sum() / sst)


@dataclass
class Ridge:
    """``y = ((x - x_mean) / x_scale) @ weight + y_mean``."""

    x_mean: torch.Tensor
    x_scale: torch.Tensor
    y_mean: torch.Tensor
    weight: torch.Tensor
    alpha: float

    def predict(self, x: torch.Tensor) -> torch.Tensor:
        return ((x.double() - self.x_mean) / self.x_scale) @ self.weight + self.y_mean


def _standardise(x: torch.Tensor):
    mean = x.mean(0)
    scale = x.std(0)
    scale = torch.where(scale > 1e-8, scale, torch.ones_like(scale))
    return (x - mean) / scale, mean, scale


def fit_ridge(x: torch.Tensor, y: torch.Tensor, alphas=ALPHAS) -> list[Ridge]:
    """Ridge fits of ``y [N, K]`` on ``x [N, D]``, one per alpha (one SVD for all)."""
    x, y = x.double(), y.double()
    xs, x_mean, x_scale = _standardise(x)
    y_mean = y.mean(0)
    u, s, vh = torch.linalg.svd(xs, full_matrices=False)
    uty = u.T @ (y - y_mean)
    return [Ridge(x_mean, x_scale, y_mean, vh.T @ ((s / (s * s + a))[:, None] * uty), float(a)) for a in alphas]


def _folds(groups: torch.Tensor, k: int) -> list[torch.Tensor]:
    ids = groups.unique()
    return [torch.isin(groups, ids[i::k]) for i in range(min(k, len(ids)))]


def select_alpha(x: torch.Tensor, y: torch.Tensor, groups: torch.Tensor | None, alphas=ALPHAS, folds: int = 4) -> float:
    """The alpha of ``alphas`` with the lowest grouped K-fold validation error (the middle one without groups)."""
    if groups is None or groups.unique().numel() < 2:
        return float(alphas[len(alphas) // 2])
    err = torch.zeros(len(alphas), dtype=torch.float64)
    for val in _folds(groups, folds):
        fits = fit_ridge(x[~val], y[~val], alphas)
        for i, m in enumerate(fits):
            err[i] += (m.predict(x[val]) - y[val].double()).pow(2).sum()
    return float(alphas[int(err.argmin())])


@dataclass
class ProbeResult:
    r2: dict[str, float]  # target -> held-out R^2
    alpha: float
    y_true: torch.Tensor  # [N_test, K]
    y_pred: torch.Tensor  # [N_test, K]
    r2_train: dict[str, float] = field(default_factory=dict)


def ridge_probe(
    x_train: torch.Tensor,
    y_train: torch.Tensor,
    x_test: torch.Tensor,
    y_test: torch.Tensor,
    targets: dict[str, slice] | None = None,
    groups: torch.Tensor | None = None,
    alphas=ALPHAS,
    folds: int = 4,
) -> ProbeResult:
    """Fit a ridge probe on the training samples and score it on the held-out ones, per target.

    ``targets`` names column groups of ``y`` (default: one target per column, ``y0``, ``y1``, ...);
    ``groups [N_train]`` (e.g. episode ids) makes the alpha search leave whole groups out.
    """
    if x_train.ndim != 2 or y_train.ndim != 2 or len(x_train) != len(y_train) or len(x_test) != len(y_test):
        raise ValueError(
            f"expected x [N, D] and y [N, K] with matching N, got {tuple(x_train.shape)}, "
            f"{tuple(y_train.shape)}, {tuple(x_test.shape)}, {tuple(y_test.shape)}."
        )
    if len(x_train) < 2 or len(x_test) < 1:
        raise ValueError(
            f"a probe needs >= 2 training and >= 1 held-out samples, got {len(x_train)} and {len(x_test)}."
        )
    targets = targets or {f"y{i}": slice(i, i + 1) for i in range(y_train.shape[1])}
    alpha = select_alpha(x_train, y_train, groups, alphas, folds)
    model = fit_ridge(x_train, y_train, (alpha,))[0]
    pred, pred_train = model.predict(x_test), model.predict(x_train)
    r2 = {name: r2_score(y_test[:, sl], pred[:, sl]) for name, sl in targets.items()}
    r2_train = {name: r2_score(y_train[:, sl], pred_train[:, sl]) for name, sl in targets.items()}
    return ProbeResult(r2, alpha, y_test.double(), pred, r2_train)
