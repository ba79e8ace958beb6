"""Stage `tokenizer`: a video tokenizer for the episode store, and the store's latent cache.

Paper section 3.1 "Visual Tokenization" uses the frozen Wan2.2 3D causal VAE (``preset=wan2.2``,
loaded from ``pretrained_path``). Those weights are 2.8 GB and too slow to train against on a CPU, so
the CPU default (``preset=compact``) fits a VAE of the same geometry (48 channels, 16x spatial, 4x
temporal, causal) but small widths on the store's own frames, and saves it with ``save_pretrained``:
both presets are then loaded by one path, ``build_tokenizer(preset, pretrained_path=DIR)``.

Run (defaults in ``conf/tokenizer.yaml``)::

    fvla tokenizer store=data/store                       # or: python -m fvla_rl.stages.tokenizer
    fvla tokenizer store=data/store steps=600 cache_stride=2
    fvla tokenizer store=data/store preset=wan2.2 pretrained_path=/models/wan22   # no fitting

What it does, top to bottom:

1. Open the store read-only; hold out the last ``holdout_fraction`` of the episodes (by episode id, at
   least one) that are long enough for the ``horizon``.
2. ``compact``: fit the VAE on random windows of the training episodes (``fit_compact_vae``), report the
   reconstruction PSNR of held-out clips before and after, save the VAE, ``fit_report.json``,
   ``metrics.jsonl``, ``loss.png`` and ``recon.png`` (held-out frames, original above reconstruction,
   both views) into ``out`` (default ``<store>/tokenizer/compact``). A rerun with the same fit config
   on the same store reuses the saved VAE (``force=true`` refits); a changed fit config refits.
   ``wan2.2``: load it and report the held-out PSNR and ``recon.png`` into ``out``
   (default ``<store>/tokenizer/wan2.2``).
   ``probe``: a linear probe from the fitted tokens to the object positions of the held-out episodes
   (:mod:`fvla_rl.stages.probe`), its table in ``fit_report.json`` and ``probe.png``.
3. ``build_cache``: tokenize every ``cache_stride``-th window of every episode into
   ``<store>/latents/latents-<tokenizer fingerprint>-<frame-strategy hash>/`` (``build_store_cache``).
   A cache that already covers those windows is reused; a new tokenizer (refit, other weights, other
   ``recon_frame`` / ``horizon`` / ``frames``) has another fingerprint, so it gets a new cache and the
   caches of the tokenizer it replaced in ``out`` are deleted. ``CachedClipSampler`` reads it.

Deviation (CPU cost, measured in docs/stages/tokenizer.md): the compact VAE trains on the first
``fit_frames`` (5) of each clip's frames rather than all 17. The VAE is causal-convolutional in time
and encodes a clip as a first frame plus blocks of 4, which a 5-frame clip already exercises with the
same frame spacing as the strategy's clips; a step costs ~3x less. Held-out PSNR and the cache use the
full clips.
"""

from __future__ import annotations

import json
import logging
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterator

import torch

from fvla_rl import keys
from fvla_rl.data.clips import ClipSampler, frame_offsets
from fvla_rl.data.store import EpisodeStore
from fvla_rl.models.tokenizer import SPATIAL_FACTOR, check_clip_frames

log = logging.getLogger(__name__)

REPORT = "fit_report.json"  # written last: the commit point of a fit (its fit_config keys reuse)
EVAL_REPORT = "eval_report.json"  # wan2.2: nothing is fitted, only evaluated
SOURCE = "source.json"  # beside a latent cache's own meta.json: which tokenizer directory built it


