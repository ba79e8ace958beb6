"""What the stages that train an acting policy share (align's students and the reference policy): the config fields
of their windows, augmentation, proprioception and closed-loop evaluation, and the pieces built from them. The loop
itself is :func:`fvla_rl.runs.train.fit`; this module makes what both stages hand it and hands it over once
(:func:`train_policy`: optimiser, schedule, run directory, hooks), so that the w/ JVPM student, the wo/ JVPM student
and the reference see the same windows, pixels, optimisation and evaluations.

- Windows: every ``window_stride`` frames of each training episode (the starts a latent cache of that
  ``cache_stride`` holds); the same stride and seed draw the same windows in every stage.
- Augmentation: a random shift of the current views by up to ``shift`` pixels (:mod:`fvla_rl.models.augment`), on
  training batches only, from its own generator (saved in checkpoints: a resumed run shifts as the uninterrupted one).
- Proprioception: the policy's head reads the normalised proprio of the window's first frame when ``proprio``;
  ``proprio_dropout`` replaces the robot's part of it by its mean on that fraction of the training samples, so the
  views must carry what proprio alone cannot (a student fed proprio on every sample learned to ignore its views);
  the task goal in it (PickCube's, which no camera sees) is kept.
- ``eval_every``: closed-loop episodes on the validation seeds (200000..) every N steps and at the last, logged as
  ``eval/*``, the best policy by success kept in ``model_best/`` (:mod:`fvla_rl.runs.best`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from fvla_rl.collectors.evaluation import TEST_SEED, VALIDATION_SEED
from fvla_rl.runs.train import TrainLoopConfig, TrainResult


@dataclass
class PolicyTrainConfig(TrainLoopConfig):
    """The shared training fields plus those of a policy that acts from the current views."""

    # windows start every window_stride frames of each episode: the latent cache's grid (tokenizer cache_stride), so
    # that the w/ and wo/ JVPM students and the reference draw the same windows; the cache must hold that grid
    window_stride: int = 4
    shift: int = 4  # random-shift augmentation of the current views, +-shift pixels (training batches only); 0: off
    proprio: bool = True  # the action head reads the proprioception (OpenVLA-OFT and pi0 feed it)
    # the fraction of training samples whose proprio is replaced by its mean (normalised 0): without it a student
    # can fit the demos from proprio alone and ignore its views (docs/results.md "Levers"); 0: off
    proprio_dropout: float = 0.0
    # closed-loop evaluation every N steps (and at the last); None: off (minutes per eval on a CPU)
    eval_every: int | None = None
    eval_episodes: int = 5  # per task of the store
    # seeds eval_seed .. eval_seed+eval_episodes-1: model selection, disjoint from evaluate's
    eval_seed: int = VALIDATION_SEED
    eval_workers: int = 2  # Ray actors, alive for the whole run; 0 = in this process
    eval_execute_steps: int = 8  # k, as evaluate's execute_steps
    eval_max_steps: int | None = None  # None: the imitation limit, as evaluate's max_steps
    # the eval envs render as the store records; true: evaluate a store rendered on a GPU on a machine without CUDA
    # anyway (other pixels than in training), as evaluate's allow_render_mismatch
    eval_allow_render_mismatch: bool = False

    def __post_init__(self):
        super().__post_init__()
        if self.window_stride < 1 or self.shift < 0:
            raise ValueError(f"window_stride must be >= 1 and shift >= 0, got {self.window_stride} and {self.shift}")
        if not 0.0 <= self.proprio_dropout < 1.0:
            raise ValueError(
                f"proprio_dropout is a fraction of the training samples in [0, 1), got {self.proprio_dropout}"
            )
        if self.eval_every is not None:
            if self.eval_every < 1 or self.eval_episodes < 1 or self.eval_execute_steps < 1 or self.eval_workers < 0:
                raise ValueError(
                    "eval_every, eval_episodes and eval_execute_steps must be >= 1 and eval_workers >= 0 "
                    "(eval_every=null turns evaluation off)"
                )
            if self.eval_seed < VALIDATION_SEED and self.eval_seed + self.eval_episodes > TEST_SEED:
                raise ValueError(
                    f"eval_seed={self.eval_seed} with eval_episodes={self.eval_episodes} "
                    "overlaps evaluate's test seeds "
                    f"({TEST_SEED}..{VALIDATION_SEED - 1}): choosing model_best on them would bias the success "
                    f"evaluate reports; use eval_seed >= {VALIDATION_SEED}"
                )


def proprio_dim(cfg: PolicyTrainConfig, mix) -> int:
    """The proprio width the policy's head reads: the store's (0 with ``proprio=false``); refused for a mixture whose
    stores' proprio differ, or a store that records none."""
    from fvla_rl import keys

    if not cfg.proprio:
        return 0
    if keys.PROPRIO in mix.unshared:
        raise ValueError(
            "the stores of this mixture record proprio of different widths, so batches carry none: train with "
            "proprio=false (or mix stores of one robot)"
        )
    schema = mix.stores[0].meta.row_schema
    if keys.PROPRIO not in schema:
        raise ValueError(f"the store {mix.stores[0].path} records no proprio: train with proprio=false")
    return int(schema[keys.PROPRIO][0][-1])


