"""`fvla analyze paac MODEL_DIR [MODEL_DIR ...]`: do nearby latent embeddings execute consistent actions?
The paper's Fig. 8 (main text, "Physical Consistency of Joint Visuomotor Embeddings") with its appendix metric
PAAC (:mod:`fvla_rl.analysis.paac`), on held-out windows of an episode store.

For each model directory:

* a pretrain (teacher) model, kind ``jvpm``: the embedding of a window is M_f, the gated encoder's joint
  visuomotor tokens of the window's clip, read from the store's latent cache of that model's tokenizer
  (``config.json`` ``extra.tokenizer_dir``; all N_m motor tokens, not pooled);
* a student, kind ``student``: F_a, the adapter's output from the window's current frame and instruction
  (what the alignment loss pulls towards M_f);

the action chunk of a window is the store's H actions from its first frame (H = the model's head horizon,
env units). Windows: the starts of the model's held-out episodes (its run's ``split.json`` when the model
directory sits in a run, else ``split_episodes`` with the run's / the default ``holdout_fraction``) on a
``--stride`` grid (default: a teacher's latent-cache stride, a student's run ``window_stride``), only those
whose chunk lies inside the episode (see below), ``--windows`` of them drawn by ``--seed``. Models on the
same store and split get the same windows, so the same PAAC matrix S.

Then: S of the chunks (DTW + median-heuristic RBF), each window's top-``k`` cosine neighbours (itself
excluded), their PAAC scores (Fig. 8's samples), random neighbours (chance), neighbours by S itself (the
best reachable), and the Spearman / Pearson correlation of all off-diagonal cosine similarities with S. A
second set of the same numbers (``other_episodes``) excludes neighbours from the window's own episode:
windows a few frames apart share most of their chunk and look alike, which the paper's statistic counts
as consistency too.

Run::

    fvla analyze paac runs/pretrain/default/model runs/align/wjvpm/model runs/align/wojvpm/model \\
        --labels teacher,w/JVPM,wo/JVPM --out runs/analysis/paac

It writes ``paac.json`` (per model: mean / median top-k PAAC, chance and oracle means, correlations, N,
sigma; the command) and ``paac.png`` (density of the top-k neighbours' PAAC per model, random neighbours
dashed, means as vertical lines), and prints one line per model. docs/analyses.md says how to read them.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from fvla_rl import keys
from fvla_rl.analysis import paac
from fvla_rl.analysis.loading import (
    AnalysisError,
    ModelEntry,
    default_labels,
    full_chunk_windows,
    held_out_episodes,
    open_entry,
    pick_windows,
    teacher_source,
)
from fvla_rl.atomic import atomic_write_json
from fvla_rl.data.store import StoreError
from fvla_rl.models.checkpoint import CheckpointError

EMBEDDING = {"jvpm": "M_f", "student": "F_a"}
# fewer windows than this make top-3 neighbours and the median heuristic mostly noise; the paper gives no number
MIN_WINDOWS = 16


@dataclass
class EmbeddingSet:
    """One model's embeddings of a window set: ``embeddings [N, ...]``, ``chunks [N, H, A]``, ``episode [N]``.

    ``windows`` (storage rows of the starts) and ``store`` name the window set: equal names, equal chunks.
    """

    label: str
    embeddings: torch.Tensor
    chunks: torch.Tensor
    episode: torch.Tensor
    windows: tuple[int, ...] = ()
    store: str = ""
    info: dict = field(default_factory=dict)


# --- the analysis on tensors


def paac_report(
    sets: list[EmbeddingSet], k: int = 3, pool: paac.Pool = "flatten", seed: int = 0
) -> tuple[list[dict], list[dict]]:
    """PAAC neighbour consistency of each embedding set: ``(rows for paac.json, curves for paac.png)``.

    The DTW matrix of a window set is computed once and shared by every model that has those windows.
    """
    rows, curves, memo = [], [], {}
    for es in sets:
        key = (es.store, es.windows, tuple(es.chunks.shape[1:])) if es.windows else id(es)
        t0 = time.perf_counter()
        if key not in memo:
            d = paac.dtw_matrix(es.chunks)
            sigma = paac.median_bandwidth(d)
            memo[key] = (paac.paac_matrix(d, sigma), sigma, time.perf_counter() - t0)
        s, sigma, dtw_s = memo[key]
        same_episode = es.episode[:, None] == es.episode[None, :]
        main = paac.consistency_summary(es.embeddings, s, k, pool, generator=torch.Generator().manual_seed(seed))
        try:
            other = paac.consistency_summary(
                es.embeddings, s, k, pool, exclude=same_episode, generator=torch.Generator().manual_seed(seed)
            )
        except ValueError as exc:  # one held-out episode, or one with nearly all the windows
            other = {"skipped": str(exc)}
        row = {
            "label": es.label,
            **es.info,
            "windows": int(es.chunks.shape[0]),
            "episodes": int(es.episode.unique().numel()),
            "chunk": list(es.chunks.shape[1:]),
            "embedding_shape": list(es.embeddings.shape[1:]),
            "k": k,
            "pool": pool,
            "sigma": sigma,
            **_numbers(main),
            "other_episodes": _numbers(other),
            "seconds_dtw": round(dtw_s, 3),
        }
        rows.append(row)
        curves.append(
            {
                "label": es.label,
                "scores": main["scores"].numpy(),
                "random_scores": main["random_scores"].numpy(),
                "mean": main["mean"],
                "chance_mean": main["chance_mean"],
                "windows": key,
            }
        )
    return rows, curves


def _numbers(summary: dict) -> dict:
    if "skipped" in summary:
        return summary
    names = ("mean", "median", "chance_mean", "chance_median", "oracle_mean", "spearman", "pearson")
    return {f"top_k_{n}" if n in ("mean", "median") else n: round(summary[n], 6) for n in names}


def save_paac_png(path: Path, curves: list[dict], k: int) -> None:
    """Fig. 8: density of the top-k neighbours' PAAC per model (solid), random neighbours (dashed), means (vertical)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    grid = np.linspace(0.0, 1.0, 401)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    shared = len({c["windows"] for c in curves}) == 1  # one window set: one chance curve for all models
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for i, c in enumerate(curves):
        col = colours[i % len(colours)]
        ax.plot(grid, paac.density(c["scores"], grid), color=col, lw=1.8, label=f"{c['label']} (mean {c['mean']:.3f})")
        ax.axvline(c["mean"], color=col, lw=0.9)
        if not shared or i == 0:
            rcol = "0.45" if shared else col
            name = "random neighbours" if shared else f"{c['label']}: random neighbours"
            ax.plot(
                grid,
                paac.density(c["random_scores"], grid),
                color=rcol,
                lw=1.2,
                ls="--",
                label=f"{name} (mean {c['chance_mean']:.3f})",
            )
            ax.axvline(c["chance_mean"], color=rcol, lw=0.8, ls="--")
    ax.set_xlim(0, 1)
    ax.set_ylim(bottom=0)
    ax.set_xlabel(f"PAAC of each window and its top-{k} cosine neighbours")
    ax.set_ylabel("probability density")
    ax.set_title(
        f"latent proximity vs. action consistency ({len(curves[0]['scores']) // k} held-out windows)", fontsize=10
    )
    ax.legend(fontsize=7, frameon=False)
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, path)


