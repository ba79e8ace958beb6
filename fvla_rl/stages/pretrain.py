"""Stage `pretrain`: Joint Visuomotor Pretraining (paper section 3.1, eq. 6; appendix "Training Protocol").

    L_1 = recon_weight * L_I + L_A        (recon_weight is the paper's lambda)

clip windows of the training episodes -> (latent cache | tokenizer in the loop) -> gated encoder ->
reconstruction decoder (L_I) and action head on M_f (L_A, actions normalised with the store's statistics).

Run (defaults in ``conf/pretrain.yaml``; needs the store's tokenizer and latent cache from ``fvla tokenizer``)::

    fvla pretrain store=data/store                          # or: python -m fvla_rl.stages.pretrain
    fvla pretrain store=data/store steps=2000 recon_weight=0.5 head=oft name=oft_l05

What it writes (``runs/pretrain/<name>/``, see :mod:`fvla_rl.runs`): the resolved config, git revision,
``normalizer.json``, ``metrics.jsonl`` (train/loss_*, train/recon_mse, train/lr, train/grad_norm, train/gate_i,
val/loss_*, time/samples_per_s), plots, checkpoints every ``checkpoint_every`` steps, and ``model/`` (the
JVPM model directory that ``align`` loads as its teacher, with the normaliser statistics). Rerunning the
same command resumes from the last checkpoint and repeats the uninterrupted run's losses exactly; raising
``steps`` continues a finished run. A NaN/inf loss stops the run and keeps the last good checkpoint.

Choices of ours (the paper gives batch 256, lr 1e-5, 5,000 warm-up steps at its scale): AdamW with weight
decay 0.01, cosine decay after warm-up, gradient clipping at 1.0; the cpu preset uses a larger lr and
shorter warm-up so that a few hundred steps on a laptop learn something.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from fvla_rl.runs.train import TrainLoopConfig


@dataclass
class PretrainConfig(TrainLoopConfig):
    """The shared training fields (:class:`fvla_rl.runs.train.TrainLoopConfig`) plus the pretrain model's."""

    model: str = "cpu"  # model preset: cpu | paper
    head: str = "flow"  # flow | oft
    ablation: str = "full"  # Table 5: full | split_no_gate | motor_only
    recon_weight: float = 1.0  # lambda
    tokens: str = "cache"  # "cache": the store's latent cache; "pixels": encode every batch (VAE in the loop)
    tokenizer_dir: str | None = None  # None: <store>/tokenizer/compact (what `fvla tokenizer` writes)
    horizon: int = 17
    frames: int | None = None
    recon_frame: str = "first"

    def __post_init__(self):
        super().__post_init__()
        if self.tokens not in ("cache", "pixels"):
            raise ValueError(f"tokens must be 'cache' (the latent cache of `fvla tokenizer`) or 'pixels', got {self.tokens!r}")


@dataclass
class PretrainResult:
    run_dir: Path
    model_dir: Path
    step: int
    final: dict


