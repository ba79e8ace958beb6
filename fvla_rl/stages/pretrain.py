"""Stage `pretrain`: Joint Visuomotor Pretraining (paper section 3.1, eq. 6; appendix "Training Protocol").

    L_1 = recon_weight * L_I + L_A        (recon_weight is the paper's lambda)

clip windows of the training episodes -> (latent cache | tokenizer in the loop) -> gated encoder ->
reconstruction decoder (L_I) and action head on M_f (L_A, actions normalised with the store's statistics).
With ``stores=[...]`` the windows come from several stores by weight, each sample normalised with its own
store's statistics (:mod:`fvla_rl.data.mixture`; one tokenizer, each store's latent cache of it).

Run (defaults in ``conf/pretrain.yaml``; needs the store's tokenizer and latent cache from ``fvla tokenizer``)::

    fvla pretrain store=data/store                          # or: python -m fvla_rl.stages.pretrain
    fvla pretrain store=data/store steps=2000 recon_weight=0.5 head=oft name=oft_l05
    fvla pretrain 'stores=[{path: data/store, weight: 0.7}, {path: data/libero, weight: 0.3}]' name=mix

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

from dataclasses import dataclass, field
from pathlib import Path

import torch

from fvla_rl.models.presets import ModelSizes, model_sizes
from fvla_rl.models.tokenizer import check_encoding
from fvla_rl.runs.train import TrainLoopConfig, TrainResult


@dataclass
class PretrainConfig(TrainLoopConfig):
    """The shared training fields (:class:`fvla_rl.runs.train.TrainLoopConfig`) plus the pretrain model's."""

    # the model's sizes: model=cpu|paper (config group `model`) picks the preset, model.width=... model.heads=...
    # replace its values (fvla_rl.models.presets.ModelSizes)
    model: ModelSizes = field(default_factory=ModelSizes)
    head: str = "flow"  # flow | oft (config group `head`)
    ablation: str = "full"  # Table 5 (config group `ablation=a|b|c|d`): full | split_no_gate | motor_only
    recon_weight: float = 1.0  # lambda
    tokens: str = "cache"  # "cache": the store's latent cache; "pixels": encode every batch (VAE in the loop)
    # None: <store>/tokenizer/compact (what `fvla tokenizer` writes; the first store's)
    tokenizer_dir: str | None = None
    horizon: int = 17
    frames: int | None = None
    recon_frame: str = "first"  # first | last (config group `recon_frame`)
    encoding: str = "clip"  # Table 12: clip (the 3D VAE over the window) | per_frame (each frame on its own)

    def __post_init__(self):
        from fvla_rl.models.gating import GatedEncoderConfig

        super().__post_init__()
        self.model = model_sizes(self.model)  # a preset name or the composed node: checked and filled in
        GatedEncoderConfig(ablation=self.ablation)  # variant (a) and unknown names: the clear error, now
        if self.recon_frame not in ("first", "last"):
            raise ValueError(f"recon_frame must be 'first' or 'last', got {self.recon_frame!r}")
        check_encoding(self.encoding)
        if self.tokens not in ("cache", "pixels"):
            raise ValueError(
                f"tokens must be 'cache' (the latent cache of `fvla tokenizer`) or 'pixels', got {self.tokens!r}"
            )