# --- embeddings (loading helpers: fvla_rl.analysis.loading)


@torch.no_grad()
def teacher_embeddings(entry: ModelEntry, cache, starts: torch.Tensor, batch_size: int) -> torch.Tensor:
    """M_f ``[N, N_m, D]`` of the windows at ``starts`` from their cached tokens (every motor token, not pooled)."""
    from fvla_rl.models.teacher import Teacher

    missing = cache.missing(starts)
    if missing:
        from fvla_rl.data.latents import rebuild_command

        raise AnalysisError(
            f"the latent cache {cache.path} lacks {len(missing)} of the {starts.numel()} windows (built with "
            f"cache_stride={cache.info.get('stride')}): pass --stride {cache.info.get('stride')} or rebuild it "
            f"(`{rebuild_command(entry.store, entry.stride)}`)."
        )
    teacher = Teacher.from_pretrained(entry.directory, target_tokens=None)
    return torch.cat([teacher(cache.get(b, [keys.CLIP_TOKENS])[keys.CLIP_TOKENS]) for b in starts.split(batch_size)])


@torch.no_grad()
def student_embeddings(entry: ModelEntry, episodes: list[int], starts: torch.Tensor, batch_size: int) -> torch.Tensor:
    """F_a ``[N, N_a, D]`` of the windows at ``starts`` from their current frame and instruction."""
    from fvla_rl.data.clips import ClipSampler
    from fvla_rl.models import graphs
    from fvla_rl.models.student import StudentVLA

    sampler = ClipSampler(
        entry.store,
        batch_size=batch_size,
        horizon=entry.horizon,
        frames=entry.frames,
        chunk=entry.chunk,
        pixels=True,
        clip_pixels=False,
        episodes=episodes,
    )  # the current frame of each window
    student = StudentVLA.from_pretrained(entry.directory).eval()
    rep = graphs.make_student_representation(student)
    out = []
    for b in starts.split(batch_size):
        td = sampler.gather(b).select(keys.PIXELS, keys.INSTRUCTION)
        out.append(rep(td)[keys.ADAPTED_EMBEDDING].float())
    return torch.cat(out)


