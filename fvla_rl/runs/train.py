"""The pieces every training stage's loop is made of (the loop itself stays in the stage, readable top to
bottom): the shared config fields, device / thread setup, resume from a run directory, bf16 autocast on
CUDA, one optimiser step with the NaN check and gradient clipping, the logged metrics of a step,
validation losses, the moving average of the weights (``ema_decay``)."""

from __future__ import annotations

import copy
import time
from contextlib import ExitStack, contextmanager, nullcontext
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path

import torch

from fvla_rl.data.mixture import MixtureSource, StoreMixture, StoreSpec, store_specs
from fvla_rl.data.stats import store_statistics
from fvla_rl.models.checkpoint import load_weights, read_config
from fvla_rl.models.normalizer import Normalizer, StoreNormalizers
from fvla_rl.rng import rng_state, set_rng_state
from fvla_rl.runs import distributed
from fvla_rl.runs.checkpoint import NonFiniteLossError, check_finite, load_checkpoint, save_checkpoint
from fvla_rl.runs.distributed import (
    PARALLEL,
    Ranks,
    any_rank,
    barrier,
    full_optimizer_state,
    full_weights,
    gather,
    load_full_state,
    no_sync,
    sharded,
    stream_seeds,
)
from fvla_rl.runs.logging import RunLogger
from fvla_rl.runs.plots import plot_metrics
from fvla_rl.runs.rundir import RunDir
from fvla_rl.spans import span


@dataclass
class TrainLoopConfig:
    """Config fields shared by the training stages (each stage's config extends it)."""

    store: str = "data/store"
    # several stores mixed by weight, e.g. [{path: data/store, weight: 0.7}, {path: data/libero, weight: 0.3}];
    # when given, `store` is not read (fvla_rl.data.mixture)
    stores: list[StoreSpec] = field(default_factory=list)
    name: str = "default"  # the run directory is <run_root>/<stage>/<name>
    run_root: str = "runs"
    experiment: str = "default"  # the wandb group
    steps: int = 300
    batch_size: int = 32  # the global batch: split over torchrun's ranks and grad_accum micro-batches
    grad_accum: int = 1  # micro-batches per optimiser step (fvla_rl.runs.distributed: streams of windows)
    lr: float = 3e-4
    weight_decay: float = 0.01
    warmup_steps: int = 30
    min_lr_ratio: float = 0.1
    grad_clip: float = 1.0
    # > 0: keep an exponential moving average of the weights (decay warmed up as min(ema_decay, (1 + t) / (10 + t)));
    # it is checkpointed, validated as val_ema/*, and saved as the run's model (the last step's weights: model_raw)
    ema_decay: float = 0.0
    norm_mode: str = "quantile"  # quantile (q01/q99 -> [-1, 1]) | mean_std
    holdout_fraction: float = 0.1
    val_every: int = 50
    val_batches: int = 4
    checkpoint_every: int = 100
    log_every: int = 10
    seed: int = 0
    threads: int = 1  # torch intra-op threads on CPU (0: torch's default); 1 is fastest on a shared 2-core machine
    device: str = "auto"
    precision: str = "auto"  # auto (bf16 autocast on CUDA, fp32 on the CPU) | bf16 | fp32
    logger: str = "wandb"  # wandb (offline) | csv | none
    wandb_mode: str = "offline"
    progress: bool = True
    tags: list[str] = field(default_factory=list)  # wandb tags (a sweep's trial gets its swept values)
    ray_workers: int = 0  # > 0: train on that many Ray Train workers (TorchTrainer; fvla_rl.runs.ray_train)
    ray_address: str | None = None  # with ray_workers: join this Ray cluster (e.g. "auto"); None: a private local Ray
    # several ranks: ddp (every rank holds the whole model) | fsdp (FSDP2: each holds 1/world of the weights,
    # gradients and optimiser state; for the paper-size student). One process ignores it (docs/distributed.md)
    parallel: str = "ddp"

    def __post_init__(self):
        if self.parallel not in PARALLEL:
            raise ValueError(f"parallel must be one of {', '.join(PARALLEL)}, got {self.parallel!r}")
        if self.ray_workers < 0:
            raise ValueError("ray_workers must be >= 0 (0: this process, or torchrun's ranks)")
        if self.steps < 1 or self.batch_size < 1 or self.grad_accum < 1:
            raise ValueError("steps, batch_size and grad_accum must be >= 1")
        if self.precision not in ("auto", "bf16", "fp32"):
            raise ValueError(f"precision must be auto, bf16 or fp32, got {self.precision!r}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1) (0: off; e.g. 0.999), got {self.ema_decay}")
        if min(self.checkpoint_every, self.val_every, self.log_every) < 1:
            raise ValueError("checkpoint_every, val_every and log_every must be >= 1")
        self.stores = [s if isinstance(s, StoreSpec) else StoreSpec(**s) for s in self.stores]  # Hydra gives dicts
        store_specs(self.store, self.stores)  # weights > 0, no store twice

    def store_specs(self) -> list[StoreSpec]:
        """The stores this run trains on: ``stores``, or ``store`` alone."""
        return store_specs(self.store, self.stores)


