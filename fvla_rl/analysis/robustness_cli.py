"""`fvla analyze robustness MODEL_DIR [MODEL_DIR ...]`: how much do task-irrelevant visual perturbations move the joint
visuomotor embeddings M_f and the actions predicted from them? The paper's Table 14 (appendix "Robustness against
Visually-Dominated Entanglement", Fig. 11), on held-out windows of an episode store, for pretrain (JVPM) models, e.g.
the gating ablations (b) ``ablation=motor_only``, (c) ``split_no_gate``, (d) ``full``.

For each model and each perturbation (:mod:`fvla_rl.analysis.robustness`: colour jitter, Gaussian pixel noise):

    clean clip pixels     -> the model's tokenizer -> gated encoder -> M_f          -> action head -> chunk
    perturbed clip pixels -> the same               -> the same      -> M_f(perturbed) -> the same  -> chunk(perturbed)

and Table 14's numbers: Embedding MSE (M_f clean vs perturbed), Origin / Noise Action MSE (the clean / perturbed
prediction against the demonstration's chunk, normalised action units, valid chunk steps only), Action Bias (noise -
origin MSE, what the paper's numbers are; see the module above), and beside them the embedding MSE relative to the
spread of M_f across windows and the MSE between the perturbed and the clean prediction.

The perturbation reaches the model through its tokenizer: the clips are read as pixels from the store, perturbed, and
tokenised by the VAE the model was pretrained with (``config.json`` ``extra.tokenizer_dir``); the clean clips take the
same path (not the latent cache, which may hold float16 tokens: the clean/perturbed difference is the perturbation's
alone). Determinism: a window's perturbation and a flow head's sampling noise are drawn from generators seeded by
(``--seed``, perturbation, the window's storage row), so they do not depend on the batch size, every model on the same
windows sees the same perturbed pixels, and a flow head samples clean and perturbed chunks from the same noise.

Windows: the model's held-out episodes (its run's ``split.json`` when the model directory sits in a run, else
``split_episodes`` with the run's / the default ``holdout_fraction``, as ``fvla analyze paac``), starts every
``--stride`` frames (4), ``--windows`` of them drawn by ``--seed``. Unlike PAAC, windows near an episode's end are kept
and their chunk's padded steps masked out of the action MSEs (an MSE over fewer steps is not smaller for it).

Run::

    fvla analyze robustness runs/pretrain/motor_only/model runs/pretrain/split_no_gate/model runs/pretrain/full/model \\
        --labels "(b) motor-only,(c) split no gate,(d) gated" --out runs/analysis/robustness

It writes ``robustness.json`` (the command, the perturbation settings, per model and perturbation every number with
N), ``robustness.md`` (the table, printed too, with the paper's Table 14 rows beneath) and ``perturbations.png`` (the
first window's first frame, both views, clean and perturbed). docs/analyses.md says how to read them.
"""

from __future__ import annotations

import argparse
import math
import os
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from fvla_rl import keys
from fvla_rl.analysis import robustness
from fvla_rl.analysis.loading import (
    AnalysisError,
    ModelEntry,
    default_labels,
    held_out_episodes,
    load_tokenizer,
    open_entry,
    pick_windows,
    read_json,
    teacher_tokens,
)
from fvla_rl.atomic import atomic_write_json, atomic_write_text
from fvla_rl.data.store import StoreError
from fvla_rl.models.checkpoint import CheckpointError

STRIDE = 4  # the default cache_stride of `fvla tokenizer`: the windows pretraining drew
# fewer windows than this leave the means to a handful of clips (ours; the paper gives no N)
MIN_WINDOWS = 8


def window_seed(seed: int, stream: int, row: int) -> int:
    """The generator seed of one window's random draws: stream 0 is a flow head's noise, 1.. the perturbations."""
    return ((seed * 1_000_003 + stream) * 10_000_019 + row) % (2**63 - 1)


# --- loading: a model's windows, normaliser and tokenizer


@dataclass
class Windows:
    """A model's held-out windows: storage rows ``starts [N]``, ``chunks [N, H, A]`` (env units), ``mask [N, H]``."""

    starts: torch.Tensor
    chunks: torch.Tensor
    mask: torch.Tensor
    proprio: torch.Tensor | None
    info: dict


