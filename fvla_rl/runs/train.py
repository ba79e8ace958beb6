"""The pieces every training stage's loop is made of (the loop itself stays in the stage, readable top to
bottom): the shared config fields, device / thread setup, resume from a run directory, bf16 autocast on
CUDA, one optimiser step with the NaN check and gradient clipping, the logged metrics of a step,
validation losses."""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass

import torch


@dataclass
class TrainLoopConfig:
    """Config fields shared by the training stages (each stage's config extends it)."""

    store: str = "data/store"
    name: str = "default"  # the run directory is <run_root>/<stage>/<name>
    run_root: str = "runs"
    experiment: str = "default"  # the wandb group
    steps: int = 300
    batch_size: int = 32
    lr: float = 3e-4
    weight_decay: float = 0.01
    warmup_steps: int = 30
    min_lr_ratio: float = 0.1
    grad_clip: float = 1.0
    norm_mode: str = "quantile"  # quantile (q01/q99 -> [-1, 1]) | mean_std
    holdout_fraction: float = 0.1
    val_every: int = 50
    val_batches: int = 4
    checkpoint_every: int = 100
    log_every: int = 10
    seed: int = 0
    threads: int = 1  # torch intra-op threads on CPU (0: torch's default); 1 is fastest on a shared 2-core machine
    device: str = "auto"
    logger: str = "wandb"  # wandb (offline) | csv | none
    wandb_mode: str = "offline"
    progress: bool = True

    def __post_init__(self):
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError("steps and batch_size must be >= 1")
        if min(self.checkpoint_every, self.val_every, self.log_every) < 1:
            raise ValueError("checkpoint_every, val_every and log_every must be >= 1")


def setup_device(cfg: TrainLoopConfig) -> torch.device:
    """The device (``auto``: CUDA when present), one torch thread per ``cfg.threads`` on the CPU, and the seed
    of model initialisation (a resume restores the RNG state instead)."""
    auto = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(auto if cfg.device == "auto" else cfg.device)
    if device.type == "cpu" and cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    return device


def autocast(device: torch.device):
    """bf16 autocast of the forward pass on CUDA (the paper's training precision; bf16 needs no loss scaling);
    full precision on the CPU, where bf16 matmuls are slower."""
    if device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def resume(run, models: dict, optimizer, scheduler, generators: dict) -> int:
    """Load the run's last checkpoint into ``models`` / optimizer / scheduler / generators: the step to go on from."""
    from fvla_rl.models.checkpoint import load_weights
    from fvla_rl.runs.checkpoint import load_checkpoint

    ckpt = load_checkpoint(run.checkpoints)
    if ckpt is None:
        return 0
    for name, module in models.items():
        load_weights(module, ckpt.model_dir(name))
    ckpt.restore(optimizer, scheduler, generators)
    run.truncate_metrics(ckpt.step)
    print(f"resuming {run.path} from step {ckpt.step}")
    return ckpt.step


def optimizer_step(out, optimizer, scheduler, params, grad_clip: float, step: int, last_checkpoint: int | None):
    """Sum the ``loss_*`` terms of ``out``, stop on a non-finite one, backward, clip, step: ``(total, grad_norm)``."""
    from fvla_rl.runs.checkpoint import check_finite

    losses = {k: v for k, v in out.items() if k.startswith("loss_")}
    check_finite(losses, step, last_checkpoint)
    total = sum(losses.values())
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(params, grad_clip)
    optimizer.step()
    scheduler.step()
    return total.detach(), grad_norm


def step_metrics(out, total, optimizer, grad_norm, samples: int, t0: float) -> dict:
    """``train/<term>`` of every loss output, ``train/loss``, ``train/lr``, ``train/grad_norm``, ``time/samples_per_s``."""
    metrics = {f"train/{k}": float(v.detach()) for k, v in out.items()}
    metrics.update({"train/loss": float(total), "train/lr": optimizer.param_groups[0]["lr"], "train/grad_norm": float(grad_norm),
                    "time/samples_per_s": samples / (time.perf_counter() - t0)})
    return metrics


def validation_losses(loss_fn, module: torch.nn.Module, batches, prepare=lambda b: b) -> dict:
    """``val/<term>`` averaged over fixed held-out ``batches`` (eval mode, no grad)."""
    module.eval()
    with torch.no_grad():
        outs = [loss_fn(prepare(b)) for b in batches]
    module.train()
    return {f"val/{k}": sum(float(o[k]) for o in outs) / len(outs) for k in outs[0].keys()}