def setup_device(cfg: TrainLoopConfig) -> torch.device:
    """The device (``auto``: CUDA when present), one torch thread per ``cfg.threads`` on the CPU, and the seed
    of model initialisation (a resume restores the RNG state instead)."""
    auto = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(auto if cfg.device == "auto" else cfg.device)
    if device.type == "cpu" and cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    return device


def make_normalizer(mix, mode: str):
    """The normaliser of a :class:`~fvla_rl.data.mixture.StoreMixture`: its store's statistics for one store
    (a :class:`~fvla_rl.models.normalizer.Normalizer`), each store's own for several (``StoreNormalizers``)."""
    norms = [Normalizer.from_stats(**store_statistics(s, mode)) for s in mix.stores]
    if not mix.is_mixture:
        return norms[0]
    return StoreNormalizers(norms, mix.names, mix.weights, [mix.tasks(i) for i in range(len(mix.stores))])


def mixture_metrics(sources: list) -> dict:
    """The realised store fractions of this rank's mixture sources (its micro-batch streams) since the last log
    (``train/mix_<store>``, averaged over the streams); {} for one store."""
    parts = [s.take_fractions() for s in sources if isinstance(s, MixtureSource)]
    return {k: sum(p[k] for p in parts) / len(parts) for k in parts[0]} if parts else {}


def uses_bf16(precision: str, device: torch.device) -> bool:
    """Whether the forward passes run in bf16 (:func:`autocast`)."""
    return precision == "bf16" or (precision == "auto" and device.type == "cuda")


def autocast(precision: str, device: torch.device):
    """The forward pass's precision: bf16 autocast on CUDA for ``auto``/``bf16`` (weights and optimiser stay fp32;
    attention runs through PyTorch's SDPA kernels either way), fp32 elsewhere. bf16 on the CPU is refused: it is
    slower than fp32 there."""
    if not uses_bf16(precision, device):
        return nullcontext()
    if device.type != "cuda":
        raise ValueError("precision=bf16 needs a CUDA device; on the CPU use precision=auto (fp32)")
    return torch.autocast("cuda", dtype=torch.bfloat16)


def sampler_generators(cfg: TrainLoopConfig, ranks: Ranks) -> dict[str, torch.Generator]:
    """This rank's training-window generators, one per micro-batch stream (:mod:`fvla_rl.runs.distributed`), by the
    names their states have in a checkpoint (``sampler``: the single-process sampler)."""
    gens = [torch.Generator().manual_seed(s) for s in stream_seeds(cfg.seed, ranks, cfg.grad_accum)]
    return {"sampler" if j == 0 else f"sampler_{j}": g for j, g in enumerate(gens)}


