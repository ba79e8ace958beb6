"""Physics-Aware Action Consistency (PAAC; paper appendix "Physics-Aware Action Consistency Score",
Algorithm ``alg:paac``) and the neighbour consistency of latent embeddings behind Fig. 8.

For action chunks ``A_i [T, D]`` (T steps, D actuation dims, in the store's own action units):

    D_ij  = DTW(A_i, A_j) = min over monotone alignment paths pi of  sum_{(k, m) in pi} ||A_i,k - A_j,m||_2^2
    sigma = median { sqrt(D_ij) : i != j }                      (the median heuristic)
    S_ij  = exp(-D_ij / (2 sigma^2))                            in [0, 1], S_ii = 1

A path runs from (0, 0) to (T-1, T'-1) in steps (1, 0), (0, 1), (1, 1): the classic symmetric DTW step
pattern, unweighted, as the paper's equation writes it. The paper's sentence says "sigma = the median of
all pairwise DTW distances" while its equation and Algorithm take the median of their square roots; we
follow the equation (sqrt, so sigma^2 is on the scale of D).

Fig. 8 (main text, "Physical Consistency of Joint Visuomotor Embeddings"): cosine similarities between
the latent embeddings of the same windows; for each target embedding its top-3 neighbours by cosine
(itself excluded) and the PAAC scores of those pairs, shown as a probability density per method.
:func:`neighbour_consistency` returns those ``N * k`` scores; :func:`random_neighbour_scores` the same
statistic for random neighbours (the chance level an embedding unrelated to the actions reaches),
:func:`oracle_neighbour_scores` the best any embedding could reach (neighbours chosen by S itself), and
:func:`similarity_correlation` the rank / linear correlation between the whole off-diagonal cosine matrix
and S (the paper "correlate[s the action similarity matrix] with the latent action similarity matrix").

Choices the paper leaves open (ours):

* embeddings ``[N, tokens, width]`` are flattened (``pool="flatten"``) before the cosine: M_f and the
  student's F_a are token sets in a fixed order (view / latent time / space), and the alignment loss
  matches them token by token, so the flattened vector is what "the embedding" is to the method; a mean
  over tokens (``pool="mean"``) discards that order and, after M_f's final LayerNorm, leaves every clip
  with nearly the same vector. Both are offered.
* chunks with padded steps (``action_mask`` False, windows within H-1 frames of an episode end) are left
  out by the caller (``fvla_rl.analysis.paac_cli``), not compared over their valid prefix: the DTW cost is
  a sum along a path at least ``max(T, T')`` steps long, so two short prefixes would look closer than
  two full chunks for being short, and the zero padding is no command the robot executed. The paper's
  ``A_i`` all have the same T.

Everything here is torch/numpy on tensors; nothing loads a model or a store.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
import torch

Pool = Literal["flatten", "mean"]


def dtw_distance(a, b) -> float:
    """DTW of ``a [T, D]`` and ``b [T', D]`` with squared-Euclidean step cost (the paper's equation).

    The plain O(T T') dynamic programme in float64, one pair at a time: the reference that
    :func:`dtw_matrix` (vectorised over pairs) is tested against.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1] or not len(a) or not len(b):
        raise ValueError(
            f"dtw_distance needs two non-empty [T, D] sequences of the same D, got {a.shape} and {b.shape}"
        )
    cost = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
    r = np.full((len(a) + 1, len(b) + 1), np.inf)
    r[0, 0] = 0.0
    for i in range(1, len(a) + 1):
        for j in range(1, len(b) + 1):
            r[i, j] = cost[i - 1, j - 1] + min(r[i - 1, j], r[i, j - 1], r[i - 1, j - 1])
    return float(r[-1, -1])


