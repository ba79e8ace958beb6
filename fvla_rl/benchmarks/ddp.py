"""Multi-worker benchmarks (docs/benchmarks.md "DDP and sweeps"), each ratio measured in one run:

- DDP: the pretrain stage under ``launchers/train.sh`` with 2 processes vs 1, the same per-process batch and one
  thread each (global samples/s from the runs' ``metrics.jsonl``), and the all-reduce share of a 2-process step
  (gloo all-reduce of the model's gradient size, timed in the same 2 processes, over the step time).
- Sweeps: 2 pretrain trials through Hydra's Ray launcher (in parallel) vs the basic launcher (one after the other).

    python -m fvla_rl.benchmarks.ddp --store STORE [--steps 60] [--batch 16] [--quick]   # or: fvla bench ddp ...

STORE must have a latent cache (``fvla tokenizer store=STORE``); the pipeline's store is a good one.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from fvla_rl.benchmarks.common import print_table

REPO = Path(__file__).resolve().parents[2]


def _env() -> dict:
    return {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "FVLA_PYTHON": sys.executable,
        "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])),
    }


def _common(store: str, steps: int, horizon: int) -> list[str]:
    # no checkpoint or validation inside the timed steps (the last step's are after the last log)
    return [
        f"store={store}",
        f"steps={steps}",
        f"horizon={horizon}",
        "logger=none",
        "progress=false",
        "threads=1",
        f"checkpoint_every={steps}",
        f"val_every={steps}",
        f"log_every={steps // 2}",
        "val_batches=1",
        "warmup_steps=1",
    ]


def ddp_samples_per_s(store: str, nproc: int, batch: int, steps: int, horizon: int, root: Path) -> float:
    """Global samples/s over the second half of the run (past start-up), ``batch`` windows per process."""
    cmd = [
        "bash",
        str(REPO / "launchers" / "train.sh"),
        str(nproc),
        "pretrain",
        *_common(store, steps, horizon),
        f"batch_size={batch * nproc}",
        f"run_root={root}",
        f"name=n{nproc}",
        f"hydra.run.dir={root}/hydra{nproc}",
    ]
    out = subprocess.run(cmd, env=_env(), capture_output=True, text=True)
    if out.returncode:
        raise RuntimeError(out.stderr[-3000:])
    rows = [json.loads(l) for l in (root / "pretrain" / f"n{nproc}" / "metrics.jsonl").read_text().splitlines()]
    half, last = rows[0], rows[-1]
    # samples_per_s is cumulative from the loop's start: take the rate between the two logged steps
    t_half = half["step"] * batch * nproc / half["time/samples_per_s"]
    t_last = last["step"] * batch * nproc / last["time/samples_per_s"]
    return (last["step"] - half["step"]) * batch * nproc / (t_last - t_half)


def allreduce_seconds(numel: int, repeats: int) -> float:
    """Under torchrun: the mean seconds of one gloo all-reduce of ``numel`` floats (rank 0 prints it)."""
    import torch
    import torch.distributed as dist

    dist.init_process_group("gloo")
    x = torch.randn(numel)
    for _ in range(3):
        dist.all_reduce(x)
    dist.barrier()
    t0 = time.perf_counter()
    for _ in range(repeats):
        dist.all_reduce(x)
    dt = (time.perf_counter() - t0) / repeats
    if dist.get_rank() == 0:
        print(json.dumps({"allreduce_s": dt}))
    dist.destroy_process_group()
    return dt


def _model_numel(store: str, horizon: int) -> int:
    from fvla_rl.data.clips import frame_offsets
    from fvla_rl.data.store import EpisodeStore
    from fvla_rl.models import presets
    from fvla_rl.models.gating import TokenLayout

    meta = EpisodeStore.open(store).meta
    layout = TokenLayout.from_clip(len(frame_offsets(horizon, None)), meta.resolution)
    return sum(p.numel() for p in presets.build_jvpm(presets.get_preset("cpu"), layout=layout).parameters())


def sweep_seconds(store: str, steps: int, horizon: int, launcher: str, root: Path) -> float:
    extra = (
        ["hydra/launcher=ray", "+hydra.launcher.ray.init.num_cpus=2", "+hydra.launcher.ray.remote.num_cpus=1"]
        if launcher == "ray"
        else []
    )
    cmd = [
        sys.executable,
        "-m",
        "fvla_rl.stages.pretrain",
        "-m",
        *_common(store, steps, horizon),
        "batch_size=16",
        "recon_weight=0.5,1.5",
        f"run_root={root}",
        "name=trial_${hydra:job.num}",
        f"hydra.sweep.dir={root}/hydra",
        *extra,
    ]
    t0 = time.perf_counter()
    out = subprocess.run(cmd, env=_env(), capture_output=True, text=True)
    if out.returncode:
        raise RuntimeError(out.stderr[-3000:])
    return time.perf_counter() - t0


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--store", help="a store with a latent cache")
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--batch", type=int, default=16, help="windows per process")
    p.add_argument("--horizon", type=int, default=17, help="clip horizon of the store's latent cache")
    p.add_argument("--quick", action="store_true", help="a smoke run (10 steps)")
    p.add_argument("--allreduce", type=int, help=argparse.SUPPRESS)  # internal: run under torchrun
    a = p.parse_args(argv)
    if a.allreduce:
        allreduce_seconds(a.allreduce, 20)
        return
    if not a.store:
        p.error("--store STORE is required (a store with a latent cache, e.g. runs/pipeline/store)")
    steps = 10 if a.quick else a.steps
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        one = ddp_samples_per_s(a.store, 1, a.batch, steps, a.horizon, root)
        two = ddp_samples_per_s(a.store, 2, a.batch, steps, a.horizon, root)
        numel = _model_numel(a.store, a.horizon)
        ar = subprocess.run(
            [
                sys.executable,
                "-m",
                "torch.distributed.run",
                "--standalone",
                "--nproc-per-node=2",
                "-m",
                "fvla_rl.benchmarks.ddp",
                "--allreduce",
                str(numel),
            ],
            env=_env(),
            capture_output=True,
            text=True,
        )
        if ar.returncode:
            raise RuntimeError(ar.stderr[-3000:])
        allreduce = json.loads(ar.stdout.strip().splitlines()[-1])["allreduce_s"]
        step_two = 2 * a.batch / two  # seconds per 2-process step
        seq = sweep_seconds(a.store, steps, a.horizon, "basic", root / "basic")
        par = sweep_seconds(a.store, steps, a.horizon, "ray", root / "ray")
    print_table(
        (
            f"DDP and sweeps ({steps} steps, {a.batch} windows per process, cpu preset, one thread each; "
            f"load {os.getloadavg()[0]:.1f})"
        ),
        [
            ("pretrain, 1 process", one, "samples/s"),
            ("pretrain, 2 processes (DDP, gloo)", two, "samples/s"),
            ("ratio 2 / 1 (goal >= 1.6)", two / one, "x"),
            ("gloo all-reduce of the gradients", allreduce * 1e3, f"ms ({numel / 1e6:.2f} M floats)"),
            ("all-reduce share of a 2-process step", 100 * allreduce / step_two, "%"),
            ("sweep of 2 trials, basic launcher (sequential)", seq, "s"),
            ("sweep of 2 trials, Ray launcher (parallel)", par, "s"),
            ("wall-clock ratio sequential / Ray", seq / par, "x"),
        ],
    )


if __name__ == "__main__":
    main()