def dropped_proprio(cfg: PolicyTrainConfig, mix) -> torch.Tensor | None:
    """``[P]`` bool: the proprio entries ``proprio_dropout`` replaces by their mean: the robot's state. The task goal
    (``GOAL_FIELDS``, e.g. PickCube's hidden goal position) stays, since no view shows it. Every entry where the
    stores do not record one layout of their proprio (``StoreMeta.proprio_fields``). None: no dropout."""
    from fvla_rl.envs.maniskill import GOAL_FIELDS

    width = proprio_dim(cfg, mix)
    if not cfg.proprio_dropout or not width:
        return None
    drop = torch.ones(width, dtype=torch.bool)
    layouts = [s.meta.proprio_fields for s in mix.stores]
    if layouts[0] is not None and all(layout == layouts[0] for layout in layouts):
        for name in GOAL_FIELDS:
            if name in layouts[0]:
                start, stop = layouts[0][name]
                drop[start:stop] = False
    return drop


def augment_generator(cfg: PolicyTrainConfig, ranks) -> dict[str, torch.Generator]:
    """The random-shift generator by its checkpoint name (one per rank, seeded apart)."""
    return {"augment": torch.Generator().manual_seed(cfg.seed * 1009 + 17 + ranks.rank)}


def make_prepare(
    cfg: PolicyTrainConfig, device, generator: torch.Generator, normalizer=None, dropped: torch.Tensor | None = None
):
    """The loop's ``prepare`` hook: a batch on ``device``; a training batch gets its current views shifted and, with
    ``proprio_dropout``, that fraction of its samples' proprio entries ``dropped`` (:func:`dropped_proprio`; None:
    all) set to the ``normalizer``'s mean (normalised 0)."""
    from fvla_rl import keys
    from fvla_rl.models.augment import random_shift

    if cfg.proprio_dropout and normalizer is None:
        raise ValueError("proprio_dropout needs the normaliser (its proprio mean stands for a dropped proprio)")

    def prepare(td, train=True):
        if train and cfg.shift:
            td.set(keys.PIXELS, random_shift(td.get(keys.PIXELS), cfg.shift, generator))
        if train and cfg.proprio_dropout and keys.PROPRIO in td.keys():
            drop = torch.rand(td.batch_size[0], generator=generator) < cfg.proprio_dropout
            drop = drop.unsqueeze(-1) if dropped is None else drop.unsqueeze(-1) & dropped
            td.set(keys.PROPRIO, torch.where(drop, normalizer.proprio_mean(td), td.get(keys.PROPRIO)))
        return td.to(device)

    return prepare