@dataclass
class TrainResult:
    """What a training stage returns: its run directory, the final metrics and, where ``eval_every`` ran, its best
    evaluation (``best.json``); the saved model is ``run_dir/model``."""

    run_dir: Path
    final: dict
    best: dict | None = None

    @property
    def model_dir(self) -> Path:
        return self.run_dir / "model"

    @property
    def objective(self) -> float | None:
        """The final held-out action loss (what a sweep of a training stage minimises)."""
        return self.final.get("val/loss_action")


@dataclass
class TrainData:
    """What every training stage opens the same way, in this order: this process's place in the job and its device,
    the micro-batch size (the batch divided over ranks x grad_accum: a clear error first), the store mixture and its
    first store, and the training-window generators (:func:`sampler_generators`)."""

    ranks: Ranks
    device: torch.device
    micro: int
    mix: StoreMixture
    samplers: dict[str, torch.Generator]

    @property
    def store(self):
        return self.mix.stores[0]

    @classmethod
    def open(cls, cfg: TrainLoopConfig) -> "TrainData":
        ranks, device = distributed.init_ranks(setup_device(cfg))  # under torchrun: this rank's windows
        micro = distributed.micro_batch_size(cfg.batch_size, ranks, cfg.grad_accum)
        mix = StoreMixture.open(cfg.store_specs(), cfg.holdout_fraction)  # several stores: same geometry, checked
        return cls(ranks, device, micro, mix, sampler_generators(cfg, ranks))

    def windows(self, cfg, tokenizer, frames: int | None, tokens: str, **source) -> tuple[list, list]:
        """One stream of training windows per sampler (micro-batches) and ``cfg.val_batches`` fixed held-out batches
        of ``cfg.batch_size`` (their own generator, seed + 1: validation curves comparable across steps and runs),
        every one drawn by ``StoreMixture.clip_source`` with the same ``source`` options (pixels, stride, caches...).
        """
        streams = [
            self.mix.clip_source(tokenizer, "train", self.micro, cfg.horizon, frames, tokens, g, **source)
            for g in self.samplers.values()
        ]
        held = self.mix.clip_source(
            tokenizer,
            "held_out",
            cfg.batch_size,
            cfg.horizon,
            frames,
            tokens,
            torch.Generator().manual_seed(cfg.seed + 1),
            **source,
        )
        return streams, [held.sample() for _ in range(cfg.val_batches)]

    def finish(self, stage: str, cfg: TrainLoopConfig, final: dict, best: dict | None = None) -> TrainResult:
        """After the loop: wait for every rank, leave the process group, and the stage's result (its run directory
        ``run_root/<stage>/<name>``)."""
        run_path = Path(cfg.run_root) / stage / cfg.name
        distributed.barrier(self.ranks)
        distributed.shutdown(self.ranks)
        return TrainResult(run_path, final, best)


def open_run(
    stage: str,
    cfg: TrainLoopConfig,
    ranks: Ranks,
    models: dict,
    optimizer,
    scheduler,
    generators: dict[str, torch.Generator],
    files: dict[str, dict],
):
    """The stage's run directory ``<run_root>/<stage>/<name>``, resumed if it has a checkpoint:
    ``(run, start, logger)``.

    Rank 0 owns it (lock, config check, ``files`` written as JSON, the logger); the other ranks get its path, read
    the checkpoint and log nothing. A fresh run reseeds ranks > 0 so that each draws its own noise from the same
    initial weights."""
    path = Path(cfg.run_root) / stage / cfg.name
    defaults = {
        f.name: (f.default if f.default is not MISSING else f.default_factory())
        for f in fields(cfg)
        if f.default is not MISSING or f.default_factory is not MISSING
    }
    run = RunDir(path, asdict(cfg), defaults=defaults) if ranks.main else path
    if ranks.main:
        for name, obj in files.items():
            run.write_json(name, obj)
    barrier(ranks)
    start = resume(run, models, optimizer, scheduler, generators, ranks)
    if ranks.rank > 0 and not start:
        torch.manual_seed(cfg.seed + ranks.rank)
    return (
        run,
        start,
        RunLogger(run if ranks.main else None, stage, cfg.experiment, cfg.logger, cfg.wandb_mode, cfg.tags),
    )


