"""Stage `align`: Joint Visuomotor Embedding Guided VLA Post-training (paper section 3.2, eq. 7).

    L_2 = beta * ||M_f - F_a||^2 + L_A        (beta = ``align_weight``, cosine-decayed over training)

The frozen teacher (the `pretrain` stage's model directory) gives M_f of the window's *future* clip (from
the store's latent cache of the teacher's tokenizer); the student VLA (Qwen3-VL: the tiny random config on
the CPU preset, a local Qwen3-VL-4B-Instruct directory with ``model=paper pretrained_path=DIR``) reads only
the window's current frame (both views) and the instruction: F_a from its align layer through the adapter,
the chunk from its action head on the last layer. ``align_weight=0`` trains the paper's "wo/ JVPM" baseline
with everything else identical (same windows, seeds, student and schedule; no teacher is loaded).

Run (defaults in ``conf/align.yaml``)::

    fvla align store=data/store teacher=runs/pretrain/default/model           # w/ JVPM
    fvla align store=data/store align_weight=0 name=wo_jvpm                    # the baseline
    fvla align store=data/store teacher=... teacher_cache=false                # the teacher in the loop
    fvla align 'stores=[{path: data/store, weight: 0.7}, {path: data/libero, weight: 0.3}]' teacher=...   # a mixture

``teacher_cache=true`` (the default) computes M_f once for every window of the latent cache into
``<store>/teacher_cache/<fingerprint>/`` (:mod:`fvla_rl.data.teacher_cache`; reused while the teacher and
the latent cache are unchanged) and trains on it: the same windows and losses, without the teacher.
With ``stores=[...]`` the windows come from several stores by weight, each sample normalised with its own
store's statistics (:mod:`fvla_rl.data.mixture`); every store needs a latent cache of the teacher's tokenizer.

Writes ``runs/align/<name>/`` (:mod:`fvla_rl.runs`): train/loss_align, train/loss_action, train/align_mse,
train/beta, train/lr, train/grad_norm, val/*, checkpoints, plots, and ``model/``: the student with its
normaliser statistics, which `evaluate` loads (:class:`fvla_rl.models.policy.FutureVLAPolicy`).

``eval_every=N`` evaluates the student in closed loop every N steps and at the last step (the `evaluate`
stage's episodes, :class:`fvla_rl.collectors.evaluation.PolicyEvaluator`, on align's own validation seeds
``eval_seed`` = 200000.. so that evaluate's test seeds 100000.. never choose a checkpoint), logs
``eval/success_rate`` (overall and per task) and ``eval/mean_length``, and keeps the best student by success in
``model_best/`` + ``best.json`` (:mod:`fvla_rl.runs.best`; ties keep the earlier step). Off by default: one
evaluation costs minutes on the CPU (docs/stages/align.md).

beta: the paper gives no value; our default starts at 1.0 and decays along a cosine to 0 at the last step
(``align_weight_end``), as the paper describes ("progressively reducing the strength of latent supervision").
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch

from fvla_rl.models.presets import ModelSizes, model_sizes
from fvla_rl.runs.train import TrainResult
from fvla_rl.stages.policy_training import PolicyTrainConfig


@dataclass
class AlignConfig(PolicyTrainConfig):
    """The fields of a policy's training (:class:`fvla_rl.stages.policy_training.PolicyTrainConfig`: windows, shift,
    proprio, eval_every) plus the student's and beta's."""

    teacher: str = "runs/pretrain/default/model"  # a pretrain model directory (unused when align_weight=0)
    # the student's sizes: model=cpu (tiny Qwen3-VL) | paper (Qwen3-VL-4B from pretrained_path) picks the preset,
    # model.head_width=... model.backbone.patch_size=... replace its values (fvla_rl.models.presets.ModelSizes)
    model: ModelSizes = field(default_factory=ModelSizes)
    pretrained_path: str | None = None  # local Qwen3-VL-4B-Instruct directory for model=paper
    head: str = "flow"  # the student's head: flow | oft
    align_weight: float = 1.0  # beta at step 0
    align_weight_end: float = 0.0  # beta at the last step (cosine decay)
    tokens: str = "cache"  # the teacher's input: cache | pixels
    # M_f of every latent-cache window computed once into <store>/teacher_cache/<fingerprint>/ and read instead of
    # running the teacher: 1.38x faster steps at the cpu preset, paid back after ~windows/batch_size steps
    # (docs/stages/align.md); ignored with tokens=pixels and align_weight=0
    teacher_cache: bool = True
    teacher_cache_dtype: str = "float16"  # float16 | float32
    horizon: int = 17
    frames: int | None = None
    batch_size: int = 16
    # the cpu preset's tiny VLM trains from scratch: 1e-3 reached a lower held-out action loss than 3e-4 in the same
    # 1500 steps (docs/results.md "Levers"); model=paper sets the paper's 1e-5 with 5,000 warm-up steps
    lr: float = 1e-3
    warmup_steps: int = 100
    val_batches: int = 2
    # > 0: an auxiliary loss (weight x MSE) making the OFT student's mean action-query state predict the privileged
    # xyz of state_aux_fields at the window's frame (standardised; training only: acting never reads it), so what the
    # head reads must locate the objects; needs head=oft, one store with privileged state (docs/stages/align.md)
    state_aux_weight: float = 0.0
    state_aux_fields: list[str] = field(default_factory=lambda: ["cube"])

    def __post_init__(self):
        super().__post_init__()
        self.model = model_sizes(self.model)  # a preset name or the composed node: checked and filled in
        if self.align_weight < 0 or self.align_weight_end < 0:
            raise ValueError("align_weight (beta) must be >= 0; 0 trains the wo/ JVPM baseline")
        if self.tokens not in ("cache", "pixels"):
            raise ValueError(f"tokens must be 'cache' or 'pixels', got {self.tokens!r}")
        if self.state_aux_weight < 0:
            raise ValueError(f"state_aux_weight must be >= 0 (0: off), got {self.state_aux_weight}")
        if self.state_aux_weight and self.head != "oft":
            raise ValueError(
                "state_aux_weight reads the OFT head's action queries: use head=oft (or state_aux_weight=0)"
            )
        if self.teacher_cache_dtype not in ("float16", "float32"):
            raise ValueError(f"teacher_cache_dtype must be float16 or float32, got {self.teacher_cache_dtype!r}")


def align(cfg: AlignConfig) -> TrainResult:
    from dataclasses import replace

    from fvla_rl.runs import ray_train

    if cfg.ray_workers and not ray_train.in_ray_train():  # the same function on Ray Train workers
        run_dir, final = ray_train.run_on_ray_train("align", align, cfg)
        return TrainResult(run_dir, final)

    from fvla_rl.data.clips import frame_offsets
    from fvla_rl.data.latents import store_latent_cache
    from fvla_rl.models import graphs, presets
    from fvla_rl.models.checkpoint import read_config
    from fvla_rl.models.gating import TokenLayout
    from fvla_rl.models.teacher import Teacher
    from fvla_rl.models.tokenizer import TokenizerConfig, build_tokenizer, recorded_options, temporal_factor
    from fvla_rl.objectives import AlignLoss
    from fvla_rl.schedules import cosine_decay
    from fvla_rl.runs.train import TrainData, make_normalizer
    from fvla_rl.stages.policy_training import PeriodicEvaluation, proprio_dim, train_policy

    # --- 1. data and teacher (under torchrun every rank runs this with its own windows: fvla_rl.runs.distributed)
    data = TrainData.open(cfg)
    ranks, device, mix, store = data.ranks, data.device, data.mix, data.store
    evaluation = PeriodicEvaluation(cfg, store, ranks)  # eval_every on the first store's tasks: seeds checked now
    preset = presets.get_preset(cfg.model, head=cfg.head)
    if cfg.pretrained_path:
        preset = replace(
            preset,
            student=replace(
                preset.student, backbone=replace(preset.student.backbone, pretrained_path=cfg.pretrained_path)
            ),
        )
    state_targets = None
    if cfg.state_aux_weight:
        from fvla_rl.data.state_targets import StateTargets

        if mix.is_mixture:
            raise ValueError("state_aux_weight reads one store's privileged state: train on one store (store=...)")
        state_targets = StateTargets(store, list(cfg.state_aux_fields), mix.splits[0][0])
    use_teacher = cfg.align_weight > 0 or cfg.align_weight_end > 0
    teacher, tokenizer, tok_dir = None, None, None
    # the teacher's tokenizer options (recon_frame, Table 12's encoding); the baseline has no teacher: the defaults
    extra = read_config(cfg.teacher, "jvpm").get("extra", {}) if use_teacher else {}
    options = recorded_options(extra)
    # F_a has one token per motor token of M_f (N_a = N/2 of the store's clip geometry; 980 at the paper's),
    # so the baseline's student is the same network as the aligned one
    clip_frames = len(frame_offsets(cfg.horizon, cfg.frames))
    n_motor = (
        TokenLayout.from_clip(
            clip_frames, store.meta.resolution, temporal_factor=temporal_factor(options["encoding"])
        ).num_tokens
        // 2
    )
    preset = replace(
        preset,
        student=replace(
            preset.student,
            adapter=replace(preset.student.adapter, num_queries=n_motor),
            head=replace(preset.student.head, proprio_dim=proprio_dim(cfg, mix)),
            state_aux_dim=state_targets.dim if state_targets is not None else 0,
        ),
    )
    if use_teacher:
        teacher = Teacher.from_pretrained(cfg.teacher, target_tokens=n_motor).to(device)
        width = teacher.encoder.config.width
        if preset.student.adapter.out_dim != width:
            raise ValueError(
                f"the student's adapter outputs width {preset.student.adapter.out_dim} but the teacher's M_f has width "
                f"{width}: use the same model preset for pretrain and align"
            )
        tok_dir = extra.get("tokenizer_dir")
        tokenizer = build_tokenizer(
            TokenizerConfig(
                preset=preset.tokenizer.preset,
                pretrained_path=tok_dir,
                clip_frames=clip_frames,
                **options,
            )
        )
    tokens = cfg.tokens if use_teacher else "none"
    caches = None  # per store: its teacher-embedding cache
    if use_teacher and cfg.teacher_cache and cfg.tokens == "pixels":
        print(
            "note: teacher_cache=true is ignored with tokens=pixels: the teacher reads the VAE's tokens in the loop "
            "(the teacher cache is computed from the latent cache; tokens=cache uses it)"
        )
    elif use_teacher and cfg.teacher_cache:  # the batches carry M_f: no teacher in memory, none to call
        caches = [
            make_teacher_cache(cfg, teacher, store_latent_cache(s, tokenizer, cfg.horizon, cfg.frames, tok_dir), device)
            for s in mix.stores
        ]
        teacher = None
    # the windows of every student (and of the reference): the same stride and generators whatever beta is
    streams, val_batches = data.windows(
        cfg, tokenizer, cfg.frames, tokens, pixels=True, tokenizer_dir=tok_dir, caches=caches, stride=cfg.window_stride
    )
    normalizer = make_normalizer(mix, cfg.norm_mode)  # per store for a mixture

    # --- 2. student and loss
    student = presets.build_student(preset).to(device)
    teacher_graph = None
    if teacher is not None:
        teacher_graph = graphs.make_teacher_graph(teacher, tokenizer.to(device) if cfg.tokens == "pixels" else None)
    loss_fn = AlignLoss.from_student(student, teacher_graph, cfg.align_weight, normalizer, cfg.state_aux_weight)

    def set_beta(step):
        # beta reaches align_weight_end only after the last step, so every step of a w/ JVPM run aligns (and
        # logs align_mse); beta = 0 exactly is the baseline, which skips the teacher
        loss_fn.align_weight = beta = (
            cosine_decay(step - 1, cfg.steps, cfg.align_weight, cfg.align_weight_end) if use_teacher else 0.0
        )
        return {"train/beta": beta}

    # --- 3. optimiser, run directory and the loop (fvla_rl.runs.train.fit: the one training loop of every stage),
    # shared with the reference (train_policy). The student's views are shifted in training batches; clip_pixels are
    # gathered only for a teacher reading pixels (make_clip_source), so there is nothing to drop
    return train_policy(
        "align",
        cfg,
        data,
        student,
        "student",
        loss_fn,
        normalizer,
        streams,
        val_batches,
        evaluation,
        attach=state_targets.attach if state_targets is not None else None,  # training and validation batches alike
        before_step=set_beta,
    )


def make_teacher_cache(cfg: AlignConfig, teacher, latents, device):
    """Build (or reuse) the teacher-embedding cache of ``latents`` and say which, with its size."""
    from fvla_rl.data.teacher_cache import build_teacher_cache

    t0 = time.perf_counter()
    cache, built = build_teacher_cache(
        teacher, latents, getattr(torch, cfg.teacher_cache_dtype), device=device, progress=cfg.progress
    )
    size = sum(f.stat().st_size for f in cache.path.iterdir())
    print(
        f"teacher-embedding cache {cache.path}: "
        f"{'built in %.1f s' % (time.perf_counter() - t0) if built else 'reused'}, "
        f"{len(cache)} windows, {size / 2**20:.1f} MiB {cache.meta['dtype']}"
    )
    return cache


SCHEMA = AlignConfig  # what conf/align.yaml is checked against (tests/test_config.py)


def main(argv: list[str] | None = None) -> None:
    from fvla_rl.config import run_stage

    run_stage("align", align, argv)


if __name__ == "__main__":
    main()
