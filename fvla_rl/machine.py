"""What a result was computed on: the CPU (model, family, the kernels torch picks for it), torch's threads and version,
the GPU. Recorded beside every run's git revision (``machine.json``), in every evaluation's results.json, in the
tokenizer's report and in a store's collect provenance.

Why: CPU training with one torch thread is bit-for-bit deterministic on one machine type, but another CPU can take
other kernels (torch's ``cpu_capability``: AVX2 against AVX512), whose float rounding differs; over thousands of
steps a student can then end elsewhere, as another training seed would (docs/stack.md "Determinism across machines").
Without this record a changed number cannot be told apart from a changed machine."""

from __future__ import annotations

import os
import platform
from functools import lru_cache


@lru_cache(maxsize=1)
def _cpu() -> dict:
    info = {"cpu": platform.processor() or platform.machine(), "cpu_family": None, "cpu_model": None}
    try:
        with open("/proc/cpuinfo") as f:
            lines = f.read().split("\n\n")[0].splitlines()
    except OSError:
        return info
    fields = {k.strip(): v.strip() for k, v in (line.split(":", 1) for line in lines if ":" in line)}
    info["cpu"] = fields.get("model name", info["cpu"])
    for name, key in (("cpu_family", "cpu family"), ("cpu_model", "model")):
        if fields.get(key, "").isdigit():
            info[name] = int(fields[key])
    return info


def machine_info() -> dict:
    """``{"cpu", "cpu_family", "cpu_model", "cpu_capability", "cpus", "torch", "torch_threads", "cuda"}``: the CPU's
    name and family / model numbers (``/proc/cpuinfo``; None where absent), the SIMD level torch's kernels dispatch
    to, the logical CPU count, torch's version and intra-op threads now, the CUDA device's name (None without one)."""
    import torch

    cuda = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    return {
        **_cpu(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "cuda": cuda,
    }