def resume(run, models: dict, optimizer, scheduler, generators: dict, ranks: Ranks = Ranks()) -> int:
    """Load the run's last checkpoint into ``models`` / optimizer / scheduler / generators: the step to go on from.

    ``run``: the :class:`~fvla_rl.runs.RunDir` on rank 0, its path on the other ranks (which only read). Under
    DDP each rank restores its own RNG and sampler states (:func:`save_rank_checkpoint` stores all of them); under
    FSDP each takes its shards of the full weights and optimiser state."""
    ckpt = load_checkpoint(Path(getattr(run, "path", run)) / "checkpoints")
    if ckpt is None:
        return 0
    shards = [name for name, module in models.items() if sharded(module)]
    if len(shards) > 1:
        raise ValueError(f"one optimiser over several sharded models ({shards}) is not supported: shard one model")
    for name, module in models.items():
        if name in shards:
            from safetensors.torch import load_file

            weights = load_file(ckpt.model_dir(name) / read_config(ckpt.model_dir(name))["weights"])
            load_full_state(module, weights, optimizer, ckpt.state["optimizer"])
        else:
            load_weights(module, ckpt.model_dir(name))
    ckpt.restore(None if shards else optimizer, scheduler, generators)
    per_rank = ckpt.state["extra"].get("rank_states")
    if ranks.active:
        if per_rank is None or len(per_rank) != ranks.world:
            raise ValueError(
                f"{ckpt.path} was written by {len(per_rank or [None])} rank(s), this job has {ranks.world}: "
                "resume with the same number of processes (or start another run name)"
            )
        _restore_rank_state(per_rank[ranks.rank], generators)
    if ranks.main:
        run.truncate_metrics(ckpt.step)
        print(f"resuming {run.path} from step {ckpt.step}")
    return ckpt.step


def _rank_state(generators: dict) -> dict:
    return {"rng": rng_state(), "generators": {k: g.get_state() for k, g in generators.items()}}


def _restore_rank_state(state: dict, generators: dict) -> None:
    for k, g in generators.items():
        g.set_state(state["generators"][k])
    set_rng_state(state["rng"])


def save_rank_checkpoint(
    run, step: int, models: dict, optimizer, scheduler, generators: dict, ranks: Ranks = Ranks()
) -> None:
    """Every rank calls this at a checkpoint step; rank 0 writes the checkpoint with all ranks' RNG/sampler states
    (and, under FSDP, the weights and optimiser state gathered from every rank's shards)."""
    states = gather(_rank_state(generators), ranks) if ranks.active else None
    shards = [m for m in models.values() if sharded(m)]
    opt_state = full_optimizer_state(shards[0], optimizer) if shards else None
    with ExitStack() as stack:
        for m in shards:
            stack.enter_context(full_weights(m, ranks))
        if ranks.main:
            save_checkpoint(
                run.checkpoints,
                step,
                models,
                optimizer,
                scheduler,
                generators,
                extra={"rank_states": states} if states else None,
                optimizer_state=opt_state,
            )
    barrier(ranks)