def pretrain(cfg: PretrainConfig) -> TrainResult:
    from dataclasses import replace

    from fvla_rl.runs import ray_train

    if cfg.ray_workers and not ray_train.in_ray_train():  # the same function on Ray Train workers
        run_dir, final = ray_train.run_on_ray_train("pretrain", pretrain, cfg)
        return TrainResult(run_dir, final)

    from fvla_rl.data.clips import frame_offsets
    from fvla_rl.models import graphs, presets
    from fvla_rl.models.gating import TokenLayout
    from fvla_rl.models.normalizer import normalizer_extra
    from fvla_rl.models.sharding import FSDP_UNITS
    from fvla_rl.models.tokenizer import TokenizerConfig, build_tokenizer
    from fvla_rl.objectives import PretrainLoss
    from fvla_rl.schedules import make_lr_scheduler
    from fvla_rl.runs import distributed
    from fvla_rl.runs.train import TrainData, TrainLoop, fit, make_normalizer, open_run, uses_bf16

    # --- 1. data: the store(s), each one's split, the tokenizer, batches of training / held-out windows
    # (under torchrun every rank runs this with its own windows: fvla_rl.runs.distributed)
    data = TrainData.open(cfg)
    ranks, device, mix, store, samplers = data.ranks, data.device, data.mix, data.store, data.samplers
    tok_dir = cfg.tokenizer_dir or str(Path(store.path) / "tokenizer" / "compact")
    preset = presets.get_preset(cfg.model, head=cfg.head)
    clip_frames = len(frame_offsets(cfg.horizon, cfg.frames))
    tokenizer = build_tokenizer(
        TokenizerConfig(
            preset=preset.tokenizer.preset,
            pretrained_path=tok_dir,
            clip_frames=clip_frames,
            recon_frame=cfg.recon_frame,
            encoding=cfg.encoding,
        )
    )
    streams, val_batches = data.windows(cfg, tokenizer, cfg.frames, cfg.tokens, tokenizer_dir=tok_dir)
    normalizer = make_normalizer(mix, cfg.norm_mode)  # per store for a mixture

    # --- 2. model, loss, optimizer, run directory (resumed if it exists)
    preset = replace(preset, jvpm=replace(preset.jvpm, encoder=replace(preset.jvpm.encoder, ablation=cfg.ablation)))
    layout = TokenLayout.from_clip(  # the store's geometry
        clip_frames, store.meta.resolution, tokenizer.num_views, temporal_factor=tokenizer.temporal_factor
    )
    model = presets.build_jvpm(preset, layout=layout).to(device)
    rep = graphs.make_pretrain_representation(
        model.encoder, model.decoder, tokenizer.to(device) if cfg.tokens == "pixels" else None
    )
    loss_fn = PretrainLoss(rep, model.head, cfg.recon_weight, normalizer)
    train_loss = distributed.wrap(loss_fn, ranks, cfg.parallel, model, uses_bf16(cfg.precision, device), FSDP_UNITS)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = make_lr_scheduler(opt, cfg.warmup_steps, cfg.steps, cfg.min_lr_ratio)
    run, start, logger = open_run(
        "pretrain",
        cfg,
        ranks,
        {"model": model},
        opt,
        sched,
        samplers,
        {"normalizer.json": normalizer.to_dict(), "split.json": mix.split_record()},
    )

    # --- 3. the loop (fvla_rl.runs.train.fit: the one training loop of every stage)
    def gates():
        if not model.encoder.has_gate:
            return {}
        return {
            f"train/gate_{i}": float(g) for i, g in enumerate(distributed.full_tensor(model.encoder.gates().detach()))
        }

    def save(path):
        model.save_pretrained(
            path,
            extra={
                **normalizer_extra(normalizer),
                "step": cfg.steps,
                "store": str(Path(store.path).resolve()),
                "recon_frame": cfg.recon_frame,
                "encoding": cfg.encoding,
                "tokenizer_dir": str(Path(tok_dir).resolve()),
                **({"stores": [str(Path(s.path).resolve()) for s in mix.stores]} if mix.is_mixture else {}),
            },
        )

    final = fit(
        TrainLoop(
            "pretrain",
            cfg,
            model,
            "model",
            loss_fn,
            train_loss,
            streams,
            val_batches,
            opt,
            sched,
            samplers,
            run,
            start,
            logger,
            ranks,
            device,
            log_extra=gates,
            save=save,
        )
    )
    return data.finish("pretrain", cfg, final)


SCHEMA = PretrainConfig  # what conf/pretrain.yaml is checked against (tests/test_config.py)


def main(argv: list[str] | None = None) -> None:
    from fvla_rl.config import run_stage

    run_stage("pretrain", pretrain, argv)


if __name__ == "__main__":
    main()