def model_windows(entry: ModelEntry, n: int, seed: int, holdout_fraction: float | None) -> Windows:
    """``n`` of the model's held-out window starts on its ``stride`` grid, drawn by ``seed``, with their chunks.

    Every start of the grid, the last frames of an episode included: their padded chunk steps are masked out of the
    MSEs (``action_mask``), which, unlike PAAC's DTW, are not smaller for covering fewer steps.
    """
    from fvla_rl.data.clips import ClipSampler, window_starts

    held, split_from = held_out_episodes(entry.store, entry.run, holdout_fraction)
    available = window_starts(entry.store, held, entry.stride)
    if available.numel() < MIN_WINDOWS:
        raise AnalysisError(
            f"only {available.numel()} held-out windows in {entry.store.path} ({len(held)} held-out episodes, stride "
            f"{entry.stride}): the robustness analysis needs at least {MIN_WINDOWS}; collect more episodes, or pass "
            "--stride 1 or a larger --holdout-fraction."
        )
    starts = pick_windows(available, n, seed)
    batch = ClipSampler(
        entry.store, horizon=entry.horizon, frames=entry.frames, chunk=entry.chunk, pixels=False, episodes=held
    ).gather(starts)
    proprio = batch.get(keys.PROPRIO) if keys.PROPRIO in batch.keys() else None
    info = {
        "held_out_from": split_from,
        "held_out_episodes": len(held),
        "episodes": int(batch[keys.EPISODE].unique().numel()),
        "stride": entry.stride,
        "windows_available": int(available.numel()),
        "windows_requested": n,
        "valid_chunk_steps": int(batch[keys.ACTION_MASK].sum()),
    }
    return Windows(starts, batch[keys.ACTION_CHUNK].float(), batch[keys.ACTION_MASK], proprio, info)


def model_normalizer(entry: ModelEntry):
    """(the :class:`~fvla_rl.models.normalizer.Normalizer` of the model's actions on this store, where it came from).

    The statistics the model was trained with (``config.json`` ``extra``; for a mixture, those of this store), else this
    store's statistics in the run's (or the default) ``norm_mode``, as pretraining computes them.
    """
    from fvla_rl.models.normalizer import StoreNormalizers, normalizer_from_extra

    extra = entry.raw.get("extra", {})
    norm = normalizer_from_extra(extra)
    here = Path(entry.store.path).resolve()
    if isinstance(norm, StoreNormalizers):
        paths = [Path(p).resolve() for p in extra.get("stores", [])]
        if here in paths:
            i = paths.index(here)
            return norm.normalizers[i], f"config.json extra (mixture store {norm.names[i]})"
        norm = None  # trained on a mixture without this store: its statistics, as for an unrecorded normaliser
    elif norm is not None:
        return norm, "config.json extra"
    from fvla_rl.data.stats import store_statistics
    from fvla_rl.models.normalizer import Normalizer
    from fvla_rl.runs.train import TrainLoopConfig

    mode = read_json(entry.run / "config.json").get("norm_mode") if entry.run is not None else None
    mode = mode or TrainLoopConfig.norm_mode
    return Normalizer.from_stats(
        **store_statistics(entry.store, mode)
    ), f"store statistics ({mode}; the model records none)"


def check_geometry(entry: ModelEntry, tok_dir: str, tokenizer) -> None:
    """The tokens the tokenizer makes of this store's clips are the tokens the model reads (count and width)."""
    from fvla_rl.models.gating import TokenLayout

    layout = TokenLayout.from_clip(tokenizer.clip_frames, entry.store.meta.resolution, tokenizer.num_views)
    have, want = (layout.num_tokens, tokenizer.token_dim), (teacher_tokens(entry), entry.raw["config"]["token_dim"])
    if have != want:
        raise AnalysisError(
            f"the tokenizer {tok_dir} makes {have[0]} tokens of width {have[1]} "
            f"of a {tokenizer.clip_frames}-frame clip "
            f"of {entry.store.path}, the model {entry.directory} reads {want[0]} of width {want[1]}: it was pretrained "
            "on clips of another geometry (pass the pretraining run's --horizon/--frames, or its store)."
        )


# --- the analysis


