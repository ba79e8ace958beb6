"""Shared helpers of the benchmark scripts: the printed table, timing a call, the bare training step
(forward under the stages' autocast, backward, optimizer step: what `fvla bench model` and `fvla bench
pretrain` time), FLOP counting and the plain-matmul reference of the MFU figures."""

from __future__ import annotations

import time

import torch

from fvla_rl.runs.train import autocast


def print_table(title: str, rows: list[tuple[str, float, str]]) -> None:
    """rows: (name, value, unit); printed as a markdown table."""
    print(f"\n{title}\n")
    print("| measurement | value |\n| --- | --- |")
    for name, value, unit in rows:
        print(f"| {name} | {value:,.2f} {unit} |")


def _sync(device: torch.device | None) -> None:
    if device is not None and device.type == "cuda":
        torch.cuda.synchronize(device)


def time_call(fn, repeats: int, warmup: int = 1, device: torch.device | None = None) -> float:
    """Mean seconds per call of ``fn`` after ``warmup`` untimed calls (CUDA work is waited for)."""
    for _ in range(warmup):
        fn()
    _sync(device)
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    _sync(device)
    return (time.perf_counter() - t0) / repeats


def bare_step(loss_fn, optimizer, batch, device: torch.device = torch.device("cpu")) -> None:
    """One training step and nothing else: forward, sum of the ``loss_*`` terms, backward, optimizer step."""
    with autocast("auto", device):
        out = loss_fn(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    optimizer.step()


def count_flops(fn) -> int:
    """FLOPs of one call of ``fn`` as torch's FlopCounterMode counts them (matmuls, convolutions, attention;
    forward and backward)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def matmul_flops_per_s(m: int, k: int, n: int, device: torch.device, seconds: float = 1.0) -> float:
    """FLOP/s of a plain ``[m, k] @ [k, n]`` matmul (bf16 on CUDA, fp32 on the CPU), timed for about ``seconds``."""
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    g = torch.Generator(device=device).manual_seed(0)
    a = torch.randn(m, k, device=device, dtype=dtype, generator=g)
    b = torch.randn(k, n, device=device, dtype=dtype, generator=g)
    once = time_call(lambda: a @ b, repeats=3, device=device)
    reps = max(3, int(seconds / max(once, 1e-6)))
    return 2 * m * k * n / time_call(lambda: a @ b, repeats=reps, warmup=0, device=device)
