"""Stage `tokenizer`: a video tokenizer for the episode store, and the store's latent cache.

Paper section 3.1 "Visual Tokenization" uses the frozen Wan2.2 3D causal VAE (``preset=wan2.2``,
loaded from ``pretrained_path``). Those weights are 2.8 GB and too slow to train against on a CPU, so
the CPU default (``preset=compact``) fits a VAE of the same geometry (48 channels, 16x spatial, 4x
temporal, causal) but small widths on the store's own frames, and saves it with ``save_pretrained``:
both presets are then loaded by one path, ``build_tokenizer(TokenizerConfig(preset, pretrained_path=DIR))``.

Run (defaults in ``conf/tokenizer.yaml``)::

    fvla tokenizer store=data/store                       # or: python -m fvla_rl.stages.tokenizer
    fvla tokenizer store=data/store steps=600 cache_stride=2
    fvla tokenizer store=data/store preset=wan2.2 pretrained_path=/models/wan22   # no fitting

What it does, top to bottom (:func:`tokenizer_stage`):

1. Open the store read-only; split its episodes into train / held-out (``split_episodes``: every
   ``1/holdout_fraction``-th episode id is held out, at least one).
2. ``compact``: fit the VAE on random windows of the training episodes (:func:`fit_compact`), report
   the reconstruction PSNR of held-out clips before and after, save the VAE, ``fit_report.json``,
   ``metrics.jsonl``, ``loss.png`` and ``recon.png`` (held-out frames, original above reconstruction,
   both views) into ``out`` (default ``<store>/tokenizer/compact``). A rerun with the same fit config
   on the same store reuses the saved VAE (``force=true`` refits); a changed fit config refits.
   ``wan2.2``: load it and report the held-out PSNR and ``recon.png`` into ``out``
   (default ``<store>/tokenizer/wan2.2``).
3. ``build_cache``: tokenize the window starting at every ``cache_stride``-th frame of every episode
   (the last frames included) into ``<store>/latents/latents-<tokenizer fingerprint>-<frame-strategy
   hash>/`` (``build_store_cache``). A cache that already covers those windows is reused; a new
   tokenizer (refit, other weights, other ``recon_frame`` / ``horizon`` / ``frames``) has another
   fingerprint, so it gets a new cache and the caches of the weights it replaced in ``out`` are deleted
   (``prune_replaced_caches``). ``CachedClipSampler`` reads it.
   ``probe``: a linear probe from the fitted tokens to the object positions of the held-out episodes
   (:mod:`fvla_rl.stages.probe`), its table in ``fit_report.json`` and ``probe.png``.

Deviation (CPU cost, measured in docs/stages/tokenizer.md): the compact VAE trains on the first
``fit_frames`` (5) of each clip's frames rather than all 17. The VAE is causal-convolutional in time
and encodes a clip as a first frame plus blocks of 4, which a 5-frame clip already exercises with the
same frame spacing as the strategy's clips; a step costs ~3x less. Held-out PSNR and the cache use the
full clips.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from fvla_rl import keys
from fvla_rl.atomic import atomic_write_json
from fvla_rl.machine import machine_info
from fvla_rl.runs.rundir import git_revision
from fvla_rl.data.clips import ClipSampler, frame_offsets, split_episodes, window_starts
from fvla_rl.data.latents import LatentCache, build_store_cache, prune_replaced_caches
from fvla_rl.data.store import EpisodeStore
from fvla_rl.models.tokenizer import (
    SPATIAL_FACTOR,
    TokenizerConfig,
    VideoTokenizer,
    build_tokenizer,
    check_clip_frames,
    check_encoding,
)
from fvla_rl.models.tokenizer_fit import (
    fit_compact_vae,
    make_eval_clips,
    make_train_clips,
    reconstruct,
    reconstruction_psnr,
)
from fvla_rl.plots import save_loss_png, save_recon_png

REPORT = "fit_report.json"  # written last: the commit point of a fit (its fit_config keys reuse)
EVAL_REPORT = "eval_report.json"  # wan2.2: nothing is fitted, only evaluated


@dataclass
class TokenizerStageConfig:
    store: str = "data/store"
    preset: str = "compact"  # "compact": fit on the store; "wan2.2": load pretrained_path, no fitting
    pretrained_path: str | None = None  # wan2.2 weights (a VAE dir or a pipeline dir with vae/)
    out: str | None = None  # None: <store>/tokenizer/<preset>; conf/tokenizer.yaml puts Hydra's record there too
    horizon: int = 17  # window length (4N+1)
    frames: int | None = None  # frame-index strategy (2, 5, 9, 17; None = all frames of the window)
    recon_frame: str = "first"  # the reconstruction target V_t (Table 13): "first" or "last"
    # Table 12: the latent cache's encoding, clip (the 3D VAE over the window) or per_frame (each frame on its own);
    # not part of the fit: the same weights serve both
    encoding: str = "clip"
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
    holdout_fraction: float = 0.25  # held-out episodes (every 1/fraction-th, split_episodes): PSNR and the probe
    eval_clips: int = 4  # held-out clips (full length) for PSNR and recon.png
    seed: int = 0
    force: bool = False  # refit even if out holds a tokenizer fitted with this config
    # latent cache
    build_cache: bool = True
    # a window every cache_stride frames of each episode, the last frames included: ceil(L / stride) distinct
    # starts per L-frame episode, the only ones a CachedClipSampler draws (4: a quarter of ClipSampler's L
    # starts, for a quarter of the tokenizing time and disk of stride 1)
    cache_stride: int = 4
    cache_batch_size: int = 8
    cache_dtype: str = "float16"
    probe: bool = True  # linear probe tokens -> object positions on held-out episodes (fvla_rl.stages.probe)
    probe_stride: int = 2
    plots: bool = True
    threads: int = 1  # torch intra-op threads (0: torch default); 2 threads on the shared 2-core box ran 10x slower
    progress: bool = True

    def __post_init__(self):
        if self.preset not in ("compact", "wan2.2"):
            raise ValueError(
                f"preset must be 'compact' (fit on the store) or 'wan2.2' (load pretrained_path), got {self.preset!r}."
            )
        if self.recon_frame not in ("first", "last"):
            raise ValueError(f"recon_frame must be 'first' or 'last', got {self.recon_frame!r}.")
        check_encoding(self.encoding)
        n = len(frame_offsets(self.horizon, self.frames))  # validates horizon (4N+1) and frames
        if self.fit_frames is not None:
            check_clip_frames(self.fit_frames)
            if self.fit_frames > n:
                raise ValueError(
                    f"fit_frames={self.fit_frames} exceeds the {n} frames of a clip "
                    f"(horizon={self.horizon}, frames={self.frames})."
                )
        if (
            self.steps < 0
            or self.batch_size < 1
            or self.eval_clips < 1
            or self.cache_stride < 1
            or self.cache_batch_size < 1
        ):
            raise ValueError("steps must be >= 0 and batch_size, eval_clips, cache_stride, cache_batch_size >= 1.")
        if not 0.0 < self.holdout_fraction < 1.0:
            raise ValueError(f"holdout_fraction must be in (0, 1), got {self.holdout_fraction}.")
        if self.cache_dtype not in ("float16", "bfloat16", "float32"):
            raise ValueError(f"cache_dtype must be float16, bfloat16 or float32, got {self.cache_dtype!r}.")

    def fit_key(self) -> dict:
        """The fields that determine the fitted weights (with the store's identity): equal keys -> reuse."""
        names = (
            "preset",
            "horizon",
            "frames",
            "steps",
            "batch_size",
            "fit_frames",
            "lr",
            "lr_schedule",
            "warmup_steps",
            "object_weight",
            "kl_weight",
            "base_dim",
            "decoder_base_dim",
            "num_res_blocks",
            "holdout_fraction",
            "eval_clips",
            "seed",
        )
        return {k: getattr(self, k) for k in names}


@dataclass
class TokenizerStageResult:
    tokenizer: torch.nn.Module  # a VideoTokenizer loaded from `out` (or pretrained_path)
    out: Path
    fitted: bool  # False: a saved fit was reused (or preset wan2.2)
    report: dict
    cache: LatentCache | None = None
    cache_built: bool = False
    train_episodes: list[int] = field(default_factory=list)
    held_out_episodes: list[int] = field(default_factory=list)


def tokenizer_stage(cfg: TokenizerStageConfig) -> TokenizerStageResult:
    """Fit (compact) or load (wan2.2) the tokenizer of ``cfg.store``, evaluate it, build the latent cache."""
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    store = EpisodeStore.open(cfg.store)  # StoreError with what to do when missing or corrupted
    if store.meta.resolution % SPATIAL_FACTOR:
        raise ValueError(
            f"the store at {store.path} has {store.meta.resolution}x{store.meta.resolution} frames; the VAE "
            f"downsamples {SPATIAL_FACTOR}x, so the resolution must be a multiple of {SPATIAL_FACTOR} (e.g. 64)."
        )
    sampler = ClipSampler(
        store, batch_size=1, horizon=cfg.horizon, frames=cfg.frames
    )  # gathers the clips of given starts
    out = Path(cfg.out) if cfg.out else Path(cfg.store) / "tokenizer" / cfg.preset

    # 1. held-out episodes: never trained on, the PSNR is measured on them
    train_eps, held_eps = split_episodes(store, cfg.holdout_fraction)
    if not held_eps:
        print(f"note: {store.path} has one episode: PSNR is measured on it (not held out)")
    eval_clips = make_eval_clips(sampler, window_starts(store, held_eps or train_eps), cfg.eval_clips)

    # 2. the tokenizer: fitted (or reused) compact VAE, or the pretrained wan2.2 one; both load from a save_pretrained
    # dir
    fitted, report = False, {}
    if cfg.preset == "compact":
        fitted, report = fit_compact(cfg, store, sampler, out, train_eps, held_eps, eval_clips)
    tok_dir = out if cfg.preset == "compact" else cfg.pretrained_path
    tokenizer = build_tokenizer(
        TokenizerConfig(
            cfg.preset,
            pretrained_path=None if tok_dir is None else str(tok_dir),
            clip_frames=len(sampler.offsets),
            recon_frame=cfg.recon_frame,
            encoding=cfg.encoding,
        )
    )
    if cfg.preset == "wan2.2":
        report = evaluate_pretrained(cfg, tokenizer, out, held_eps, eval_clips)

    # 3. the latent cache pretraining reads instead of pixels
    cache, cache_built = None, False
    if cfg.build_cache:
        info = {
            "tokenizer_dir": str(Path(tok_dir).resolve()) if tok_dir else None,
            "preset": cfg.preset,
            "horizon": cfg.horizon,
            "frames": cfg.frames,
            **({"encoding": cfg.encoding} if cfg.encoding != "clip" else {}),
        }
        cache, cache_built = build_store_cache(
            store,
            sampler,
            tokenizer,
            stride=cfg.cache_stride,
            batch_size=cfg.cache_batch_size,
            dtype=getattr(torch, cfg.cache_dtype),
            info=info,
            progress=cfg.progress,
        )
        for old in prune_replaced_caches(cache) if cache_built else []:
            print(f"removed the latent cache of the tokenizer this one replaced: {old}")

    result = TokenizerStageResult(tokenizer, out, fitted, report, cache, cache_built, train_eps, held_eps)
    print(format_result(result))
    return result


def fit_compact(
    cfg: TokenizerStageConfig,
    store: EpisodeStore,
    sampler: ClipSampler,
    out: Path,
    train_eps: list[int],
    held_eps: list[int],
    eval_clips: list[torch.Tensor],
) -> tuple[bool, dict]:
    """Fit the compact VAE into ``out`` and write its reports, or reuse the fit there: ``(fitted, report)``."""
    from tqdm.auto import tqdm

    fit_key = dict(
        cfg.fit_key(),
        store=str(store.path.resolve()),
        store_frames=store.num_frames,
        store_episodes=len(store),
        held_out_episodes=held_eps,
    )
    previous = read_fit_report(out)
    if previous is not None and previous.get("fit_config") == fit_key and not cfg.force:
        print(f"reusing the compact tokenizer fitted with this config in {out} (force=true refits)")
        return False, previous
    if previous is not None and not cfg.force:
        changed = {
            k: (previous.get("fit_config", {}).get(k), v)
            for k, v in fit_key.items()
            if previous.get("fit_config", {}).get(k) != v
        }
        print(f"refitting the tokenizer in {out}: its fit config differs (old, new): {changed}")
    out.mkdir(parents=True, exist_ok=True)
    (out / REPORT).unlink(missing_ok=True)  # the old weights are about to be replaced
    gen = torch.Generator().manual_seed(cfg.seed)
    train_rows = window_starts(store, train_eps)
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
        metrics.write(
            json.dumps({"step": step + 1, "train/loss": loss, "time/s": round(time.perf_counter() - t0, 2)}) + "\n"
        )
        bar.update(1)
        bar.set_postfix(loss=f"{ema:.4f}")

    t0 = time.perf_counter()
    try:
        res = fit_compact_vae(
            clips(),
            cfg.steps,
            lr=cfg.lr,
            kl_weight=cfg.kl_weight,
            base_dim=cfg.base_dim,
            decoder_base_dim=cfg.decoder_base_dim,
            num_res_blocks=cfg.num_res_blocks,
            eval_batches=len(eval_clips),
            save_dir=out,
            seed=cfg.seed,
            on_step=on_step,
            lr_schedule=cfg.lr_schedule,
            warmup_steps=cfg.warmup_steps,
            object_weight=cfg.object_weight,
        )
    finally:
        bar.close()
    seconds = time.perf_counter() - t0
    train_psnr = reconstruction_psnr(res.vae, make_eval_clips(sampler, train_rows, cfg.eval_clips))
    metrics.write(
        json.dumps(
            {
                "step": len(res.losses),
                "eval/psnr_held_out_db": res.psnr,
                "eval/psnr_held_out_before_db": res.psnr_before,
                "eval/psnr_train_db": train_psnr,
            }
        )
        + "\n"
    )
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
        "frames_seen": len(res.losses) * cfg.batch_size * (cfg.fit_frames or len(sampler.offsets)) * len(keys.VIEWS),
        "train_episodes": train_eps,
        "held_out_episodes": held_eps,
        "eval_clips": len(eval_clips),
        "clip_frames": len(sampler.offsets),
        "torch_threads": torch.get_num_threads(),
        "git": git_revision(),
        "machine": machine_info(),
        "config": asdict(cfg),
        "fit_config": fit_key,
    }
    if cfg.probe:
        from fvla_rl.stages.probe import probe_section

        report["probe"] = probe_section(
            store,
            VideoTokenizer(res.vae, len(sampler.offsets), cfg.recon_frame, encoding=cfg.encoding),
            train_eps,
            held_eps,
            stride=cfg.probe_stride,
            seed=cfg.seed,
            out=out,
            plots=cfg.plots,
        )
    if cfg.plots:
        save_loss_png(out / "loss.png", res.losses)
        save_recon_png(out / "recon.png", eval_clips, [reconstruct(res.vae, c) for c in eval_clips])
    atomic_write_json(out / REPORT, report)
    return True, report