def embed(entry: ModelEntry, n: int, seed: int, holdout_fraction: float | None, batch_size: int) -> EmbeddingSet:
    """The model's embeddings and chunks of its ``n`` held-out windows (cheap checks first, then the model)."""
    from fvla_rl.data.clips import ClipSampler

    cache = None
    if entry.kind == "jvpm":
        _, cache = teacher_source(entry)
        if entry.stride is None:
            entry.stride = int(cache.info.get("stride") or 1)
    held, split_from = held_out_episodes(entry.store, entry.run, holdout_fraction)
    available = full_chunk_windows(entry.store, held, entry.stride, entry.chunk)
    if available.numel() < MIN_WINDOWS:
        raise AnalysisError(
            f"only {available.numel()} held-out windows with a full {entry.chunk}-step action chunk "
            f"in {entry.store.path} "
            f"({len(held)} held-out episodes, stride {entry.stride}): PAAC needs at least {MIN_WINDOWS}; "
            f"collect more episodes, or pass --stride 1 or a larger --holdout-fraction."
        )
    starts = pick_windows(available, n, seed)
    batch = ClipSampler(
        entry.store, horizon=entry.horizon, frames=entry.frames, chunk=entry.chunk, pixels=False, episodes=held
    ).gather(starts)  # the chunks (and episode ids) of the windows
    t0 = time.perf_counter()
    emb = (
        teacher_embeddings(entry, cache, starts, batch_size)
        if entry.kind == "jvpm"
        else student_embeddings(entry, held, starts, batch_size)
    )
    info = {
        "dir": str(entry.directory),
        "kind": entry.kind,
        "embedding": EMBEDDING[entry.kind],
        "store": str(entry.store.path),
        "held_out_from": split_from,
        "held_out_episodes": len(held),
        "stride": entry.stride,
        "windows_available": int(available.numel()),
        "windows_requested": n,
        "seconds_embed": round(time.perf_counter() - t0, 3),
    }
    return EmbeddingSet(
        entry.label,
        emb,
        batch[keys.ACTION_CHUNK].float(),
        batch[keys.EPISODE],
        tuple(starts.tolist()),
        str(Path(entry.store.path).resolve()),
        info,
    )


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    p = argparse.ArgumentParser(prog="fvla analyze paac", description=__doc__.split("\n")[0])
    p.add_argument("models", nargs="+", metavar="MODEL_DIR", help="pretrain (jvpm) or student model directories")
    p.add_argument(
        "--store", default=None, help="episode store (default: the one each model's config.json extra.store records)"
    )
    p.add_argument(
        "--windows", type=int, default=256, help="held-out windows to compare (default 256; fewer if fewer exist)"
    )
    p.add_argument("--seed", type=int, default=0, help="which windows, and the random-neighbour baseline (default 0)")
    p.add_argument("--out", required=True, help="directory for paac.json and paac.png")
    p.add_argument(
        "--labels", default=None, help="comma-separated names in the order of the models (default: directory names)"
    )
    p.add_argument("-k", type=int, default=3, help="neighbours per window (default 3, the paper's top-3)")
    p.add_argument(
        "--pool",
        choices=("flatten", "mean"),
        default="flatten",
        help="embedding tokens flattened (default) or averaged",
    )
    p.add_argument(
        "--stride",
        type=int,
        default=None,
        help="window starts every STRIDE frames (default: a teacher's latent-cache stride, a student's window_stride)",
    )
    p.add_argument(
        "--horizon",
        type=int,
        default=None,
        help="clip length of the teacher's latent cache (default: the run's, else 17)",
    )
    p.add_argument(
        "--frames", type=int, default=None, help="frame-index strategy of that cache (default: the run's, else all)"
    )
    p.add_argument(
        "--holdout-fraction",
        type=float,
        default=None,
        help="hold out this fraction of the store's episodes (default: the model's run split.json, else 0.1)",
    )
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    labels = a.labels.split(",") if a.labels else default_labels(a.models)
    try:
        if len(labels) != len(a.models):
            raise AnalysisError(f"--labels names {len(labels)} models, {len(a.models)} model directories were given.")
        if a.windows < MIN_WINDOWS or a.k < 1 or a.k >= a.windows:
            raise AnalysisError(
                f"--windows must be at least {MIN_WINDOWS} and -k in 1..windows-1, got {a.windows} and {a.k}."
            )
        entries = [open_entry(d, lab, a.store, a.stride, a.horizon, a.frames) for d, lab in zip(a.models, labels)]
        sets = [embed(e, a.windows, a.seed, a.holdout_fraction, a.batch_size) for e in entries]
        rows, curves = paac_report(sets, a.k, a.pool, a.seed)
    except (AnalysisError, CheckpointError, StoreError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    save_paac_png(out / "paac.png", curves, a.k)
    atomic_write_json(
        out / "paac.json",
        {
            "command": "fvla analyze paac " + shlex.join(argv),
            "models": rows,
            "note": "PAAC = exp(-DTW/(2 sigma^2)), sigma = median sqrt(DTW) over pairs; top_k_*: "
            "PAAC of each window and its k nearest embeddings by cosine; chance_*: k random "
            "neighbours; oracle_mean: the k neighbours of highest PAAC; other_episodes: "
            "neighbours from the window's own episode excluded",
        },
    )
    for r in rows:
        print(
            f"{r['label']:<16} {r['embedding']} N={r['windows']:<4} top-{a.k} PAAC mean {r['top_k_mean']:.3f} "
            f"(chance {r['chance_mean']:.3f}, oracle {r['oracle_mean']:.3f})  "
            f"spearman {r['spearman']:+.3f}  sigma {r['sigma']:.3g}"
        )
    print(f"wrote {out / 'paac.json'} and {out / 'paac.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