@dataclass
class TokenizerStageConfig:
    store: str = "data/store"
    preset: str = "compact"  # "compact": fit on the store; "wan2.2": load pretrained_path, no fitting
    pretrained_path: str | None = None  # wan2.2 weights (a VAE dir or a pipeline dir with vae/)
    out: str | None = None  # None: <store>/tokenizer/<preset>; e.g. ${hydra:runtime.output_dir} for a run dir
    horizon: int = 17  # window length (4N+1)
    frames: int | None = None  # frame-index strategy (2, 5, 9, 17; None = all frames of the window)
    recon_frame: str = "first"  # the reconstruction target V_t (Table 13): "first" or "last"
    # fit (compact only)
    steps: int = 300
    batch_size: int = 4  # clips per step (each has 2 views)
    fit_frames: int | None = 5  # train on the first fit_frames of each clip's frames; None: all (see docstring)
    lr: float = 2e-3
    lr_schedule: str = "constant"  # "constant" or "cosine" (warm-up, then cosine to 5% of lr)
    warmup_steps: int = 0
    object_weight: float = 3.0  # extra loss weight on pixels that differ from the background (cube, goal, arm)
    kl_weight: float = 1e-6
    base_dim: int = 16  # compact widths
    decoder_base_dim: int = 16
    num_res_blocks: int = 1
    holdout_fraction: float = 0.25  # last fraction of the eligible episodes (at least one) held out for PSNR
    eval_clips: int = 4  # held-out clips (full length) for PSNR and recon.png
    seed: int = 0
    force: bool = False  # refit even if out holds a tokenizer fitted with this config
    # latent cache
    build_cache: bool = True
    cache_stride: int = 4  # a window every cache_stride frames of each episode (cost ~ frames / stride)
    cache_batch_size: int = 8
    cache_dtype: str = "float16"
    probe: bool = True  # linear probe tokens -> object positions on held-out episodes (fvla_rl.stages.probe)
    probe_stride: int = 2
    plots: bool = True
    threads: int = 1  # torch intra-op threads (0: torch default); 2 threads on the shared 2-core box ran 10x slower
    progress: bool = True

    def __post_init__(self):
        if self.preset not in ("compact", "wan2.2"):
            raise ValueError(f"preset must be 'compact' (fit on the store) or 'wan2.2' (load pretrained_path), got {self.preset!r}.")
        if self.recon_frame not in ("first", "last"):
            raise ValueError(f"recon_frame must be 'first' or 'last', got {self.recon_frame!r}.")
        n = len(frame_offsets(self.horizon, self.frames))  # validates horizon (4N+1) and frames
        if self.fit_frames is not None:
            check_clip_frames(self.fit_frames)
            if self.fit_frames > n:
                raise ValueError(f"fit_frames={self.fit_frames} exceeds the {n} frames of a clip (horizon={self.horizon}, frames={self.frames}).")
        if self.steps < 0 or self.batch_size < 1 or self.eval_clips < 1 or self.cache_stride < 1 or self.cache_batch_size < 1:
            raise ValueError("steps must be >= 0 and batch_size, eval_clips, cache_stride, cache_batch_size >= 1.")
        if not 0.0 < self.holdout_fraction < 1.0:
            raise ValueError(f"holdout_fraction must be in (0, 1), got {self.holdout_fraction}.")
        if self.cache_dtype not in ("float16", "bfloat16", "float32"):
            raise ValueError(f"cache_dtype must be float16, bfloat16 or float32, got {self.cache_dtype!r}.")

    def fit_key(self) -> dict:
        """The fields that determine the fitted weights (with the store's identity): equal keys -> reuse."""
        names = ("preset", "horizon", "frames", "steps", "batch_size", "fit_frames", "lr", "lr_schedule", "warmup_steps",
                 "object_weight", "kl_weight", "base_dim",
                 "decoder_base_dim", "num_res_blocks", "holdout_fraction", "eval_clips", "seed")
        return {k: getattr(self, k) for k in names}


@dataclass
class TokenizerStageResult:
    tokenizer: torch.nn.Module  # a VideoTokenizer loaded from `out` (or pretrained_path)
    out: Path
    fitted: bool  # False: a saved fit was reused (or preset wan2.2)
    report: dict
    cache: object | None = None  # LatentCache
    cache_built: bool = False
    train_episodes: list[int] = field(default_factory=list)
    held_out_episodes: list[int] = field(default_factory=list)


# ---------------------------------------------------------------------------- make_* helpers


def make_split(store: EpisodeStore, horizon: int, holdout_fraction: float) -> tuple[list[int], list[int]]:
    """(train, held-out) episode indices among the episodes at least ``horizon`` frames long.

    The held-out episodes are the last ``holdout_fraction`` of them (at least one). A store with one
    eligible episode has no held-out episode: it is evaluated on its training episode (and says so).
    """
    eligible = [i for i, e in enumerate(store.meta.episodes) if e.length >= horizon]
    if len(eligible) < 2:
        return eligible, []
    k = min(len(eligible) - 1, max(1, round(holdout_fraction * len(eligible))))
    return eligible[:-k], eligible[-k:]