def train_step(
    loss,
    micro_batches: list,
    optimizer,
    scheduler,
    params,
    grad_clip: float,
    step: int,
    last_checkpoint: int | None,
    ranks: Ranks = Ranks(),
    precision: str = "fp32",
    device: torch.device | None = None,
):
    """One optimiser step over this rank's micro-batches: ``(out, total, grad_norm)``.

    Backward through each micro-batch's summed ``loss_*`` terms / the number of micro-batches (DDP all-reduces
    the gradients during the last one), stop every rank on a non-finite loss on any rank, clip, step; the forward
    passes run in ``precision`` on ``device`` (:func:`autocast`). ``out``:
    each term averaged over the micro-batches (this rank's share of the global batch).

    ``params``: the parameters whose gradient norm is clipped to ``grad_clip`` together, or a dict ``{name: params}``
    of groups clipped separately, each to ``grad_clip`` (RL's actor and critic: one's large gradient does not shrink
    the other's step); ``grad_norm`` is then a dict of each group's norm before clipping."""
    optimizer.zero_grad(set_to_none=True)
    outs, n = [], len(micro_batches)
    for j, batch in enumerate(micro_batches):
        with no_sync(loss, last=j == n - 1):
            with autocast(precision, device or torch.device("cpu")), span("forward"):
                out = loss(batch)
            losses = {k: v for k, v in out.items() if k.startswith("loss_")}
            if any_rank(not all(bool(torch.isfinite(v).all()) for v in losses.values()), ranks):
                check_finite(losses, step, last_checkpoint)  # this rank's terms, if they are the bad ones
                raise NonFiniteLossError(
                    f"non-finite loss on another rank at step {step}; every rank stopped and the "
                    f"last good checkpoint (step {last_checkpoint}) is kept"
                )
            (sum(losses.values()) / n).backward()
        outs.append({k: v.detach() for k, v in out.items()})
    with span("grad_clip"):
        if isinstance(params, dict):
            grad_norm = {name: torch.nn.utils.clip_grad_norm_(group, grad_clip) for name, group in params.items()}
        else:
            grad_norm = torch.nn.utils.clip_grad_norm_(params, grad_clip)
    optimizer.step()
    scheduler.step()
    out = {k: sum(o[k] for o in outs) / n for k in outs[0]}
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    return out, total, grad_norm


def step_metrics(out, total, optimizer, grad_norm, samples: int, t0: float) -> dict:
    """``train/<term>`` of every loss output, ``train/loss``, ``train/lr``, ``train/grad_norm``,
    ``time/samples_per_s``."""
    metrics = {f"train/{k}": float(v.detach()) for k, v in out.items()}
    metrics.update(
        {
            "train/loss": float(total),
            "train/lr": optimizer.param_groups[0]["lr"],
            "train/grad_norm": float(grad_norm),
            "time/samples_per_s": samples / (time.perf_counter() - t0),
        }
    )
    return metrics


def validation_losses(loss_fn, module: torch.nn.Module, batches, prepare=lambda b: b) -> dict:
    """``val/<term>`` averaged over fixed held-out ``batches`` (eval mode, no grad).

    Through a sharded (FSDP) loss every rank must call this (each layer's forward gathers its weights from all
    ranks); every rank scores the same whole batches, so the numbers are those DDP's rank 0 and one process get."""
    module.eval()
    with torch.no_grad():
        outs = [loss_fn(prepare(b)) for b in batches]
    module.train()
    if sharded(loss_fn):
        loss_fn.reshard()  # FSDP's root keeps its weights gathered after a forward that has no backward to free them
    return {f"val/{k}": sum(float(o[k]) for o in outs) / len(outs) for k in outs[0].keys()}


