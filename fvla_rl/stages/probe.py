"""`fvla probe STORE`: do the tokens carry the task? A linear probe from a frame's tokens to object positions.

For every ``stride``-th frame of the store's episodes (a window's first frame), the features are

* ``tokens``: the tokenizer's first latent frame of the window, both views (``recon_target`` with
  ``recon_frame=first``: the VAE is causal, so it is the encoding of that frame alone), flattened;
* ``pixels``: both views area-downsampled to ``pixel_side``² (16²: as many numbers as the tokens at 64²), a baseline;
* ``random_vae``: the first latent frame of a randomly initialised VAE of the same architecture, a floor;

and the targets are the xyz positions of the privileged state's fields (``cube_pos``, ``goal_pos``,
``tcp_pos``: :mod:`fvla_rl.envs.privileged`), read from the store. A ridge regression
(:mod:`fvla_rl.models.probe`) is fitted on the training episodes and scored by R² on the held-out
episodes, per target (split by episode id: the tokenizer fit's own split when its ``fit_report.json``
names one, so held-out frames are unseen by the VAE and the probe alike).

Run::

    fvla probe data/store                          # tokenizer of <store>/tokenizer/compact
    fvla probe data/store --tokenizer DIR --out DIR --stride 1

It prints the table and writes ``probe.json`` and ``probe.png`` (predicted vs true) into ``--out``
(default: the tokenizer directory). The tokenizer stage runs the same probe after a fit and puts
the table into its ``fit_report.json``. A store without privileged state (imported LeRobot data)
gets a clear error here and a "skipped" entry in the stage's report.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

from fvla_rl import keys
from fvla_rl.atomic import atomic_write_json
from fvla_rl.data.store import EpisodeStore, StoreError
from fvla_rl.envs.privileged import position_slices
from fvla_rl.models.probe import ridge_probe

FEATURES = ("tokens", "pixels", "random_vae")
FEATURE_NOTES = {
    "tokens": "fitted tokenizer, first latent frame",
    "pixels": "downsampled pixels (baseline)",
    "random_vae": "random-init VAE, first latent frame (floor)",
}


def probe_rows(store: EpisodeStore, episodes: list[int], stride: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Storage rows ``[W]`` of every ``stride``-th frame of the given episodes (indices), and their episode ids."""
    rows, ids = [], []
    for i in episodes:
        rec = store.meta.episodes[i]
        r = torch.arange(rec.start, rec.start + rec.length, stride)
        rows.append(r)
        ids.append(torch.full_like(r, rec.id))
    if not rows:
        return torch.zeros(0, dtype=torch.int64), torch.zeros(0, dtype=torch.int64)
    return torch.cat(rows), torch.cat(ids)


def probe_targets(store: EpisodeStore, rows: torch.Tensor) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """Target -> (mask ``[W]`` of the rows whose task has it, positions ``[W_t, 3]``), from the privileged state."""
    layouts = store.privileged_layout()  # StoreError when the store has none
    state = store.privileged_state(rows)
    task_ids = store.column(keys.TASK_ID)[rows]
    out: dict[str, list] = {}
    for tid, task in enumerate(store.meta.tasks):
        sel = task_ids == tid
        if not sel.any() or task not in layouts:
            continue
        for name, sl in position_slices(layouts[task]).items():
            mask, vals = out.setdefault(name, [torch.zeros(len(rows), dtype=torch.bool), torch.zeros(len(rows), 3)])
            mask |= sel
            vals[sel] = state[sel, sl]
    return {name: (mask, vals[mask]) for name, (mask, vals) in out.items()}


def _frames(store: EpisodeStore, rows: torch.Tensor) -> torch.Tensor:
    return torch.index_select(store.column(keys.PIXELS), 0, rows)


@torch.no_grad()
def token_features(tokenizer, pixels: torch.Tensor, batch_size: int = 64) -> torch.Tensor:
    """First-latent-frame tokens of frames ``[W, V, 3, R, R]`` uint8, flattened: ``[W, V*(R/16)^2*C]``."""
    out = []
    for chunk in pixels.split(batch_size):
        b, v = chunk.shape[:2]
        video = tokenizer.to_unit_range(chunk.reshape(b * v, *chunk.shape[2:]))[:, :, None]  # [B*V, 3, 1, R, R]
        out.append(tokenizer.flatten(tokenizer.encode(video), b).reshape(b, -1))
    return torch.cat(out)


