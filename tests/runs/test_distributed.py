"""Data-parallel training (fvla_rl/runs/distributed.py) through launchers/train.sh: 2 gloo processes train with the
losses of one process that accumulates the same 2 micro-batches, and a DDP run killed after a checkpoint resumes
with the uninterrupted run's losses. FSDP2 (parallel=fsdp) runs on gloo too: it trains with DDP's losses, saves the
model DDP saves and resumes exactly; its bf16 mixed precision needs CUDA (a gpu-marked test)."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from fvla_rl.runs.distributed import Ranks, micro_batch_size, shard_units, stream_seeds
from fvla_rl.stages.pretrain import pretrain
from tests.stages.test_align_stage import teacher  # noqa: F401  (a small pretrained teacher)
from tests.stages.test_pretrain_stage import cfg, losses, store  # noqa: F401  (the module's small store fixture)

REPO = Path(__file__).resolve().parents[2]
ARGS = [
    "horizon=5",
    "batch_size=4",
    "warmup_steps=2",
    "val_every=4",
    "val_batches=1",
    "checkpoint_every=4",
    "log_every=2",
    "logger=none",
    "progress=false",
    "threads=1",
]


def test_the_global_batch_splits_over_ranks_and_micro_batches_or_says_what_divides_it():
    assert micro_batch_size(32, Ranks(0, 2), 2) == 8
    with pytest.raises(ValueError, match="multiple of 4"):
        micro_batch_size(6, Ranks(1, 2), 2)
    # stream 0 is the single-process sampler; every (rank, micro-batch) has its own stream
    assert stream_seeds(7, Ranks(), 1) == [7]
    seeds = stream_seeds(7, Ranks(0, 2), 2) + stream_seeds(7, Ranks(1, 2), 2)
    assert seeds[0] == 7 and len(set(seeds)) == 4 and stream_seeds(7, Ranks(), 2) == seeds[:2]


def launch(nproc, store, run_root, *extra, stage="pretrain", **popen):
    cmd = [
        "bash",
        str(REPO / "launchers" / "train.sh"),
        str(nproc),
        stage,
        f"store={store}",
        f"run_root={run_root}",
        f"hydra.run.dir={run_root}/hydra",
        *ARGS,
        *extra,
    ]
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

    assert kill_after_a_checkpoint_and_rerun(store, tmp_path / "b", "steps=12") == want


def kill_after_a_checkpoint_and_rerun(store, run_root, *extra):
    """SIGKILL a 2-rank pretrain run once it has a checkpoint, rerun the same command (it must say it resumes): its
    losses."""
    run_dir = run_root / "pretrain" / "default"
    proc = launch(2, store, run_root, *extra)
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
    again = launch(2, store, run_root, *extra)
    out, err = again.communicate(timeout=600)
    assert again.returncode == 0, err[-3000:]
    assert killed_at < 12 and f"resuming {run_dir} from step {killed_at}" in out
    return losses(run_dir)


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
    out = evaluate(
        EvaluateConfig(
            policy=str(res.model_dir),
            store=str(store),
            tasks=["PickCube"],
            episodes_per_task=1,
            max_steps=8,
            workers=0,
            videos_per_task=0,
            run_root=str(tmp_path),
            progress=False,
        )
    )
    assert out["overall"]["episodes"] == 1


# --- FSDP2 (parallel=fsdp). The OFT head's loss is deterministic, so the sharded run can be compared with DDP's step
# by step: same windows, same initial weights, gradients averaged by a reduce-scatter instead of an all-reduce.
TRAIN_TERMS = ("train/loss", "train/loss_action", "train/loss_recon", "train/loss_align", "train/grad_norm")


def metric_rows(run_dir):
    return [json.loads(l) for l in (run_dir / "metrics.jsonl").read_text().splitlines()]


def assert_same_training(ddp_dir, fsdp_dir):
    """Training and validation terms to 1e-5 (the gradient sums' order differs; measured ~1e-7 on the training
    terms). Validation scores the same whole held-out batches on every rank, so it is DDP's rank 0's."""
    a, b = metric_rows(ddp_dir), metric_rows(fsdp_dir)
    assert [r["step"] for r in a] == [r["step"] for r in b] and len(a) >= 2 and any("val/loss_action" in r for r in a)
    for x, y in zip(a, b):
        for key in x:
            if key in TRAIN_TERMS or key.startswith(("train/gate", "val/")):
                assert y[key] == pytest.approx(x[key], rel=1e-5, abs=1e-7), (x["step"], key)


def assert_same_weights(a: dict, b: dict):
    assert a.keys() == b.keys()
    worst = max(float((a[k] - b[k]).abs().max()) for k in a)
    assert worst < 1e-4, worst  # measured 8e-6 after 8 pretrain steps, 2e-6 after 4 align steps


@pytest.mark.slow  # four torchrun jobs of 2 processes and a SIGKILL (~3 min)
def test_fsdp_pretrains_with_ddps_losses_saves_the_same_model_and_resumes_exactly(store, tmp_path):
    from fvla_rl.models.jvpm import JVPModel

    # 2 micro-batches per rank: FSDP skips the reduce-scatter on the first (set_requires_gradient_sync), as DDP's
    # no_sync
    args = ("steps=12", "head=oft", "batch_size=8", "grad_accum=2")
    for name, extra in (("ddp", []), ("fsdp", ["parallel=fsdp"])):
        proc = launch(2, store, tmp_path / name, *args, *extra)
        assert proc.wait(timeout=600) == 0, proc.stderr.read()[-3000:]
    ddp, fsdp = (tmp_path / n / "pretrain" / "default" for n in ("ddp", "fsdp"))
    assert_same_training(ddp, fsdp)
    # rank 0 wrote the model from the gathered shards: the usual directory, the pretrain loader reads it
    assert_same_weights(
        JVPModel.from_pretrained(ddp / "model").state_dict(), JVPModel.from_pretrained(fsdp / "model").state_dict()
    )
    # the checkpoint's gathered optimiser state puts every rank back on its shards: the losses repeat exactly
    assert kill_after_a_checkpoint_and_rerun(store, tmp_path / "again", *args, "parallel=fsdp") == losses(fsdp)


@pytest.mark.slow  # three torchrun jobs of 2 processes with the tiny Qwen3-VL student (~2.5 min)
def test_fsdp_aligns_the_student_with_ddps_losses_and_saves_the_policy_ddp_saves(store, teacher, tmp_path):  # noqa: F811
    from fvla_rl.models.policy import FutureVLAPolicy

    runs = {
        "ddp": [f"teacher={teacher}"],
        "fsdp": [f"teacher={teacher}", "parallel=fsdp"],
        "base": ["align_weight=0", "parallel=fsdp"],
    }
    for name, extra in runs.items():
        proc = launch(2, store, tmp_path, "steps=4", "head=oft", f"name={name}", *extra, stage="align")
        out, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, err[-3000:]
    assert_same_training(tmp_path / "align" / "ddp", tmp_path / "align" / "fsdp")
    weights = {
        n: FutureVLAPolicy.from_pretrained(tmp_path / "align" / n / "model").model.state_dict() for n in ("ddp", "fsdp")
    }
    assert_same_weights(weights["ddp"], weights["fsdp"])  # tied embedding / output head stored once, as DDP's file
    base = metric_rows(tmp_path / "align" / "base")  # the baseline never runs the adapter (an FSDP unit) and trains
    assert [r["step"] for r in base] == [2, 4] and all(r["train/loss_align"] == 0 < r["train/loss"] for r in base)


def test_fsdp_units_are_the_students_blocks_backbone_and_adapter_each_holding_one_dtype():
    """FSDP gathers a unit's own parameters in one buffer of one dtype: the paper preset's VLM is bf16, its adapter
    and action head fp32, so no unit (nor the root's leftovers) may mix them."""
    from dataclasses import replace

    from fvla_rl.models import presets
    from fvla_rl.models.sharding import FSDP_UNITS
    from fvla_rl.models.student import Adapter, VLMBackbone

    p = presets.get_preset("cpu", head="flow")
    student = presets.build_student(
        replace(p, student=replace(p.student, backbone=replace(p.student.backbone, dtype="bfloat16")))
    )
    units = shard_units(student, FSDP_UNITS)
    kinds = [type(u).__name__ for u in units]
    assert kinds.count("Qwen3VLTextDecoderLayer") == len(student.backbone.vlm.model.language_model.layers)
    assert "Qwen3VLVisionBlock" in kinds and student.head not in units
    assert sum(isinstance(u, VLMBackbone) for u in units) == sum(isinstance(u, Adapter) for u in units) == 1
    # inner units first, so that each one's parameters are still free when it is sharded
    assert units.index(student.backbone.vlm.model.language_model.layers[0]) < units.index(student.backbone)
    taken = set()
    for group in units + [student]:
        own = {id(q): q for q in group.parameters() if id(q) not in taken}
        taken |= own.keys()
        assert len({q.dtype for q in own.values() if q.requires_grad}) <= 1, type(group).__name__


@pytest.mark.gpu
@pytest.mark.slow
def test_fsdp_trains_the_student_in_bf16_on_two_gpus_and_saves_fp32_weights(store, teacher, tmp_path):  # noqa: F811
    """NCCL with MixedPrecisionPolicy(bf16 compute, fp32 reduce): gloo on the CPU runs the rest of FSDP above, but
    bf16 (precision=auto on CUDA) needs the GPUs."""
    import torch

    from fvla_rl.models.policy import FutureVLAPolicy

    if torch.cuda.device_count() < 2:
        pytest.skip("needs 2 CUDA devices (NCCL gives each rank its own GPU)")
    proc = launch(2, store, tmp_path, "steps=4", f"teacher={teacher}", "parallel=fsdp", "device=cuda", stage="align")
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-3000:]
    rows = metric_rows(tmp_path / "align" / "default")
    assert [r["step"] for r in rows] == [2, 4] and all(0 < r["train/loss"] < 1e3 for r in rows)
    weights = FutureVLAPolicy.from_pretrained(tmp_path / "align" / "default" / "model").model.state_dict()
    assert {w.dtype for w in weights.values() if w.is_floating_point()} == {
        torch.float32
    }  # the tiny student's own dtype


def test_an_unknown_parallel_choice_is_refused_with_the_choices():
    from fvla_rl.runs.train import TrainLoopConfig

    assert TrainLoopConfig(parallel="fsdp").parallel == "fsdp"
    with pytest.raises(ValueError, match="ddp, fsdp"):
        TrainLoopConfig(parallel="zero3")