class WeightAverage:
    """An exponential moving average of a model's weights: a frozen copy of the model whose parameters follow the
    trained ones after every optimiser step, ``avg <- avg + (1 - d_t) * (w - avg)`` with the decay warmed up as
    ``d_t = min(decay, (1 + t) / (10 + t))`` at step ``t``, so the first steps do not keep the random initialisation
    and the sequence depends on the step alone (a resume goes on from the checkpointed copy). Buffers are copied,
    not averaged (they are running statistics already)."""

    NAME = "ema"  # the copy's model directory in a checkpoint

    def __init__(self, model: torch.nn.Module, decay: float):
        self.decay = decay
        self.module = copy.deepcopy(model).eval().requires_grad_(False)

    def decay_at(self, step: int) -> float:
        return min(self.decay, (1 + step) / (10 + step))

    @torch.no_grad()
    def update(self, model: torch.nn.Module, step: int) -> None:
        avg = [p for p in self.module.parameters() if p.is_floating_point()]
        new = [p.detach() for p in model.parameters() if p.is_floating_point()]
        torch._foreach_lerp_(avg, new, 1.0 - self.decay_at(step))
        for b_avg, b in zip(self.module.buffers(), model.buffers()):
            b_avg.copy_(b)

    @contextmanager
    def swapped_into(self, model: torch.nn.Module):
        """``model`` holds the averaged weights inside the block (validation, saving), its own again after it."""
        own = {k: v.detach().clone() for k, v in model.state_dict().items()}
        model.load_state_dict(self.module.state_dict())
        try:
            yield model
        finally:
            model.load_state_dict(own)


def _draw(stream):
    """``stream.sample()`` timed as the loop's ``sampling`` phase (the batch is the span's value)."""
    with span("sampling") as s:
        s.value = stream.sample()
    return s.value


@dataclass
class TrainLoop:
    """What :func:`fit` runs: one model trained by one loss on micro-batch ``streams``, in a run directory that
    :func:`open_run` opened. The stage builds it (its ``make_*`` calls) and customises the loop by hooks, each
    optional, as ``torchrl.trainers.Trainer``'s are registered at its steps:

    - ``prepare(batch)``: a drawn batch -> what the loss reads (device, augmentation); validation batches too
      (without augmentation: ``prepare(batch, train=False)``);
    - ``before_step(step)``: schedules set before the step (align's beta), returning metrics to log with it;
    - ``log_extra()``: metrics read at a logging step (pretrain's gates);
    - ``after_log(step)``: work after a logging step and before its checkpoint (align's closed-loop evaluation, so
      that a checkpoint at step k implies its evaluation is logged);
    - ``save(path)``: the model directory written after the last step (``<run>/model``), on rank 0 with the full
      weights.
    """

    stage: str
    cfg: TrainLoopConfig
    model: torch.nn.Module  # saved in checkpoints under ``model_name``
    model_name: str
    loss: torch.nn.Module  # the loss as built (validation; saving)
    train_loss: torch.nn.Module  # the same loss wrapped for DDP / FSDP (distributed.wrap)
    streams: list  # this rank's micro-batch sources (.sample())
    val_batches: list
    optimizer: torch.optim.Optimizer
    scheduler: object
    generators: dict[str, torch.Generator]
    run: object  # RunDir on rank 0, its path elsewhere
    start: int
    logger: object
    ranks: Ranks
    device: torch.device
    prepare: object = None
    before_step: object = None
    log_extra: object = None
    after_log: object = None
    save: object = None