def window_rows(store: EpisodeStore, episodes: list[int], horizon: int) -> torch.Tensor:
    """Storage rows ``[W]`` of every window start (stride 1) inside the given episodes."""
    recs = [store.meta.episodes[i] for i in episodes]
    rows = [torch.arange(r.start, r.start + r.length - horizon + 1) for r in recs]
    return torch.cat(rows) if rows else torch.zeros(0, dtype=torch.int64)


def make_eval_clips(sampler: ClipSampler, rows: torch.Tensor, n: int) -> list[torch.Tensor]:
    """``n`` full clips ``[1, T, V, 3, R, R]`` at windows evenly spread over ``rows`` (deterministic)."""
    pick = rows[torch.linspace(0, rows.numel() - 1, min(n, rows.numel())).round().long()]
    return [sampler.gather(r.view(1))[keys.CLIP_PIXELS] for r in pick]


def make_train_clips(sampler: ClipSampler, rows: torch.Tensor, batch_size: int, fit_frames: int | None,
                     generator: torch.Generator) -> Iterator[torch.Tensor]:
    """Endless uint8 clip batches ``[B, fit_frames, V, 3, R, R]`` at uniformly drawn windows of ``rows``."""
    while True:
        starts = rows[torch.randint(rows.numel(), (batch_size,), generator=generator)]
        clips = sampler.gather(starts)[keys.CLIP_PIXELS]
        yield clips if fit_frames is None else clips[:, :fit_frames]


def make_out_dir(cfg: TokenizerStageConfig) -> Path:
    return Path(cfg.out) if cfg.out else Path(cfg.store) / "tokenizer" / cfg.preset


def git_revision() -> str | None:
    try:
        root = Path(__file__).resolve().parent
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root, capture_output=True, text=True, timeout=10)
        return rev.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "") if rev.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def read_fit_report(out: Path) -> dict | None:
    try:
        return json.loads((out / REPORT).read_text()) if (out / "config.json").exists() else None
    except (OSError, json.JSONDecodeError):
        return None


# ---------------------------------------------------------------------------- plots (for a person to look at)