@torch.no_grad()
def clip_tokens(
    entry: ModelEntry, tokenizer, starts: torch.Tensor, perturbations: dict[str, dict], seed: int, batch_size: int
) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """Tokens ``{"clean" | name: [N, N_tok, C]}`` of the clips at ``starts`` clean and under each perturbation, and the
    first window's clips ``{"clean" | name: [T, V, 3, R, R]}`` (for the figure)."""
    from fvla_rl.data.clips import ClipSampler

    sampler = ClipSampler(
        entry.store, horizon=entry.horizon, frames=entry.frames, chunk=1, pixels=True, clip_pixels=True
    )
    names = ["clean", *perturbations]
    tokens, sample = {k: [] for k in names}, {}
    for b in starts.split(batch_size):
        clip = sampler.gather(b)[keys.CLIP_PIXELS]  # [B, T, V, 3, R, R] uint8
        for stream, name in enumerate(names):
            if name == "clean":
                x = clip
            else:
                x = torch.cat(
                    [
                        robustness.perturb(
                            name,
                            clip[i : i + 1],
                            perturbations[name],
                            torch.Generator().manual_seed(window_seed(seed, stream, int(row))),
                        )
                        for i, row in enumerate(b.tolist())
                    ]
                )
            if name not in sample:
                sample[name] = x[0].clone()
            tokens[name].append(tokenizer(x)[0].float())
    return {k: torch.cat(v) for k, v in tokens.items()}, sample