def pixel_features(pixels: torch.Tensor, side: int = 16) -> torch.Tensor:
    """Frames ``[W, V, 3, R, R]`` uint8 area-downsampled to ``side``², in [0, 1], flattened: ``[W, V*3*side^2]``."""
    w, v = pixels.shape[:2]
    small = F.interpolate(pixels.reshape(w * v, *pixels.shape[2:]).float() / 255, size=(side, side), mode="area")
    return small.reshape(w, -1)


def random_like(tokenizer, seed: int = 0):
    """A tokenizer of the same architecture and options with freshly initialised weights."""
    from fvla_rl.models.tokenizer import VideoTokenizer

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        vae = type(tokenizer.vae).from_config(tokenizer.vae.config)
    return VideoTokenizer(vae, tokenizer.clip_frames, tokenizer.recon_frame, tokenizer.num_views, tokenizer.encoding)


def run_probe(
    store: EpisodeStore,
    tokenizer,
    train_episodes: list[int],
    held_episodes: list[int],
    *,
    stride: int = 2,
    pixel_side: int = 16,
    seed: int = 0,
    out: Path | None = None,
    plots: bool = True,
) -> dict:
    """The probe table (feature -> target -> held-out R²) with its settings; ``probe.png`` into ``out``.

    ``train_episodes`` / ``held_episodes`` are episode indices. Raises :class:`StoreError` if the store
    has no privileged state, ValueError if a split is empty.
    """
    store.privileged_layout()
    if not train_episodes or not held_episodes:
        raise ValueError(
            f"the probe needs training and held-out episodes, got {len(train_episodes)} and "
            f"{len(held_episodes)}: collect more episodes (at least 2)."
        )
    t0 = time.perf_counter()
    rows_tr, groups = probe_rows(store, train_episodes, stride)
    rows_te, _ = probe_rows(store, held_episodes, stride)
    tg_tr, tg_te = probe_targets(store, rows_tr), probe_targets(store, rows_te)
    names = [n for n in tg_tr if n in tg_te]
    frames_tr, frames_te = _frames(store, rows_tr), _frames(store, rows_te)
    extract = {
        "tokens": lambda p: token_features(tokenizer, p),
        "pixels": lambda p: pixel_features(p, pixel_side),
        "random_vae": lambda p, rnd=random_like(tokenizer, seed): token_features(rnd, p),
    }
    table, alphas, preds, dims = {}, {}, {}, {}
    for feat in FEATURES:
        x_tr, x_te = extract[feat](frames_tr), extract[feat](frames_te)
        dims[feat] = int(x_tr.shape[1])
        table[feat], alphas[feat] = {}, {}
        for name in names:
            (m_tr, y_tr), (m_te, y_te) = tg_tr[name], tg_te[name]
            res = ridge_probe(x_tr[m_tr], y_tr, x_te[m_te], y_te, {name: slice(0, 3)}, groups[m_tr])
            table[feat][name] = round(res.r2[name], 4)
            alphas[feat][name] = res.alpha
            preds[(feat, name)] = (res.y_true, res.y_pred)
    report = {
        "r2_held_out": table,
        "alpha": alphas,
        "feature_dims": dims,
        "features": {f: FEATURE_NOTES[f] for f in FEATURES},
        "targets": names,
        "train_frames": len(rows_tr),
        "held_out_frames": len(rows_te),
        "train_episodes": [store.meta.episodes[i].id for i in train_episodes],
        "held_out_episodes": [store.meta.episodes[i].id for i in held_episodes],
        "stride": stride,
        "pixel_side": pixel_side,
        "seconds": round(time.perf_counter() - t0, 1),
        "note": "ridge regression (alpha by episode-grouped 4-fold CV) from a window's first frame features to "
        "the xyz positions of that frame; variance-weighted R^2 on held-out episodes",
    }
    if plots and out is not None:
        save_probe_png(Path(out) / "probe.png", preds, table)
    return report