def fit(loop: TrainLoop) -> dict:
    """Steps ``loop.start + 1 .. cfg.steps`` of ``loop`` (the one training loop of pretrain, align and the reference
    policy): sample, forward, backward, clip and step (:func:`train_step`), log every ``log_every`` steps with the
    held-out losses every ``val_every``, checkpoint every ``checkpoint_every`` and at the last step, then the model
    directory. The distributed rules live here once: under FSDP every rank takes part in validation, gathers and
    saves; otherwise rank 0 alone validates and writes. Returns the last logged metrics.

    Each phase of a step is a :func:`fvla_rl.spans.span` (``sampling``, ``train_step`` with its ``forward`` and
    ``grad_clip``, ``step_metrics``, ``validation``, ``log``, ``checkpoint``): what ``fvla bench pretrain`` times."""
    from tqdm.auto import tqdm

    cfg, ranks, device = loop.cfg, loop.ranks, loop.device
    prepare = loop.prepare or (lambda b, train=True: b.to(device))
    fsdp = distributed.sharded(loop.model)  # validation, gathers and saves are collective: every rank takes part
    if cfg.ema_decay and fsdp:
        raise ValueError(
            "ema_decay with parallel=fsdp is not supported (the average would need its own shards): "
            "use parallel=ddp or ema_decay=0"
        )
    ema = WeightAverage(loop.model, cfg.ema_decay) if cfg.ema_decay else None
    if ema is not None and loop.start:  # open_run resumed the model; the average goes on from its own copy
        ckpt = load_checkpoint(Path(getattr(loop.run, "path", loop.run)) / "checkpoints")
        load_weights(ema.module, ckpt.model_dir(WeightAverage.NAME))
    models = {loop.model_name: loop.model, **({WeightAverage.NAME: ema.module} if ema else {})}
    last_ckpt, final = (loop.start or None), {}

    def validate() -> dict:
        return validation_losses(
            loop.train_loss if fsdp else loop.loss, loop.model, loop.val_batches, lambda b: prepare(b, train=False)
        )

    bar = tqdm(
        total=cfg.steps,
        initial=loop.start,
        desc=f"{loop.stage} {cfg.name}",
        unit="step",
        disable=not (cfg.progress and ranks.main),
        dynamic_ncols=True,
    )
    t0, seen = time.perf_counter(), 0
    loop.model.train()
    try:
        for step in range(loop.start + 1, cfg.steps + 1):
            scheduled = loop.before_step(step) if loop.before_step else {}
            batches = [prepare(_draw(s)) for s in loop.streams]
            with span("train_step"):
                out, total, grad_norm = train_step(
                    loop.train_loss,
                    batches,
                    loop.optimizer,
                    loop.scheduler,
                    loop.model.parameters(),
                    cfg.grad_clip,
                    step,
                    last_ckpt,
                    ranks,
                    cfg.precision,
                    device,
                )
            if ema is not None:
                ema.update(loop.model, step)
            seen += cfg.batch_size
            if step % cfg.log_every == 0 or step == cfg.steps:
                with span("step_metrics"):
                    metrics = step_metrics(out, total, loop.optimizer, grad_norm, seen, t0)
                metrics = {
                    **distributed.mean_over_ranks(metrics, ranks),
                    **scheduled,
                    **mixture_metrics(loop.streams),
                    **(loop.log_extra() if loop.log_extra else {}),
                }
                if (ranks.main or fsdp) and (step % cfg.val_every == 0 or step == cfg.steps):
                    with span("validation"):
                        metrics.update(validate())
                        if ema is not None:
                            with ema.swapped_into(loop.model):
                                metrics.update({f"val_ema/{k[4:]}": v for k, v in validate().items()})
                with span("log"):
                    loop.logger.log(metrics, step)
                final = metrics
                bar.set_postfix(loss=f"{metrics['train/loss']:.4f}")
            if loop.after_log:
                loop.after_log(step)
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                with span("checkpoint"):
                    save_rank_checkpoint(loop.run, step, models, loop.optimizer, loop.scheduler, loop.generators, ranks)
                last_ckpt = step
            bar.update(1)
    finally:
        bar.close()
        loop.logger.close()
        if ranks.main:
            plot_metrics(loop.run.read_metrics(), loop.run.path / "plots")
    run_path = Path(cfg.run_root) / loop.stage / cfg.name
    with distributed.full_weights(loop.model, ranks):
        if ranks.main and loop.save:
            if ema is not None:
                loop.save(run_path / "model_raw")  # the last step's weights, beside the average that is the model
            with ema.swapped_into(loop.model) if ema is not None else nullcontext():
                loop.save(run_path / "model")
    if ranks.main:
        loop.run.close()
        print(
            f"{loop.stage} {run_path}: {cfg.steps} steps; "
            + ", ".join(f"{k} {v:.4f}" for k, v in final.items() if "loss" in k or k == "train/align_mse")
        )
    return final
