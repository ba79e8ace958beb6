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

``parallel=fsdp`` shards instead of replicating (FSDP2, ``torch.distributed.fsdp.fully_shard``): each rank holds
1/world of every parameter, gradient and AdamW state; a block's weights are all-gathered just before its forward
(and again for its backward) and its gradients reduce-scattered after. Batches, streams, logging and resume are
those of DDP. Saving gathers the full weights and optimiser state to rank 0's CPU (every rank takes part), which
writes the usual model directory and checkpoint; validation runs on every rank (its forward is collective), each
scoring the same held-out batches. On CUDA with bf16 the blocks compute in bf16 and reduce gradients in fp32
(docs/distributed.md).
"""

from __future__ import annotations

import os
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass

import torch

PARALLEL = ("ddp", "fsdp")  # the `parallel` choices of a multi-rank job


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
        raise ValueError(
            f"batch_size {global_batch} must be divisible by world size x grad_accum = {ranks.world} x {grad_accum}: "
            f"use a batch_size that is a multiple of {parts}"
        )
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


class _ShardedLoss(torch.nn.Module):
    """FSDP's root: it owns ``model`` (whose parameters are every trained one) and calls ``loss``, which FSDP must
    not walk: a TorchRL loss module's ``named_parameters`` takes none of the arguments FSDP passes, and a frozen
    teacher or tokenizer inside it is better left whole on every rank than gathered at every step."""

    def __init__(self, loss: torch.nn.Module, model: torch.nn.Module):
        super().__init__()
        self.model = model
        object.__setattr__(self, "_loss", loss)  # not a submodule

    def forward(self, batch) -> dict:
        return dict(self._loss(batch).items())


def wrap(
    loss: torch.nn.Module,
    ranks: Ranks,
    parallel: str = "ddp",
    model: torch.nn.Module | None = None,
    bf16: bool = False,
    units: tuple[type[torch.nn.Module], ...] = (),
) -> torch.nn.Module:
    """The loss module to train through: itself in one process; with several ranks in DistributedDataParallel
    (``parallel="ddp"``) or sharded by FSDP2 (``"fsdp"``: ``model``, which holds every trained parameter of the loss,
    block by block (:func:`shard_units` of ``units``, the stage's :data:`fvla_rl.models.sharding.FSDP_UNITS`), then
    the rest of it as the root; ``bf16``: compute in bf16, reduce gradients in fp32).

    DDP's ``find_unused_parameters``: parts of a model may not take part in a loss (a VLM's unused output head, a
    frozen teacher has no gradients anyway); buffers are constants here (normaliser statistics), not broadcast."""
    if not ranks.active:
        return loss
    if parallel == "fsdp":
        from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard

        mp = (
            MixedPrecisionPolicy(param_dtype=torch.bfloat16, reduce_dtype=torch.float32)
            if bf16
            else MixedPrecisionPolicy()
        )
        if model is None:
            raise ValueError("parallel='fsdp' needs the model whose parameters the loss trains (wrap(..., model=...))")
        for unit in shard_units(model, units):
            fully_shard(unit, mp_policy=mp)
        return fully_shard(_ShardedLoss(loss, model), mp_policy=mp)
    if parallel != "ddp":
        raise ValueError(f"parallel must be one of {PARALLEL}, got {parallel!r}")
    from torch.nn.parallel import DistributedDataParallel

    device_ids = [ranks.local_rank] if next(loss.parameters()).device.type == "cuda" else None
    return DistributedDataParallel(
        _Outputs(loss), device_ids=device_ids, find_unused_parameters=True, broadcast_buffers=False
    )


def shard_units(model: torch.nn.Module, units: tuple[type[torch.nn.Module], ...] = ()) -> list[torch.nn.Module]:
    """The blocks FSDP gathers one at a time, innermost first: the Transformer blocks a Hugging Face model names in
    ``_no_split_modules`` (Qwen3-VL's decoder layers and vision blocks) and every submodule of one of the classes
    ``units`` (the stages pass :data:`fvla_rl.models.sharding.FSDP_UNITS`: our Transformer layers, cross-attention
    and DiT blocks, the student's VLM backbone and its adapter; why those: that module's docstring). The root keeps
    what is left (the action head, the gates, positions). Passed in, so that this runner imports no model class."""
    hf_blocks = {name for m in model.modules() for name in (getattr(m, "_no_split_modules", None) or [])}
    found = [m for m in model.modules() if (type(m).__name__ in hf_blocks or isinstance(m, units)) and m is not model]
    return found[::-1]  # inner blocks first: a block sharded after its parent would find its parameters taken


def sharded(module: torch.nn.Module) -> bool:
    """Whether ``module``'s parameters are FSDP shards (DTensors): then its state and forward are collective."""
    from torch.distributed.tensor import DTensor

    return any(isinstance(p, DTensor) for p in module.parameters())


def full_tensor(t: torch.Tensor) -> torch.Tensor:
    """A plain tensor of ``t``, gathered if it is a shard (collective then: every rank calls it)."""
    from torch.distributed.tensor import DTensor

    return t.full_tensor() if isinstance(t, DTensor) else t


def _full_options(**kw):
    from torch.distributed.checkpoint.state_dict import StateDictOptions

    return StateDictOptions(full_state_dict=True, **kw)


@contextmanager
def full_weights(model: torch.nn.Module, ranks: Ranks):
    """Inside, rank 0's ``model.state_dict()`` holds the full weights (gathered to its CPU) of a sharded model, so
    its ``save_pretrained`` writes the usual model directory. Every rank must enter (the gather is collective);
    a model that is not sharded is left as it is."""
    if not sharded(model):
        yield
        return
    from torch.distributed.checkpoint.state_dict import get_model_state_dict

    full = get_model_state_dict(model, options=_full_options(cpu_offload=True))  # {} on ranks > 0
    # a gathered tensor can be a view into a padded all-gather buffer, which safetensors refuses to write
    full = {
        k: v.clone() if v.untyped_storage().nbytes() != v.numel() * v.element_size() else v for k, v in full.items()
    }
    for names in _tied(model):  # one tensor again, so that the file stores it once, as an unsharded model's would
        full.update({n: full[names[0]] for n in names[1:] if names[0] in full})
    if not ranks.main:
        yield
        return
    handle = model.register_state_dict_post_hook(lambda m, sd, prefix, meta: sd.update(full) if prefix == "" else None)
    try:
        yield
    finally:
        handle.remove()


def full_optimizer_state(model: torch.nn.Module, optimizer) -> dict:
    """The whole optimiser state of a sharded ``model`` on rank 0's CPU, keyed by parameter name (collective)."""
    from torch.distributed.checkpoint.state_dict import get_optimizer_state_dict

    return get_optimizer_state_dict(model, optimizer, options=_full_options(cpu_offload=True))


def load_full_state(model: torch.nn.Module, weights: dict, optimizer=None, optimizer_state: dict | None = None) -> None:
    """Every rank takes its shards of full ``weights`` (and of :func:`full_optimizer_state`'s ``optimizer_state``).

    A model directory stores one of each pair of tied tensors (a VLM's embedding and output head); the other
    name gets the same tensor."""
    from torch.distributed.checkpoint.state_dict import set_model_state_dict, set_optimizer_state_dict

    weights = dict(weights)
    for names in _tied(model):
        have = next((n for n in names if n in weights), None)
        weights.update({n: weights[have] for n in names if have is not None and n not in weights})
    set_model_state_dict(model, weights, options=_full_options())
    if optimizer is not None:
        set_optimizer_state_dict(model, optimizer, optimizer_state, options=_full_options())


def _tied(model: torch.nn.Module) -> list[list[str]]:
    """The names of each parameter that the model holds under several names (tied weights)."""
    names: dict[int, list[str]] = {}
    for name, p in model.named_parameters(remove_duplicate=False):
        names.setdefault(id(p), []).append(name)
    return [n for n in names.values() if len(n) > 1]


def no_sync(module: torch.nn.Module, last: bool):
    """Skip the gradient all-reduce (DDP) or reduce-scatter (FSDP) for every micro-batch but the last
    (gradient accumulation)."""
    if last:
        return nullcontext()
    if hasattr(module, "no_sync"):
        return module.no_sync()
    if hasattr(module, "set_requires_gradient_sync"):
        return _fsdp_no_sync(module)
    return nullcontext()


@contextmanager
def _fsdp_no_sync(module):
    module.set_requires_gradient_sync(False)
    try:
        yield
    finally:
        module.set_requires_gradient_sync(True)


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