def probe_section(store: EpisodeStore, tokenizer, train_episodes: list[int], held_episodes: list[int], **kw) -> dict:
    """:func:`run_probe` for the tokenizer stage's report: ``{"skipped": why}`` when the store cannot be probed."""
    try:
        return run_probe(store, tokenizer, train_episodes, held_episodes, **kw)
    except (StoreError, ValueError) as exc:
        return {"skipped": str(exc)}


def format_probe_table(report: dict) -> str:
    """The R² table, one row per feature set, one column per target."""
    table = report["r2_held_out"]
    names = report["targets"]
    lines = [
        f"probe R² on held-out episodes ({report['held_out_frames']} frames of {len(report['held_out_episodes'])} "
        f"episodes; fitted on {report['train_frames']} frames)",
        f"{'features':<12}{'dim':>6}" + "".join(f"{n:>11}" for n in names),
    ]
    for feat, row in table.items():
        lines.append(f"{feat:<12}{report['feature_dims'][feat]:>6}" + "".join(f"{row[n]:>11.3f}" for n in names))
    return "\n".join(lines)


def save_probe_png(path: Path, preds: dict, table: dict) -> None:
    """Predicted vs true positions on held-out frames: rows = feature sets, columns = targets, colour = axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    feats = list(dict.fromkeys(f for f, _ in preds))
    names = list(dict.fromkeys(n for _, n in preds))
    fig, axes = plt.subplots(len(feats), len(names), figsize=(3 * len(names), 3 * len(feats)), squeeze=False)
    for i, feat in enumerate(feats):
        for j, name in enumerate(names):
            ax = axes[i][j]
            y, p = preds[(feat, name)]
            for k, (axis, colour) in enumerate(zip("xyz", ("tab:red", "tab:green", "tab:blue"))):
                ax.scatter(y[:, k], p[:, k], s=4, alpha=0.5, color=colour, label=axis)
            lo, hi = float(y.min()), float(y.max())
            ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
            ax.set_title(f"{feat}: {name}  R²={table[feat][name]:.2f}", fontsize=9)
            ax.set_xlabel("true (m)", fontsize=8)
            ax.set_ylabel("predicted (m)", fontsize=8)
            if i == 0 and j == 0:
                ax.legend(fontsize=7)
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=80)
    plt.close(fig)
    os.replace(tmp, path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="fvla probe", description=__doc__.split("\n")[0])
    p.add_argument("store")
    p.add_argument("--tokenizer", default=None, help="tokenizer directory (default <store>/tokenizer/compact)")
    p.add_argument("--preset", default="compact", choices=("compact", "wan2.2"))
    p.add_argument("--out", default=None, help="where probe.json and probe.png go (default: the tokenizer directory)")
    p.add_argument("--stride", type=int, default=2, help="probe every stride-th frame of each episode (default 2)")
    p.add_argument(
        "--holdout-fraction",
        type=float,
        default=None,
        help="hold out this fraction of the store's episodes (split_episodes; default: the split named by the "
        "tokenizer's fit_report.json, else 0.25)",
    )
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    from fvla_rl.data.clips import split_episodes
    from fvla_rl.models.tokenizer import TokenizerConfig, build_tokenizer

    if a.threads > 0:
        torch.set_num_threads(a.threads)
    try:
        store = EpisodeStore.open(a.store)
        store.privileged_layout()
        tok_dir = Path(a.tokenizer) if a.tokenizer else store.path / "tokenizer" / a.preset
        tokenizer = build_tokenizer(TokenizerConfig(a.preset, pretrained_path=str(tok_dir)))
        fit = tok_dir / "fit_report.json"
        split = json.loads(fit.read_text()) if fit.exists() else {}
        if a.holdout_fraction is None and split.get("train_episodes") and split.get("held_out_episodes"):
            train, held = split["train_episodes"], split["held_out_episodes"]
        else:
            train, held = split_episodes(store, a.holdout_fraction or 0.25)
        out = Path(a.out) if a.out else tok_dir
        out.mkdir(parents=True, exist_ok=True)
        report = run_probe(store, tokenizer, train, held, stride=a.stride, out=out)
    except (StoreError, FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    atomic_write_json(out / "probe.json", report)
    print(format_probe_table(report))
    print(f"wrote {out / 'probe.json'} and {out / 'probe.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