def evaluate_pretrained(
    cfg: TokenizerStageConfig, tokenizer, out: Path, held_eps: list[int], eval_clips: list[torch.Tensor]
) -> dict:
    """wan2.2: nothing is fitted; write the held-out PSNR (``eval_report.json``) and ``recon.png`` into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    psnr = reconstruction_psnr(tokenizer.vae, eval_clips)
    report = {
        "preset": "wan2.2",
        "pretrained_path": cfg.pretrained_path,
        "psnr_held_out_db": round(psnr, 3),
        "held_out_episodes": held_eps,
        "eval_clips": len(eval_clips),
        "git": git_revision(),
        "machine": machine_info(),
        "config": asdict(cfg),
    }
    if cfg.plots:
        save_recon_png(out / "recon.png", eval_clips, [reconstruct(tokenizer.vae, c) for c in eval_clips])
    atomic_write_json(out / EVAL_REPORT, report)
    return report


def read_fit_report(out: Path) -> dict | None:
    try:
        return json.loads((out / REPORT).read_text()) if (out / "config.json").exists() else None
    except (OSError, json.JSONDecodeError):
        return None


def format_result(r: TokenizerStageResult) -> str:
    rep = r.report
    psnr = f"held-out PSNR {rep.get('psnr_held_out_db', float('nan')):.2f} dB"
    if "psnr_held_out_before_db" in rep:
        psnr += f" (before fit {rep['psnr_held_out_before_db']:.2f} dB, train {rep['psnr_train_db']:.2f} dB)"
    how = (
        f"fitted {rep.get('steps')} steps in {rep.get('seconds')} s"
        if r.fitted
        else "reused"
        if rep.get("preset") == "compact"
        else "pretrained"
    )
    lines = [f"tokenizer {rep.get('preset')} in {r.out}: {how}; {psnr}; fingerprint {r.tokenizer.fingerprint()}"]
    if "r2_held_out" in rep.get("probe", {}):
        from fvla_rl.stages.probe import format_probe_table

        lines.append(format_probe_table(rep["probe"]))
    elif "probe" in rep:
        lines.append(f"probe skipped: {rep['probe']['skipped']}")
    if r.cache is not None:
        meta = r.cache.meta
        size = sum(f.stat().st_size for f in r.cache.path.iterdir() if f.is_file())
        shapes = meta["shapes"]
        lines.append(
            f"latent cache {r.cache.path} ({'built' if r.cache_built else 'reused'}): {meta['windows']} windows "
            f"(cache_stride={meta.get('info', {}).get('stride')}), "
            f"{size / 2**20:.1f} MiB {meta['dtype']}, {keys.CLIP_TOKENS} [N, C] = {shapes.get(keys.CLIP_TOKENS)}, "
            f"{keys.RECON_TARGET} [N_t, C] = {shapes.get(keys.RECON_TARGET)}"
        )
    return "\n".join(lines)


SCHEMA = TokenizerStageConfig  # what conf/tokenizer.yaml is checked against (tests/test_config.py)


def main(argv: list[str] | None = None) -> None:
    from fvla_rl.config import run_stage

    run_stage(
        "tokenizer",
        tokenizer_stage,
        argv,
        interrupted="interrupted: nothing was saved for an unfinished fit or cache; rerun the same command.",
    )


if __name__ == "__main__":
    main()