@torch.no_grad()
def predict(
    model, tokens: torch.Tensor, proprio: torch.Tensor | None, noise: torch.Tensor, batch_size: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """(M_f ``[N, N_m, D]``, predicted chunk ``[N, H, A]``, normalised units) of ``tokens [N, N_tok, C]``.

    A flow head integrates from ``noise [N, H, A]`` (the same for clean and perturbed tokens); the OFT head is
    deterministic.
    """
    from fvla_rl.models.heads import FlowMatchingHead

    embs, chunks = [], []
    for i in range(0, tokens.shape[0], batch_size):
        sl = slice(i, i + batch_size)
        _, m_f = model.encoder(tokens[sl])
        p = proprio[sl] if proprio is not None else None
        if isinstance(model.head, FlowMatchingHead):
            chunk = model.head.sample(m_f, None, p, noise=noise[sl])
        else:
            chunk = model.head(m_f, None, p)
        embs.append(m_f.float())
        chunks.append(chunk.float())
    return torch.cat(embs), torch.cat(chunks)


def analyse(entry: ModelEntry, tokens: dict[str, torch.Tensor], win: Windows, seed: int, batch_size: int) -> list[dict]:
    """One row per perturbation of one model (its M_f and chunks from clean and perturbed tokens)."""
    from fvla_rl.models.gating import ABLATIONS
    from fvla_rl.models.jvpm import JVPModel

    t0 = time.perf_counter()
    model = JVPModel.from_pretrained(entry.directory).eval()
    normalizer, norm_from = model_normalizer(entry)
    target = normalizer.normalize_actions(win.chunks, win.mask).float()
    proprio = None
    if model.head.proprio_dim > 0:
        if win.proprio is None:
            raise AnalysisError(
                f"{entry.directory}'s action head reads proprio, which the store {entry.store.path} does not hold."
            )
        proprio = normalizer.normalize_proprio(win.proprio.float()).float()
    h, a = model.head.horizon, model.head.action_dim
    noise = torch.cat(
        [
            torch.randn(1, h, a, generator=torch.Generator().manual_seed(window_seed(seed, 0, int(r))))
            for r in win.starts
        ]
    )
    clean_emb, clean_pred = predict(model, tokens["clean"], proprio, noise, batch_size)
    ablation = entry.raw["config"]["jvpm"]["encoder"].get("ablation", "full")
    common = {
        "label": entry.label,
        "dir": str(entry.directory),
        "ablation": ablation,
        "variant": ABLATIONS.get(ablation, ablation),
        "head": entry.raw["config"]["jvpm"]["head"]["kind"],
        "store": str(entry.store.path),
        "windows": int(win.starts.numel()),
        **win.info,
        "chunk": [h, a],
        "embedding_shape": list(clean_emb.shape[1:]),
        "normalizer": norm_from,
        "mean_chunk_mse": robustness.mean_chunk_mse(target, win.mask),
    }
    rows = []
    for name in tokens:
        if name == "clean":
            continue
        emb, pred = predict(model, tokens[name], proprio, noise, batch_size)
        m = robustness.robustness_metrics(clean_emb, emb, clean_pred, pred, target, win.mask)
        # full precision (action_bias is noise - origin to the last digit); NaN (no spread) as null: strict JSON
        rows.append({**common, "perturbation": name, **{k: None if math.isnan(v) else v for k, v in m.items()}})
    for r in rows:
        r["seconds_model"] = round(time.perf_counter() - t0, 3)
    return rows


def save_perturbations_png(path: Path, sample: dict[str, torch.Tensor], settings: dict[str, dict]) -> None:
    """The first window's first frame, one row per view, clean then each perturbation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(sample)
    views = sample["clean"].shape[1]
    fig, axes = plt.subplots(views, len(names), figsize=(2.4 * len(names), 2.4 * views), squeeze=False)
    for j, name in enumerate(names):
        for v in range(views):
            ax = axes[v][j]
            ax.imshow(sample[name][0, v].permute(1, 2, 0).numpy(), interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if v == 0:
                strengths = [f"{k} {x:g}" for k, x in settings.get(name, {}).items()]
                lines = [", ".join(strengths[i : i + 2]) for i in range(0, len(strengths), 2)]
                ax.set_title("\n".join([name, *lines]), fontsize=7)
            if j == 0:
                ax.set_ylabel(f"view {v}", fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, path)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    p = argparse.ArgumentParser(prog="fvla analyze robustness", description=__doc__.split("\n")[0])
    p.add_argument(
        "models",
        nargs="+",
        metavar="MODEL_DIR",
        help="pretrain (jvpm) model directories, e.g. the (b)/(c)/(d) ablations",
    )
    p.add_argument(
        "--store", default=None, help="episode store (default: the one each model's config.json extra.store records)"
    )
    p.add_argument("--out", required=True, help="directory for robustness.json, robustness.md and perturbations.png")
    p.add_argument(
        "--labels", default=None, help="comma-separated names in the order of the models (default: directory names)"
    )
    p.add_argument("--windows", type=int, default=256, help="held-out windows (default 256; fewer if fewer exist)")
    p.add_argument(
        "--seed", type=int, default=0, help="which windows, the perturbations and a flow head's noise (default 0)"
    )
    p.add_argument(
        "--perturbations", default="jitter,noise", help="comma-separated, of: " + ", ".join(robustness.PERTURBATIONS)
    )
    d = robustness.DEFAULTS
    p.add_argument(
        "--brightness",
        type=float,
        default=d["jitter"]["brightness"],
        help="jitter: factor ~ U[1-b, 1+b] (default %(default)s)",
    )
    p.add_argument(
        "--contrast",
        type=float,
        default=d["jitter"]["contrast"],
        help="jitter: factor ~ U[1-c, 1+c] (default %(default)s)",
    )
    p.add_argument(
        "--saturation",
        type=float,
        default=d["jitter"]["saturation"],
        help="jitter: factor ~ U[1-s, 1+s] (default %(default)s)",
    )
    p.add_argument(
        "--hue",
        type=float,
        default=d["jitter"]["hue"],
        help="jitter: hue rotation ~ U[-h, h] turns (default %(default)s)",
    )
    p.add_argument(
        "--noise-std",
        type=float,
        default=d["noise"]["std"],
        help="noise: std as a fraction of 0-255 (default %(default)s)",
    )
    p.add_argument("--stride", type=int, default=STRIDE, help=f"window starts every STRIDE frames (default {STRIDE})")
    p.add_argument(
        "--horizon",
        type=int,
        default=None,
        help="clip length the models were pretrained on (default: the run's, else 17)",
    )
    p.add_argument("--frames", type=int, default=None, help="frame-index strategy (default: the run's, else all)")
    p.add_argument(
        "--holdout-fraction",
        type=float,
        default=None,
        help="hold out this fraction of the store's episodes (default: the model's run split.json, else 0.1)",
    )
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    labels = a.labels.split(",") if a.labels else default_labels(a.models)
    settings = {
        "jitter": {"brightness": a.brightness, "contrast": a.contrast, "saturation": a.saturation, "hue": a.hue},
        "noise": {"std": a.noise_std},
    }
    t_start = time.perf_counter()
    try:
        if len(labels) != len(a.models):
            raise AnalysisError(f"--labels names {len(labels)} models, {len(a.models)} model directories were given.")
        names = [n.strip() for n in a.perturbations.split(",") if n.strip()]
        unknown = [n for n in names if n not in robustness.PERTURBATIONS]
        if unknown or not names or len(set(names)) != len(names):
            raise AnalysisError(
                f"--perturbations must name distinct perturbations of {', '.join(robustness.PERTURBATIONS)}, "
                f"got {a.perturbations!r}."
            )
        if a.windows < MIN_WINDOWS or a.stride < 1 or a.batch_size < 1:
            raise AnalysisError(f"--windows must be at least {MIN_WINDOWS}, --stride and --batch-size at least 1.")
        perturbations = {n: settings[n] for n in names}
        probe = torch.zeros(1, 1, 1, 3, 1, 1, dtype=torch.uint8)
        for n in names:  # strengths out of range: one line before anything loads
            robustness.perturb(n, probe, perturbations[n], torch.Generator().manual_seed(0))
        entries = [
            open_entry(dr, lab, a.store, a.stride, a.horizon, a.frames, kinds=("jvpm",))
            for dr, lab in zip(a.models, labels)
        ]
        loaded = []
        for e in entries:  # every cheap check (tokenizer loads, enough windows) before any tokenising
            tok_dir, tokenizer = load_tokenizer(e)
            check_geometry(e, tok_dir, tokenizer)
            loaded.append((e, tok_dir, tokenizer, model_windows(e, a.windows, a.seed, a.holdout_fraction)))
        rows, memo, sample, seconds_tok = [], {}, None, 0.0
        for e, tok_dir, tokenizer, win in loaded:
            key = (
                str(Path(e.store.path).resolve()),
                str(Path(tok_dir).resolve()),
                e.horizon,
                e.frames,
                tuple(win.starts.tolist()),
            )
            if key not in memo:  # models on the same store, tokenizer and windows share the perturbed tokens
                t0 = time.perf_counter()
                memo[key] = clip_tokens(e, tokenizer, win.starts, perturbations, a.seed, a.batch_size)
                seconds_tok += time.perf_counter() - t0
            tokens, first = memo[key]
            sample = sample or first
            rows += analyse(e, tokens, win, a.seed, a.batch_size)
    except (AnalysisError, CheckpointError, StoreError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    table = robustness.markdown_table(rows)
    command = "fvla analyze robustness " + shlex.join(argv)
    save_perturbations_png(out / "perturbations.png", sample, perturbations)
    atomic_write_json(
        out / "robustness.json",
        {
            "command": command,
            "perturbations": perturbations,
            "seed": a.seed,
            "rows": rows,
            "paper_table_14": robustness.PAPER_TABLE_14,
            "seconds_tokenize": round(seconds_tok, 3),
            "seconds_total": round(time.perf_counter() - t_start, 3),
            "note": "embedding_mse: mean (M_f clean - M_f perturbed)^2; origin/noise_action_mse: masked MSE of the "
            "clean/perturbed prediction against the demonstration (normalised units, valid chunk steps); action_bias: "
            "noise - origin action MSE (what the paper's Table 14 numbers are); prediction_shift_mse: MSE perturbed vs "
            "clean prediction; embedding_mse_relative: embedding_mse / embedding_spread (the MSE between two windows' "
            "clean M_f). The paper's columns are LAPA-style, Villa-X-style and FutureVLA, not the gating ablations.",
        },
    )
    text = (
        f"# Robustness to visual perturbations (paper Tab. 14)\n\n`{command}`\n\n"
        + "Perturbations: "
        + "; ".join(f"{n} ({', '.join(f'{k} {v:g}' for k, v in s.items())})" for n, s in perturbations.items())
        + f"; seed {a.seed}. Action MSEs in normalised action units; Action Bias = Noise - Origin Action MSE "
        "(± its standard error over windows). The paper's rows compare latent-action baselines with FutureVLA "
        "(strengths unstated), not these ablations.\n\n" + table + "\n"
    )
    atomic_write_text(out / "robustness.md", text)
    print(table)
    print(f"wrote {out / 'robustness.json'}, {out / 'robustness.md'} and {out / 'perturbations.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