def save_recon_png(path: Path, clips: list[torch.Tensor], recons: list[torch.Tensor], max_clips: int = 3) -> None:
    """Rows: original / reconstruction per clip; columns: first, middle, last frame of each view."""
    import cv2
    import numpy as np

    rows = []
    for clip, rec in list(zip(clips, recons))[:max_clips]:
        t = clip.shape[1]
        times = sorted({0, t // 2, t - 1})
        for label, x in (("orig", clip[0]), ("recon", rec[0])):  # [T, V, 3, R, R]
            tiles = [x[i, v].permute(1, 2, 0).numpy() for v in range(x.shape[1]) for i in times]
            row = np.concatenate([np.pad(tile, ((1, 1), (1, 1), (0, 0)), constant_values=255) for tile in tiles], axis=1)
            rows.append((label, row))
    scale = max(1, 128 // clips[0].shape[-1])
    margin = 56
    out = []
    for label, row in rows:
        row = cv2.resize(row, (row.shape[1] * scale, row.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
        pad = np.full((row.shape[0], margin, 3), 255, np.uint8)
        cv2.putText(pad, label, (2, row.shape[0] // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        out.append(np.concatenate([pad, row], axis=1))
    t, r = clips[0].shape[1], clips[0].shape[-1] * scale + 2 * scale
    header = np.full((18, out[0].shape[1], 3), 255, np.uint8)
    times = sorted({0, t // 2, t - 1})
    for j, (view, i) in enumerate((v, i) for v in keys.VIEWS for i in times):
        cv2.putText(header, f"{view.split('_')[0]} t{i + 1}", (margin + j * r + 4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (0, 0, 0), 1, cv2.LINE_AA)
    img = np.concatenate([header] + out, axis=0)
    cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))


def save_loss_png(path: Path, losses: list[float]) -> None:
    if not losses:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(range(1, len(losses) + 1), losses, lw=0.8, alpha=0.5, label="loss")
    k = max(1, len(losses) // 20)
    if k > 1:
        smooth = torch.tensor(losses).unfold(0, k, 1).mean(1).tolist()
        ax.plot(range(k, len(losses) + 1), smooth, lw=1.5, label=f"mean over {k} steps")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("pixel MSE + KL term")
    ax.set_title("compact VAE fit")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ---------------------------------------------------------------------------- the stage


def tokenizer_stage(cfg: TokenizerStageConfig) -> TokenizerStageResult:
    """Fit (compact) or load (wan2.2) the tokenizer of ``cfg.store``, evaluate it, build the latent cache."""
    from tqdm.auto import tqdm

    from fvla_rl.models.latent_cache import LatentCache, build_store_cache, cache_fingerprint, store_window_starts
    from fvla_rl.models.tokenizer import VideoTokenizer, build_tokenizer, fit_compact_vae, reconstruct, reconstruction_psnr

    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    store = EpisodeStore.open(cfg.store)  # StoreError with what to do when missing or corrupted
    if store.meta.resolution % SPATIAL_FACTOR:
        raise ValueError(f"the store at {store.path} has {store.meta.resolution}x{store.meta.resolution} frames; the VAE "
                         f"downsamples {SPATIAL_FACTOR}x, so the resolution must be a multiple of {SPATIAL_FACTOR} (e.g. 64).")
    sampler = ClipSampler(store, batch_size=1, horizon=cfg.horizon, frames=cfg.frames)  # no long-enough episode -> StoreError
    clip_frames = len(sampler.offsets)
    out = make_out_dir(cfg)
    train_eps, held_eps = make_split(store, cfg.horizon, cfg.holdout_fraction)
    if not held_eps:
        print(f"note: only one episode of {store.path} is >= {cfg.horizon} frames: PSNR is measured on it (not held out)")
    eval_clips = make_eval_clips(sampler, window_rows(store, held_eps or train_eps, cfg.horizon), cfg.eval_clips)
    fit_key = dict(cfg.fit_key(), store=str(store.path.resolve()), store_frames=store.num_frames, store_episodes=len(store))

    fitted, report = False, {}
    if cfg.preset == "compact":
        previous = read_fit_report(out)
        if previous is not None and previous.get("fit_config") == fit_key and not cfg.force:
            print(f"reusing the compact tokenizer fitted with this config in {out} (force=true refits)")
            report = previous
        else:
            if previous is not None and not cfg.force:
                changed = {k: (previous.get("fit_config", {}).get(k), v) for k, v in fit_key.items()
                           if previous.get("fit_config", {}).get(k) != v}
                print(f"refitting the tokenizer in {out}: its fit config differs (old, new): {changed}")
            out.mkdir(parents=True, exist_ok=True)
            (out / REPORT).unlink(missing_ok=True)  # the old weights are about to be replaced
            gen = torch.Generator().manual_seed(cfg.seed)
            train_rows = window_rows(store, train_eps, cfg.horizon)
            train_iter = make_train_clips(sampler, train_rows, cfg.batch_size, cfg.fit_frames, gen)

            def clips():  # fit_compact_vae holds out the first eval_batches it is given
                yield from eval_clips
                yield from train_iter

            bar = tqdm(total=cfg.steps, desc="fit compact VAE", unit="step", disable=not cfg.progress, dynamic_ncols=True)
            metrics = (out / "metrics.jsonl").open("w")
            ema = None

            def on_step(step: int, loss: float) -> None:
                nonlocal ema
                ema = loss if ema is None else 0.95 * ema + 0.05 * loss
                metrics.write(json.dumps({"step": step + 1, "train/loss": loss, "time/s": round(time.perf_counter() - t0, 2)}) + "\n")
                bar.update(1)
                bar.set_postfix(loss=f"{ema:.4f}")

            t0 = time.perf_counter()
            try:
                res = fit_compact_vae(clips(), cfg.steps, lr=cfg.lr, kl_weight=cfg.kl_weight, base_dim=cfg.base_dim,
                                      decoder_base_dim=cfg.decoder_base_dim, num_res_blocks=cfg.num_res_blocks,
                                      eval_batches=len(eval_clips), save_dir=out, seed=cfg.seed, on_step=on_step,
                                      lr_schedule=cfg.lr_schedule, warmup_steps=cfg.warmup_steps,
                                      object_weight=cfg.object_weight)
            finally:
                bar.close()
            seconds = time.perf_counter() - t0
            train_psnr = reconstruction_psnr(res.vae, make_eval_clips(sampler, train_rows, cfg.eval_clips))
            metrics.write(json.dumps({"step": len(res.losses), "eval/psnr_held_out_db": res.psnr,
                                      "eval/psnr_held_out_before_db": res.psnr_before, "eval/psnr_train_db": train_psnr}) + "\n")
            metrics.close()
            report = {
                "preset": "compact",
                "psnr_held_out_db": round(res.psnr, 3),
                "psnr_held_out_before_db": round(res.psnr_before, 3),
                "psnr_train_db": round(train_psnr, 3),
                "psnr_note": "mean over clips of 10*log10(1/MSE) on [0, 1] pixels, full clips, both views",
                "steps": len(res.losses),
                "final_loss": res.losses[-1] if res.losses else None,
                "seconds": round(seconds, 1),
                "store": str(store.path),
                "store_frames": store.num_frames,
                "frames_seen": len(res.losses) * cfg.batch_size * (cfg.fit_frames or clip_frames) * len(keys.VIEWS),
                "train_episodes": train_eps,
                "held_out_episodes": held_eps,
                "eval_clips": len(eval_clips),
                "clip_frames": clip_frames,
                "torch_threads": torch.get_num_threads(),
                "git": git_revision(),
                "config": asdict(cfg),
                "fit_config": fit_key,
            }
            if cfg.probe:
                from fvla_rl.stages.probe import probe_section

                report["probe"] = probe_section(store, VideoTokenizer(res.vae, clip_frames, cfg.recon_frame), train_eps,
                                                held_eps, stride=cfg.probe_stride, seed=cfg.seed, out=out, plots=cfg.plots)
            if cfg.plots:
                save_loss_png(out / "loss.png", res.losses)
                save_recon_png(out / "recon.png", eval_clips, [reconstruct(res.vae, c) for c in eval_clips])
            (out / REPORT).write_text(json.dumps(report, indent=1))
            fitted = True

    # One loading path for both presets: a directory written by save_pretrained.
    tok_dir = out if cfg.preset == "compact" else cfg.pretrained_path
    tokenizer = build_tokenizer(cfg.preset, pretrained_path=None if tok_dir is None else str(tok_dir),
                                clip_frames=clip_frames, recon_frame=cfg.recon_frame)
    if cfg.preset == "wan2.2":
        out.mkdir(parents=True, exist_ok=True)
        psnr = reconstruction_psnr(tokenizer.vae, eval_clips)
        report = {"preset": "wan2.2", "pretrained_path": cfg.pretrained_path, "psnr_held_out_db": round(psnr, 3),
                  "held_out_episodes": held_eps, "eval_clips": len(eval_clips), "git": git_revision(), "config": asdict(cfg)}
        if cfg.plots:
            save_recon_png(out / "recon.png", eval_clips, [reconstruct(tokenizer.vae, c) for c in eval_clips])
        (out / EVAL_REPORT).write_text(json.dumps(report, indent=1))

    cache, cache_built = None, False
    if cfg.build_cache:
        dtype = getattr(torch, cfg.cache_dtype)
        # the weights alone (fixed options): a cache of these weights with other options is not stale
        weights_fp = VideoTokenizer(tokenizer.vae, clip_frames=1, recon_frame="first", num_views=2).fingerprint()
        rows = store_window_starts(store, cfg.horizon, cfg.cache_stride)
        cache = LatentCache(store.path / "latents", cache_fingerprint(tokenizer, sampler.offsets), dtype)
        if cache.exists and (not all(int(r) in cache for r in rows.tolist()) or cache.dtype != _cache_dtype(cache)):
            print(f"rebuilding {cache.path}: it lacks windows of stride {cfg.cache_stride} (or the store grew, or the dtype changed)")
            shutil.rmtree(cache.path)
            cache = LatentCache(cache.root, cache.fingerprint, dtype)
        cache_built = not cache.exists
        if cache_built:
            bar = tqdm(total=rows.numel(), desc="latent cache", unit="clip", disable=not cfg.progress, dynamic_ncols=True)
            try:
                cache = build_store_cache(store, sampler, tokenizer, stride=cfg.cache_stride, batch_size=cfg.cache_batch_size,
                                          dtype=dtype, on_batch=bar.update)
            finally:
                bar.close()
            source = {"tokenizer_dir": str(Path(tok_dir).resolve()) if tok_dir else None, "preset": cfg.preset,
                      "weights_fingerprint": weights_fp, "stride": cfg.cache_stride, "horizon": cfg.horizon, "frames": cfg.frames}
            (cache.path / SOURCE).write_text(json.dumps(source, indent=1))
            for old in prune_replaced_caches(cache, source):
                print(f"removed the latent cache of the tokenizer this one replaced: {old}")
        else:
            print(f"reusing the latent cache {cache.path}")

    result = TokenizerStageResult(tokenizer, out, fitted, report, cache, cache_built, train_eps, held_eps)
    print(format_result(result))
    return result


def _cache_dtype(cache) -> torch.dtype:
    return getattr(torch, json.loads((cache.path / "meta.json").read_text())["dtype"])


def prune_replaced_caches(cache, source: dict) -> list[Path]:
    """Delete caches under ``cache.root`` built from the same tokenizer directory by other weights.

    Those weights were overwritten (a refit), so nothing can use their caches again. Caches of other
    tokenizers (another directory) and of these weights with other options (frame strategy, target
    frame) stay: they are still valid.
    """
    removed = []
    for p in sorted(cache.root.glob("latents-*")):
        try:
            other = json.loads((p / SOURCE).read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if p != cache.path and other.get("tokenizer_dir") == source["tokenizer_dir"] and \
                other.get("weights_fingerprint") != source["weights_fingerprint"]:
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
    return removed


def format_result(r: TokenizerStageResult) -> str:
    rep = r.report
    psnr = f"held-out PSNR {rep.get('psnr_held_out_db', float('nan')):.2f} dB"
    if "psnr_held_out_before_db" in rep:
        psnr += f" (before fit {rep['psnr_held_out_before_db']:.2f} dB, train {rep['psnr_train_db']:.2f} dB)"
    how = (f"fitted {rep.get('steps')} steps in {rep.get('seconds')} s" if r.fitted
           else "reused" if rep.get("preset") == "compact" else "pretrained")
    lines = [f"tokenizer {rep.get('preset')} in {r.out}: {how}; {psnr}; fingerprint {r.tokenizer.fingerprint()}"]
    if "r2_held_out" in rep.get("probe", {}):
        from fvla_rl.stages.probe import format_probe_table

        lines.append(format_probe_table(rep["probe"]))
    elif "probe" in rep:
        lines.append(f"probe skipped: {rep['probe']['skipped']}")
    if r.cache is not None:
        meta = json.loads((r.cache.path / "meta.json").read_text())
        size = sum(f.stat().st_size for f in r.cache.path.iterdir() if f.is_file())
        shapes = meta["shapes"]
        lines.append(f"latent cache {r.cache.path} ({'built' if r.cache_built else 'reused'}): {meta['windows']} windows, "
                     f"{size / 2**20:.1f} MiB {meta['dtype']}, {keys.CLIP_TOKENS} [N, C] = {shapes.get(keys.CLIP_TOKENS)}, "
                     f"{keys.RECON_TARGET} [N_t, C] = {shapes.get(keys.RECON_TARGET)}")
    return "\n".join(lines)


def _hydra_main():
    import hydra
    from omegaconf import OmegaConf

    from fvla_rl.config import CONF_DIR, register_configs
    from fvla_rl.data.store import StoreError

    register_configs()

    @hydra.main(config_path=str(CONF_DIR), config_name="tokenizer", version_base="1.3")
    def main(dcfg) -> None:
        try:
            tokenizer_stage(TokenizerStageConfig(**OmegaConf.to_container(dcfg, resolve=True)))
        except KeyboardInterrupt:
            print("\ninterrupted: nothing was saved for an unfinished fit or cache; rerun the same command.", file=sys.stderr)
            sys.exit(130)
        except (StoreError, FileNotFoundError, ValueError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            sys.exit(2)

    main()


if __name__ == "__main__":
    _hydra_main()