def pretrain(cfg: PretrainConfig) -> PretrainResult:
    from dataclasses import replace

    from tqdm.auto import tqdm

    from fvla_rl.data.clips import frame_offsets, split_episodes
    from fvla_rl.data.latents import make_clip_source
    from fvla_rl.data.stats import store_statistics
    from fvla_rl.data.store import EpisodeStore
    from fvla_rl.models import graphs, presets
    from fvla_rl.models.gating import TokenLayout
    from fvla_rl.models.normalizer import Normalizer
    from fvla_rl.models.tokenizer import TokenizerConfig, build_tokenizer
    from fvla_rl.objectives import PretrainLoss
    from fvla_rl.schedules import make_lr_scheduler
    from fvla_rl.runs import RunDir, save_checkpoint
    from fvla_rl.runs.logging import RunLogger
    from fvla_rl.runs.plots import plot_metrics
    from fvla_rl.runs.train import autocast, optimizer_step, resume, setup_device, step_metrics, validation_losses

    # --- 1. data: the store, its split, its tokenizer, batches of training / held-out windows
    device = setup_device(cfg)
    store = EpisodeStore.open(cfg.store)
    train_eps, held_eps = split_episodes(store, cfg.holdout_fraction)
    tok_dir = cfg.tokenizer_dir or str(Path(store.path) / "tokenizer" / "compact")
    preset = presets.get_preset(cfg.model, head=cfg.head)
    clip_frames = len(frame_offsets(cfg.horizon, cfg.frames))
    tokenizer = build_tokenizer(TokenizerConfig(preset=preset.tokenizer.preset, pretrained_path=tok_dir,
                                                clip_frames=clip_frames, recon_frame=cfg.recon_frame))
    gen = torch.Generator().manual_seed(cfg.seed)
    train = make_clip_source(store, tokenizer, train_eps, cfg.batch_size, cfg.horizon, cfg.frames, cfg.tokens, gen)
    held = make_clip_source(store, tokenizer, held_eps or train_eps, cfg.batch_size, cfg.horizon, cfg.frames, cfg.tokens,
                            torch.Generator().manual_seed(cfg.seed + 1))
    val_batches = [held.sample() for _ in range(cfg.val_batches)]  # fixed held-out batches: comparable val curves
    normalizer = Normalizer.from_stats(**store_statistics(store, cfg.norm_mode))

    # --- 2. model, loss, optimizer, run directory (resumed if it exists)
    preset = replace(preset, jvpm=replace(preset.jvpm, encoder=replace(preset.jvpm.encoder, ablation=cfg.ablation)))
    layout = TokenLayout.from_clip(clip_frames, store.meta.resolution, tokenizer.num_views)  # the store's geometry
    model = presets.build_jvpm(preset, layout=layout).to(device)
    rep = graphs.make_pretrain_representation(model.encoder, model.decoder, tokenizer.to(device) if cfg.tokens == "pixels" else None)
    loss_fn = PretrainLoss(rep, model.head, cfg.recon_weight, normalizer)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = make_lr_scheduler(opt, cfg.warmup_steps, cfg.steps, cfg.min_lr_ratio)
    run = RunDir(Path(cfg.run_root) / "pretrain" / cfg.name, asdict(cfg))
    run.write_json("normalizer.json", normalizer.to_dict())
    run.write_json("split.json", {"train_episodes": train_eps, "held_out_episodes": held_eps})
    start = resume(run, {"model": model}, opt, sched, {"sampler": gen})
    logger = RunLogger(run, "pretrain", cfg.experiment, cfg.logger, cfg.wandb_mode)

    # --- 3. the loop
    last_ckpt, final = (start or None), {}
    bar = tqdm(total=cfg.steps, initial=start, desc=f"pretrain {cfg.name}", unit="step", disable=not cfg.progress, dynamic_ncols=True)
    t0, seen = time.perf_counter(), 0
    model.train()
    try:
        for step in range(start + 1, cfg.steps + 1):
            batch = train.sample().to(device)
            with autocast(device):
                out = loss_fn(batch)
            total, grad_norm = optimizer_step(out, opt, sched, model.parameters(), cfg.grad_clip, step, last_ckpt)
            seen += batch.batch_size[0]
            if step % cfg.log_every == 0 or step == cfg.steps:
                metrics = step_metrics(out, total, opt, grad_norm, seen, t0)
                if model.encoder.has_gate:
                    metrics.update({f"train/gate_{i}": float(g) for i, g in enumerate(model.encoder.gates())})
                if step % cfg.val_every == 0 or step == cfg.steps:
                    with autocast(device):
                        metrics.update(validation_losses(loss_fn, model, val_batches, lambda b: b.to(device)))
                logger.log(metrics, step)
                final = metrics
                bar.set_postfix(loss=f"{float(total):.4f}")
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                save_checkpoint(run.checkpoints, step, {"model": model}, opt, sched, {"sampler": gen})
                last_ckpt = step
            bar.update(1)
    finally:
        bar.close()
        logger.close()
        plot_metrics(run.read_metrics(), run.path / "plots")
    model_dir = model.save_pretrained(run.path / "model", extra={"normalizer": normalizer.to_dict(), "step": cfg.steps,
                                                                  "store": str(store.path), "recon_frame": cfg.recon_frame,
                                                                  "tokenizer_dir": tok_dir})
    run.close()
    print(f"pretrain {run.path}: {cfg.steps} steps; " + ", ".join(f"{k} {v:.4f}" for k, v in final.items() if "loss" in k))
    return PretrainResult(run.path, model_dir, cfg.steps, final)


SCHEMA = PretrainConfig  # what conf/pretrain.yaml is checked against (tests/test_config.py)


def main(argv: list[str] | None = None) -> None:
    from fvla_rl.config import run_stage

    run_stage("pretrain", SCHEMA, pretrain, argv)


if __name__ == "__main__":
    main()
