"""`fvla bench pretrain`: the phase accounting of the stage's loop, the quick run's printed figures, and the
paper-preset bf16 path on a GPU."""

import re

import pytest

from fvla_rl.benchmarks.pretrain import LoopTimer, main


def test_loop_time_runs_from_the_first_steps_batch_to_the_last_checkpoint_and_counts_nested_calls_once():
    timer = LoopTimer()
    timer.calls = [
        ("sampling", 0.0, 1.0),  # a validation batch drawn before the loop: not in it
        ("sampling", 10.0, 11.0),
        ("forward", 11.0, 13.0),
        ("grad clip", 14.0, 14.5),
        ("backward+step", 13.0, 16.0),  # a nested call ends (is recorded) first
        ("forward", 17.0, 19.0),
        ("validation", 16.0, 20.0),
        ("logging", 20.0, 20.5),
        ("checkpoint", 21.0, 23.0),
    ]
    wall, per = timer.loop()
    assert wall == 13.0
    assert per == {
        "sampling": 1.0,
        "forward": 2.0,
        "backward+step": 2.5,
        "grad clip": 0.5,
        "metrics": 0.0,
        "logging": 0.5,
        "validation": 4.0,
        "checkpoint": 2.0,
    }


def figures(out: str) -> dict[str, float]:
    return {name: float(value.replace(",", "")) for name, value in re.findall(r"\| ([^|]+?) \| ([\d,.]+) ", out)}


@pytest.mark.slow  # builds a store, its tokenizer and latent cache, and runs the stage (~1-2 min on 2 cores)
def test_quick_run_prints_stage_and_bare_throughput_overhead_and_mfu(capsys):
    main(["--quick", "--logger", "csv"])
    out = capsys.readouterr().out
    got = figures(out)
    assert got["bare step (forward + backward + AdamW)"] > 0
    assert got["pretrain stage loop (from its first batch to its last checkpoint)"] > 0
    assert got["FLOPs of one step (FlopCounterMode)"] > 0.1  # GFLOP: the cpu preset's step is ~1.8
    assert 0 < got["stage grad clip"] < got["stage backward+step"]
    assert re.search(
        r"stage overhead = -?\d+\.\d% vs the bare step, \d+\.\d% from its own phases \(target <= 10%\), "
        r"MFU = \d+\.\d% of a similar-size matmul",
        out.splitlines()[-1],
    )


@pytest.mark.gpu
def test_paper_preset_bare_step_and_mfu_in_bf16_on_cuda(capsys):
    main(["--quick", "--model", "paper", "--device", "cuda", "--batch", "2"])
    out = capsys.readouterr().out
    assert "device cuda (bf16 autocast)" in out
    assert figures(out)["FLOPs of one step (FlopCounterMode)"] > 100  # GFLOP
    assert re.search(r"^MFU = \d+\.\d% of a similar-size matmul", out.splitlines()[-1])