def train_policy(
    stage: str,
    cfg: PolicyTrainConfig,
    data,
    model: torch.nn.Module,
    model_name: str,
    loss_fn: torch.nn.Module,
    normalizer,
    streams: list,
    val_batches: list,
    evaluation: PeriodicEvaluation,
    attach=None,
    before_step=None,
) -> TrainResult:
    """Train ``model`` (checkpointed as ``model_name``) by ``loss_fn`` on ``data``'s windows: what align's students
    and the reference share once their network and loss are built. The loss wrapped for DDP / FSDP, AdamW over the
    trainable weights with the warm-up + cosine schedule, the run directory (its normaliser and split), the
    ``prepare`` hook (:func:`make_prepare`, after ``attach(batch)`` where given: align's state targets), ``after_log``
    = ``evaluation``'s closed-loop hook, then :func:`fvla_rl.runs.train.fit` and the model directory as a policy
    that ``fvla evaluate`` loads."""
    from fvla_rl.models.policy import FutureVLAPolicy
    from fvla_rl.models.sharding import FSDP_UNITS
    from fvla_rl.runs import distributed
    from fvla_rl.runs.train import TrainLoop, fit, open_run, uses_bf16
    from fvla_rl.schedules import make_lr_scheduler

    ranks, device, mix = data.ranks, data.device, data.mix
    try:
        train_loss = distributed.wrap(loss_fn, ranks, cfg.parallel, model, uses_bf16(cfg.precision, device), FSDP_UNITS)
        opt = torch.optim.AdamW(
            [p for p in model.parameters() if p.requires_grad], lr=cfg.lr, weight_decay=cfg.weight_decay
        )
        sched = make_lr_scheduler(opt, cfg.warmup_steps, cfg.steps, cfg.min_lr_ratio)
        generators = {**data.samplers, **augment_generator(cfg, ranks)}
        files = {"normalizer.json": normalizer.to_dict(), "split.json": mix.split_record()}
        run, start, logger = open_run(stage, cfg, ranks, {model_name: model}, opt, sched, generators, files)
        shift = make_prepare(cfg, device, generators["augment"], normalizer, dropped_proprio(cfg, mix))
        prepare = shift if attach is None else (lambda td, train=True: shift(attach(td), train))
        final = fit(
            TrainLoop(
                stage,
                cfg,
                model,
                model_name,
                loss_fn,
                train_loss,
                streams,
                val_batches,
                opt,
                sched,
                generators,
                run,
                start,
                logger,
                ranks,
                device,
                prepare=prepare,
                before_step=before_step,
                after_log=evaluation.hook(run, model, normalizer, logger),
                save=FutureVLAPolicy(model, normalizer).save,
            )
        )
    finally:
        evaluation.close()
    return data.finish(stage, cfg, final, evaluation.best_record)


class PeriodicEvaluation:
    """The loop's ``after_log`` hook of ``eval_every`` (rank 0 evaluates; under FSDP every rank gathers the weights).
    Seeds and render settings are checked against the store when it is built, before any training (the envs render
    as the store records, as evaluate's); workers start at the first evaluation."""

    def __init__(self, cfg: PolicyTrainConfig, store, ranks):
        from fvla_rl.collectors.evaluation import PolicyEvaluator, check_seeds_unused, seed_range, store_render

        self.cfg, self.ranks, self.evaluator = cfg, ranks, None
        if cfg.eval_every and ranks.main:
            seeds = seed_range(store.meta.tasks, cfg.eval_seed, cfg.eval_episodes)
            check_seeds_unused(
                store, seeds, f"choose another eval_seed=... (validation seeds start at {VALIDATION_SEED})"
            )
            render = store_render(
                store, cfg.eval_allow_render_mismatch, "eval_allow_render_mismatch=true (or eval_every=null)"
            )
            self.evaluator = PolicyEvaluator(
                seeds, store.meta.resolution, cfg.eval_workers, cfg.eval_execute_steps, cfg.eval_max_steps, **render
            )
        self.best = None

    def hook(self, run, model, normalizer, logger):
        """``after_log(step)`` for ``model`` in ``run``; ``self.best`` knows a resumed run's best so far."""
        from fvla_rl.collectors.evaluation import eval_metrics
        from fvla_rl.models.policy import FutureVLAPolicy
        from fvla_rl.runs import distributed
        from fvla_rl.runs.best import BestCheckpoint

        cfg = self.cfg
        if self.evaluator is not None:
            self.best = BestCheckpoint(run.path)

        def after_log(step):
            if not cfg.eval_every or (step % cfg.eval_every and step != cfg.steps):
                return
            with distributed.full_weights(model, self.ranks):
                if self.evaluator is not None:
                    save = FutureVLAPolicy(model, normalizer).save
                    save(run.path / "eval_model")  # the workers load the policy from disk, as `fvla evaluate` would
                    results = self.evaluator(run.path / "eval_model", progress=cfg.progress, desc=f"eval @ {step}")
                    logger.log(eval_metrics(results), step)
                    self.best.offer(step, results, save)

        return after_log

    @property
    def best_record(self) -> dict | None:
        """The best evaluation so far (``best.json``); None when ``eval_every`` is off or none has run."""
        return self.best.best if self.best is not None else None

    def close(self) -> None:
        if self.evaluator is not None:
            self.evaluator.close()
        if (b := self.best_record) is not None:
            print(
                f"model_best: step {b['step']}, success {b['success_rate']:.0%} on {b['episodes']} validation episodes "
                f"({self.best.dir})"
            )