def _dtw_rows(cost: torch.Tensor) -> torch.Tensor:
    """DTW of every pair from its step costs ``[B, T, M, T'] -> [B, M]`` (pair (b, m): ``cost[b, :, m, :]``).

    One vectorised step per row of the grid: within row i the recursion R[i, j] = c_j + min(u_j, R[i, j-1]),
    with u_j = min(R[i-1, j], R[i-1, j-1]) (u_0 = R[i-1, 0]), unrolls to
    R[i, j] = min_{k<=j} (u_k + c_k + ... + c_j) = C_j + cummin_k (u_k - C_{k-1}), C the prefix sums of row i:
    a cumsum and a cummin per row instead of T' dependent steps.
    """
    row = cost[:, 0].cumsum(-1)  # row 0: the path can only go right
    for i in range(1, cost.shape[1]):
        up = torch.cat([row[..., :1], torch.minimum(row[..., 1:], row[..., :-1])], dim=-1)
        c = cost[:, i].cumsum(-1)
        shifted = torch.cat([torch.zeros_like(c[..., :1]), c[..., :-1]], dim=-1)  # C_{k-1}, C_{-1} = 0
        row = c + torch.cummin(up - shifted, dim=-1).values
    return row[..., -1]


def dtw_matrix(chunks: torch.Tensor, block_pairs: int = 16384) -> torch.Tensor:
    """Pairwise DTW distances of ``chunks [N, T, D] -> [N, N]`` (float64, symmetric, zero diagonal).

    Rows i of a block of anchors against every j >= (the block's first anchor), about ``block_pairs`` pairs a
    block: their step costs in one matrix product, ``|a|^2 + |b|^2 - 2 a.b`` clamped at 0, laid out
    ``[B, T, M, T']`` so that each grid row is a contiguous slice; then :func:`_dtw_rows`. The lower triangle
    is mirrored. Measured with one torch thread on the shared 2-core box (load average 7-11 from other
    jobs, so an idle core is faster): N = 500 chunks of T = 16, D = 7 (124,750 pairs) in 1.8-3.5 s, N = 256
    in 0.6-1.4 s, with :func:`paac_matrix`; the Python DP of :func:`dtw_distance` takes 1.3-2.2 ms a pair
    (~3 min for N = 500). Memory: ``block_pairs * T * T'`` float64 numbers (33 MB at the default).
    """
    if chunks.ndim != 3:
        raise ValueError(f"dtw_matrix needs chunks [N, T, D], got shape {tuple(chunks.shape)}")
    x = chunks.detach().to(torch.float64).cpu()
    n, t, _ = x.shape
    flat = x.reshape(n * t, -1)
    sq = (flat * flat).sum(-1)
    out = torch.zeros(n, n, dtype=torch.float64)
    a0 = 0
    while a0 < n - 1:
        m = n - a0  # partners a0 .. n-1 (the few j <= i inside the block are computed and dropped)
        a1 = a0 + max(1, min(n - 1 - a0, block_pairs // m))
        rows, cols = slice(a0 * t, a1 * t), slice(a0 * t, None)
        cost = torch.addmm(sq[None, cols], flat[rows], flat[cols].T, alpha=-2).add_(sq[rows, None]).clamp_min_(0)
        out[a0:a1, a0:] = _dtw_rows(cost.view(a1 - a0, t, m, t))
        a0 = a1
    out = torch.triu(out, diagonal=1)
    return out + out.T


def median_bandwidth(d: torch.Tensor) -> float:
    """sigma = median of sqrt(D_ij) over i != j (the paper's median heuristic; the midpoint for an even count)."""
    n = d.shape[0]
    off = ~torch.eye(n, dtype=torch.bool)
    if n < 2:
        raise ValueError("the median heuristic needs at least two action chunks")
    return float(torch.quantile(d[off].to(torch.float64).clamp_min(0).sqrt(), 0.5))


def paac_matrix(d: torch.Tensor, sigma: float | None = None) -> torch.Tensor:
    """PAAC similarities ``S = exp(-D / (2 sigma^2))`` of DTW distances ``D [N, N]``; sigma by :func:`median_bandwidth`.

    Raises ValueError when sigma is 0: then at least half of the pairs are identical chunks (e.g. a store of
    one repeated demonstration) and the kernel is undefined; the message says so.
    """
    sigma = median_bandwidth(d) if sigma is None else float(sigma)
    if not sigma > 0:
        raise ValueError(
            "the median of the pairwise DTW distances is 0: at least half of the pairs of action chunks are identical, "
            "so PAAC's median-heuristic bandwidth is undefined; use windows of more varied episodes."
        )
    return torch.exp(-d.to(torch.float64) / (2 * sigma**2))


def embedding_vectors(embeddings: torch.Tensor, pool: Pool = "flatten") -> torch.Tensor:
    """``[N, ...] -> [N, F]`` float64: flattened, or (``pool="mean"``) averaged over the token axis of
    ``[N, tokens, width]``."""
    e = embeddings.detach().to(torch.float64).cpu()
    if pool == "mean" and e.ndim >= 3:
        e = e.mean(dim=1)
    elif pool not in ("flatten", "mean"):
        raise ValueError(f"pool must be 'flatten' or 'mean', got {pool!r}")
    return e.reshape(e.shape[0], -1)


def cosine_matrix(embeddings: torch.Tensor, pool: Pool = "flatten") -> torch.Tensor:
    """Cosine similarities ``[N, N]`` of the embeddings ``[N, ...]`` (see :func:`embedding_vectors`)."""
    v = torch.nn.functional.normalize(embedding_vectors(embeddings, pool), dim=1)
    return v @ v.T


def _candidates(n: int, exclude: torch.Tensor | None, k: int) -> torch.Tensor:
    """``[N, N]`` bool: j may be a neighbour of i (never i itself, never an ``exclude``d pair); every row needs k."""
    allowed = ~torch.eye(n, dtype=torch.bool)
    if exclude is not None:
        allowed &= ~exclude.to(torch.bool)
    short = (allowed.sum(1) < k).nonzero().flatten()
    if short.numel():
        raise ValueError(
            f"{short.numel()} of the {n} embeddings have fewer than k={k} candidate neighbours "
            f"(e.g. index {int(short[0])}): use more windows or a smaller k"
        )
    return allowed


def _top_scores(rank_by: torch.Tensor, s: torch.Tensor, k: int, exclude: torch.Tensor | None) -> torch.Tensor:
    allowed = _candidates(s.shape[0], exclude, k)
    idx = rank_by.masked_fill(~allowed, -math.inf).topk(k, dim=1).indices  # [N, k]
    return s.to(torch.float64).gather(1, idx).reshape(-1)


def neighbour_consistency(
    embeddings: torch.Tensor, s: torch.Tensor, k: int = 3, pool: Pool = "flatten", exclude: torch.Tensor | None = None
) -> torch.Tensor:
    """PAAC scores ``[N * k]`` of each embedding's top-``k`` cosine neighbours (itself excluded): Fig. 8's samples.

    ``embeddings [N, ...]`` and ``s [N, N]`` (:func:`paac_matrix`) index the same windows; row-major, so
    ``out.view(N, k)[i]`` are target i's neighbours, nearest first. ``exclude [N, N]`` bool marks pairs that
    may not be neighbours (e.g. windows of the same episode).
    """
    return _top_scores(cosine_matrix(embeddings, pool), s, k, exclude)


def random_neighbour_scores(
    s: torch.Tensor, k: int = 3, generator: torch.Generator | None = None, exclude: torch.Tensor | None = None
) -> torch.Tensor:
    """The same statistic for ``k`` distinct neighbours drawn uniformly per target ``[N * k]``: the chance baseline."""
    return _top_scores(torch.rand(s.shape, generator=generator, dtype=torch.float64), s, k, exclude)


def oracle_neighbour_scores(s: torch.Tensor, k: int = 3, exclude: torch.Tensor | None = None) -> torch.Tensor:
    """The same statistic for the ``k`` neighbours with the highest PAAC ``[N * k]``: what a perfect embedding
    reaches."""
    return _top_scores(s.to(torch.float64), s, k, exclude)


def _ranks(x: torch.Tensor) -> torch.Tensor:
    """Ranks 0..n-1 of ``x [n]``, ties given their average rank (as Spearman's rho needs)."""
    order = torch.argsort(x)
    _, inverse, counts = torch.unique_consecutive(x[order], return_inverse=True, return_counts=True)
    first = torch.cumsum(counts, 0) - counts
    ranks = torch.empty_like(x, dtype=torch.float64)
    ranks[order] = (first + (counts - 1) / 2).to(torch.float64)[inverse]
    return ranks


def _pearson(x: torch.Tensor, y: torch.Tensor) -> float:
    x, y = x - x.mean(), y - y.mean()
    den = float(x.norm() * y.norm())
    return float((x * y).sum()) / den if den > 0 else float("nan")


def similarity_correlation(cos: torch.Tensor, s: torch.Tensor, exclude: torch.Tensor | None = None) -> dict[str, float]:
    """Spearman and Pearson correlation of the off-diagonal pairs i < j of ``cos [N, N]`` and ``s [N, N]``
    (without the pairs ``exclude [N, N]`` marks)."""
    i, j = torch.triu_indices(s.shape[0], s.shape[0], offset=1)
    if exclude is not None:
        keep = ~exclude.to(torch.bool)[i, j]
        i, j = i[keep], j[keep]
    x, y = cos[i, j].to(torch.float64), s[i, j].to(torch.float64)
    return {"spearman": _pearson(_ranks(x), _ranks(y)), "pearson": _pearson(x, y)}


def consistency_summary(
    embeddings: torch.Tensor,
    s: torch.Tensor,
    k: int = 3,
    pool: Pool = "flatten",
    exclude: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> dict:
    """Everything Fig. 8 and ``paac.json`` report for one embedding of one window set.

    Returns ``{"scores", "random_scores"}`` (float64 ``[N * k]`` tensors) and the numbers: ``mean``/``median``
    of the top-k PAAC, ``chance_mean`` (random neighbours), ``oracle_mean`` (neighbours by PAAC),
    ``spearman``/``pearson`` (:func:`similarity_correlation`); ``exclude`` leaves pairs out of all of them.
    """
    cos = cosine_matrix(embeddings, pool)
    scores = _top_scores(cos, s, k, exclude)
    rand = random_neighbour_scores(s, k, generator, exclude)
    return {
        "scores": scores,
        "random_scores": rand,
        "mean": float(scores.mean()),
        "median": float(scores.median()),
        "chance_mean": float(rand.mean()),
        "chance_median": float(rand.median()),
        "oracle_mean": float(oracle_neighbour_scores(s, k, exclude).mean()),
        **similarity_correlation(cos, s, exclude),
    }


def density(values, grid, bandwidth: float | None = None) -> np.ndarray:
    """Gaussian kernel density of ``values`` in [0, 1] on ``grid``, reflected at 0 and 1 (PAAC has no mass outside).

    Silverman's bandwidth ``0.9 min(std, IQR/1.34) n^(-1/5)`` unless given, floored at 0.01 so that a
    set of equal scores is a narrow peak, not a division by zero.
    """
    v = np.asarray(values, dtype=np.float64).ravel()
    g = np.asarray(grid, dtype=np.float64)
    if bandwidth is None:
        q75, q25 = np.percentile(v, [75, 25])
        spread = min(v.std(), (q75 - q25) / 1.34) or v.std()
        bandwidth = 0.9 * spread * len(v) ** -0.2
    h = max(float(bandwidth), 0.01)
    pts = np.concatenate([v, -v, 2.0 - v])  # the reflections keep the mass inside [0, 1]
    k = np.exp(-0.5 * ((g[:, None] - pts[None, :]) / h) ** 2).sum(1)
    return k / (len(v) * h * math.sqrt(2 * math.pi))
