"""Data-parallel training: one process per rank under ``torchrun`` (DDP), gloo on the CPU, NCCL on CUDA.

    launchers/train.sh 2 pretrain store=data/store batch_size=32      # 2 ranks of 16 windows each

Outside torchrun (no ``WORLD_SIZE`` in the environment) everything here is a no-op and a stage runs as one
process, exactly as before. Under torchrun:

- ``batch_size`` is the global batch: each rank draws ``batch_size / (world * grad_accum)`` windows per
  micro-batch. Batches come from *streams*: stream ``k = rank * grad_accum + j`` (micro-batch ``j`` of rank
  ``rank``) has its own ``torch.Generator`` seeded from ``(seed, k)``, stream 0 being the single-process
  sampler. So 2 ranks x 1 micro-batch draw exactly the windows of 1 rank x 2 micro-batches, and a
  deterministic loss gives the same losses both ways (tests/runs/test_distributed.py).
- The loss module is wrapped in ``DistributedDataParallel`` (it holds every trained parameter), which averages
  the gradients over ranks during the last micro-batch's backward pass.
- Only rank 0 owns the run directory: it logs, validates, plots and writes checkpoints; the other ranks read
  the checkpoint to resume. A checkpoint carries every rank's RNG and sampler state, so a resumed DDP run
  repeats the uninterrupted one.
- A non-finite loss on any rank stops every rank (the check is all-reduced), so no rank hangs in a collective.
"""

from __future__ import annotations

import os
from contextlib import nullcontext
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Ranks:
    """Where this process stands in a data-parallel job (``Ranks()``: the single process)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world > 1


def init_ranks(device: torch.device) -> tuple[Ranks, torch.device]:
    """Join the torchrun job (or the Ray Train worker group) this process was started in, if any:
    ``(ranks, the rank's device)``."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():  # a Ray Train worker: Ray Train made the process group
        rank, world = dist.get_rank(), dist.get_world_size()
        local = int(os.environ.get("LOCAL_RANK", "0"))
        if device.type == "cuda":
            device = torch.device("cuda", local)
            torch.cuda.set_device(device)
        return Ranks(rank, world, local), device
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return Ranks(), device
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if device.type == "cuda":
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return Ranks(rank, world, local), device


def micro_batch_size(global_batch: int, ranks: Ranks, grad_accum: int) -> int:
    parts = ranks.world * grad_accum
    if global_batch % parts:
        raise ValueError(f"batch_size {global_batch} must be divisible by world size x grad_accum = {ranks.world} x {grad_accum}: "
                         f"use a batch_size that is a multiple of {parts}")
    return global_batch // parts


def stream_seeds(seed: int, ranks: Ranks, grad_accum: int) -> list[int]:
    """The sampler seeds of this rank's micro-batch streams (stream 0 is the single-process sampler's)."""
    return [seed + 1_000_003 * (ranks.rank * grad_accum + j) for j in range(grad_accum)]


class _Outputs(torch.nn.Module):
    """A loss module whose forward returns a plain dict: DDP finds the tensors of a dict (not of a TensorDict)
    to know which parameters took part in the step."""

    def __init__(self, loss: torch.nn.Module):
        super().__init__()
        self.loss = loss

    def forward(self, batch) -> dict:
        return dict(self.loss(batch).items())


def wrap(loss: torch.nn.Module, ranks: Ranks) -> torch.nn.Module:
    """The loss module to train through: in DistributedDataParallel when the job has several ranks.

    ``find_unused_parameters``: parts of a model may not take part in a loss (a VLM's unused output head, a
    frozen teacher has no gradients anyway); buffers are constants here (normaliser statistics), not broadcast."""
    if not ranks.active:
        return loss
    from torch.nn.parallel import DistributedDataParallel

    device_ids = [ranks.local_rank] if next(loss.parameters()).device.type == "cuda" else None
    return DistributedDataParallel(_Outputs(loss), device_ids=device_ids, find_unused_parameters=True, broadcast_buffers=False)


def no_sync(module: torch.nn.Module, last: bool):
    """Skip DDP's gradient all-reduce for every micro-batch but the last (gradient accumulation)."""
    return module.no_sync() if hasattr(module, "no_sync") and not last else nullcontext()


def any_rank(flag: bool, ranks: Ranks) -> bool:
    """True if ``flag`` is true on any rank (one all-reduce)."""
    if not ranks.active:
        return flag
    import torch.distributed as dist

    t = torch.tensor([float(flag)])
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item())


def mean_over_ranks(values: dict[str, float], ranks: Ranks) -> dict[str, float]:
    """Each value averaged over the ranks (what the global batch's loss is: ranks' shards are equal)."""
    if not ranks.active or not values:
        return values
    import torch.distributed as dist

    names = sorted(values)
    t = torch.tensor([float(values[k]) for k in names], dtype=torch.float64)
    dist.all_reduce(t)
    return {k: float(v) / ranks.world for k, v in zip(names, t)}


def gather(obj, ranks: Ranks) -> list:
    """``obj`` of every rank, in rank order (on every rank)."""
    if not ranks.active:
        return [obj]
    import torch.distributed as dist

    out = [None] * ranks.world
    dist.all_gather_object(out, obj)
    return out


def barrier(ranks: Ranks) -> None:
    if ranks.active:
        import torch.distributed as dist

        dist.barrier()


def shutdown(ranks: Ranks) -> None:
    if ranks.active:
        import torch.distributed as dist

        if dist.is_initialized():
            dist.destroy_process_group()
