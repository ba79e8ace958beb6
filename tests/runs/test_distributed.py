"""Data-parallel training (fvla_rl/runs/distributed.py) through launchers/train.sh: 2 gloo processes train with the
losses of one process that accumulates the same 2 micro-batches, and a DDP run killed after a checkpoint resumes
with the uninterrupted run's losses."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from fvla_rl.runs.distributed import Ranks, micro_batch_size, stream_seeds
from fvla_rl.stages.pretrain import pretrain
from tests.stages.test_align_stage import teacher  # noqa: F401  (a small pretrained teacher)
from tests.stages.test_pretrain_stage import cfg, losses, store  # noqa: F401  (the module's small store fixture)

REPO = Path(__file__).resolve().parents[2]
ARGS = ["horizon=5", "batch_size=4", "warmup_steps=2", "val_every=4", "val_batches=1", "checkpoint_every=4", "log_every=2",
        "logger=none", "progress=false", "threads=1"]


def test_the_global_batch_splits_over_ranks_and_micro_batches_or_says_what_divides_it():
    assert micro_batch_size(32, Ranks(0, 2), 2) == 8
    with pytest.raises(ValueError, match="multiple of 4"):
        micro_batch_size(6, Ranks(1, 2), 2)
    # stream 0 is the single-process sampler; every (rank, micro-batch) has its own stream
    assert stream_seeds(7, Ranks(), 1) == [7]
    seeds = stream_seeds(7, Ranks(0, 2), 2) + stream_seeds(7, Ranks(1, 2), 2)
    assert seeds[0] == 7 and len(set(seeds)) == 4 and stream_seeds(7, Ranks(), 2) == seeds[:2]


def launch(nproc, store, run_root, *extra, stage="pretrain", **popen):
    cmd = ["bash", str(REPO / "launchers" / "train.sh"), str(nproc), stage, f"store={store}", f"run_root={run_root}",
           f"hydra.run.dir={run_root}/hydra", *ARGS, *extra]
    env = {**os.environ, "FVLA_PYTHON": sys.executable, "PYTHONPATH": str(REPO)}
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **popen)


@pytest.mark.slow  # two torchrun jobs of 2 processes (~40 s)
def test_two_ranks_train_with_the_losses_of_one_process_accumulating_the_same_micro_batches(store, tmp_path):
    # the OFT head's L1 and the reconstruction MSE are deterministic: the only difference is where the sums happen
    single = pretrain(cfg(store, tmp_path / "one", steps=8, head="oft", grad_accum=2))
    proc = launch(2, store, tmp_path / "two", "steps=8", "head=oft")
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-3000:]
    two = tmp_path / "two" / "pretrain" / "default"
    rows_one = [json.loads(l) for l in (single.run_dir / "metrics.jsonl").read_text().splitlines()]
    rows_two = [json.loads(l) for l in (two / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows_one] == [r["step"] for r in rows_two] == [2, 4, 6, 8]
    for a, b in zip(rows_one, rows_two):
        for key in ("train/loss", "train/loss_action", "train/loss_recon", "train/grad_norm", "val/loss_action"):
            if key in a:
                assert b[key] == pytest.approx(a[key], rel=1e-4, abs=1e-6), (a["step"], key)
    assert (two / "model" / "config.json").exists()


@pytest.mark.slow  # three torchrun jobs of 2 processes and a SIGKILL (~60 s)
def test_a_ddp_run_killed_after_a_checkpoint_resumes_with_the_same_losses(store, tmp_path):
    straight = launch(2, store, tmp_path / "a", "steps=12")
    assert straight.wait(timeout=600) == 0, straight.stderr.read()[-3000:]
    want = losses(tmp_path / "a" / "pretrain" / "default")

    run_dir = tmp_path / "b" / "pretrain" / "default"
    proc = launch(2, store, tmp_path / "b", "steps=12")
    deadline = time.time() + 300
    while time.time() < deadline and not (run_dir / "checkpoints" / "latest.json").exists():
        time.sleep(0.05)
    # torchrun and both ranks (which torchrun starts in sessions of their own), after the first checkpoint
    tree = psutil.Process(proc.pid).children(recursive=True) + [psutil.Process(proc.pid)]
    for p in tree:
        p.send_signal(signal.SIGKILL)
    proc.wait()
    psutil.wait_procs(tree, timeout=30)
    killed_at = json.loads((run_dir / "checkpoints" / "latest.json").read_text())["step"]
    again = launch(2, store, tmp_path / "b", "steps=12")
    out, err = again.communicate(timeout=600)
    assert again.returncode == 0, err[-3000:]
    assert killed_at < 12 and f"resuming {run_dir} from step {killed_at}" in out
    assert losses(run_dir) == want


@pytest.mark.slow  # two torchrun jobs of 2 processes with the tiny Qwen3-VL student (~60 s)
def test_align_trains_under_ddp_with_the_cached_teacher_and_as_the_baseline(store, teacher, tmp_path):  # noqa: F811
    for name, extra in (("jvpm", [f"teacher={teacher}"]), ("base", ["align_weight=0"])):
        proc = launch(2, store, tmp_path, "steps=4", f"name={name}", *extra, stage="align")
        out, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, err[-3000:]
        rows = [json.loads(l) for l in (tmp_path / "align" / name / "metrics.jsonl").read_text().splitlines()]
        assert [r["step"] for r in rows] == [2, 4] and all(r["train/loss"] > 0 for r in rows)
        assert (rows[-1]["train/loss_align"] > 0) == (name == "jvpm")
        assert (tmp_path / "align" / name / "model" / "config.json").exists()


@pytest.mark.slow  # a private Ray with 2 Ray Train workers, then closed-loop episodes of the result (~2 min)
def test_ray_train_runs_align_on_two_workers_and_evaluate_loads_its_model(store, teacher, tmp_path):  # noqa: F811
    from fvla_rl.stages.align import align
    from fvla_rl.stages.evaluate import EvaluateConfig, evaluate
    from tests.stages.test_align_stage import cfg as align_cfg

    res = align(align_cfg(store, teacher, tmp_path, steps=4, batch_size=4, log_every=2, ray_workers=2))
    rows = [json.loads(l) for l in (res.run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [2, 4] and res.final["train/loss"] == rows[-1]["train/loss"]
    assert json.loads((res.run_dir / "checkpoints" / "latest.json").read_text())["step"] == 4
    out = evaluate(EvaluateConfig(policy=str(res.model_dir), store=str(store), tasks=["PickCube"], episodes_per_task=1,
                                  max_steps=8, workers=0, videos_per_task=0, run_root=str(tmp_path), progress=False))
    assert out["overall"]["episodes"] == 1
