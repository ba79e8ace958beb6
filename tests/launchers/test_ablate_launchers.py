"""launchers/ablate_*.sh with a stub in place of Python (FVLA_PYTHON): the commands each launcher runs, in order,
without training anything (milliseconds; the stub records its arguments and exits 0)."""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
# one line per call, each argument followed by \\037
STUB = "#!/bin/sh\n{{ for a; do printf '%s\\037' \"$a\"; done; echo; }} >> '{log}'\n"


def run(tmp_path, table: str, *overrides: str, env: dict | None = None) -> list[list[str]]:
    """Run launchers/ablate_<table>.sh on a fake store; the argument lists of every Python call it made."""
    store, log = tmp_path / "store", tmp_path / "calls.jsonl"
    (store / "tokenizer" / "compact").mkdir(parents=True, exist_ok=True)
    stub = tmp_path / "python"
    stub.write_text(STUB.format(log=str(log)))
    stub.chmod(0o755)
    full_env = {**os.environ, "FVLA_PYTHON": str(stub), "SWEEP_ROOT": str(tmp_path / "sweeps"), **(env or {})}
    out = subprocess.run(
        [str(REPO / "launchers" / f"ablate_{table}.sh"), str(store), *overrides],
        capture_output=True,
        text=True,
        env=full_env,
        timeout=60,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    return [line.split("\x1f")[:-1] for line in log.read_text().splitlines()]


def the_cache(calls, tmp_path, *expected: str) -> list[str]:
    """The launcher's one tokenizer call: first (before any trial reads its cache), loading the store's own weights
    without fitting, with ``expected`` among its overrides."""
    (cache,) = [c for c in calls if c[:2] == ["-m", "fvla_rl.stages.tokenizer"]]
    assert calls.index(cache) == 0
    loaded = {"preset=wan2.2", f"pretrained_path={tmp_path}/store/tokenizer/compact", "horizon=17", "probe=false"}
    assert loaded | set(expected) <= set(cache)
    return cache


def multiruns(calls):
    return [c for c in calls if c[:3] == ["-m", "fvla_rl.stages.pipeline", "-m"]]


def value(call, key):
    return next((o.split("=", 1)[1] for o in call if o.startswith(f"{key}=")), None)


def test_gating_runs_the_pipeline_at_its_defaults_as_the_base_then_b_c_over_three_seeds_then_the_table(tmp_path):
    calls = run(tmp_path, "gating", "pretrain_steps=7")
    base, variants = multiruns(calls)
    sweeps = tmp_path / "sweeps"
    # the base is the pipeline at its defaults: (a) = its wo/ JVPM student, (d) = its w/ JVPM student, the references
    assert value(base, "ablation") is None and value(base, "references") == "true" and value(base, "baseline") == "true"
    assert value(base, "root") == f"{sweeps}/gating_base/trial_${{hydra:job.num}}" and value(base, "seed") == "0,1,2"
    assert value(variants, "ablation") == "b,c" and value(variants, "seed") == "0,1,2"
    assert value(variants, "baseline") == "false" and value(variants, "references") == "false"
    assert all(
        value(c, "store") == str(tmp_path / "store") and value(c, "pretrain_steps") == "7" for c in (base, variants)
    )
    table = calls[-1]
    assert table[:3] == ["-m", "fvla_rl.cli", "ablation-table"]
    assert table[3:] == [f"{sweeps}/gating_base", f"{sweeps}/gating", "--table", "gating", "--out", f"{sweeps}/gating"]
    assert not [c for c in calls if "fvla_rl.stages.tokenizer" in c]  # the gate changes no token: no cache to build


def test_lambda_sweeps_the_two_values_off_the_default_and_a_shared_base_name_is_used(tmp_path):
    calls = run(tmp_path, "lambda", env={"BASE_NAME": "ablate_base", "SEEDS": "0,1"})
    base, variants = multiruns(calls)
    assert value(base, "experiment") == "ablate_base" and value(base, "seed") == "0,1"
    assert value(variants, "recon_weight") == "0.5,1.5" and value(variants, "experiment") == "lambda"  # 1: the base
    assert calls[-1][3:5] == [f"{tmp_path}/sweeps/ablate_base", f"{tmp_path}/sweeps/lambda"]


def test_recon_frame_builds_the_last_frame_cache_from_the_stores_weights_without_refitting(tmp_path):
    calls = run(tmp_path, "recon_frame")
    cache = the_cache(calls, tmp_path, "recon_frame=last", "cache_stride=4")
    assert value(cache, "frames") is None and value(cache, "steps") is None  # every frame; nothing is fitted
    # Hydra's record goes into the tokenizer's output directory (its hydra.run.dir), not elsewhere
    assert (
        value(cache, "out") == f"{tmp_path}/store/tokenizer/ablate_h17_fall_last"
        and value(cache, "hydra.run.dir") is None
    )
    base, variants = multiruns(calls)
    assert value(base, "recon_frame") is None and value(variants, "recon_frame") == "last"  # first: the base's


def test_frames_builds_six_caches_then_the_density_and_horizon_sweeps(tmp_path):
    calls = run(tmp_path, "frames", "window_stride=2")
    caches = [
        (value(c, "horizon"), value(c, "frames"), value(c, "cache_stride"))
        for c in calls
        if "fvla_rl.stages.tokenizer" in c
    ]
    assert caches == [
        ("17", "2", "2"),
        ("17", "5", "2"),
        ("17", "9", "2"),
        ("9", None, "2"),
        ("13", None, "2"),
        ("21", None, "2"),
    ]
    base, density, horizon = multiruns(calls)
    assert value(base, "frames") is None and value(base, "horizon") is None  # all 17 of 17: the base's w/ JVPM row
    assert value(density, "frames") == "2,5,9" and value(density, "horizon") is None
    assert value(horizon, "horizon") == "9,13,21" and value(horizon, "frames") is None
    assert calls[-1][3:7] == [
        f"{tmp_path}/sweeps/frames_base",
        f"{tmp_path}/sweeps/frames",
        f"{tmp_path}/sweeps/frames_horizon",
        "--table",
    ]


def test_paper_scale_caches_come_from_the_wan22_vae(tmp_path):
    calls = run(tmp_path, "frames", "model=paper", "vae_path=/models/wan", "vlm_path=/models/qwen")
    cache = next(c for c in calls if "fvla_rl.stages.tokenizer" in c)
    assert "model=paper" in cache and "pretrained_path=/models/wan" in cache and "preset=wan2.2" not in cache


def test_a_store_without_a_tokenizer_is_refused_before_anything_runs(tmp_path):
    out = subprocess.run(
        [str(REPO / "launchers" / "ablate_gating.sh"), str(tmp_path / "nowhere")],
        capture_output=True,
        text=True,
        env={**os.environ, "FVLA_PYTHON": "false"},
        timeout=60,
    )
    assert out.returncode == 2 and "fvla tokenizer store=" in out.stderr


@pytest.mark.parametrize("table", ["gating", "lambda", "recon_frame", "frames"])
def test_every_launcher_header_states_its_command_and_its_measured_time(table):
    head = (REPO / "launchers" / f"ablate_{table}.sh").read_text().split("set -euo", 1)[0]
    assert f"launchers/ablate_{table}.sh STORE [pipeline overrides...]" in head
    assert "MEASURED on a short run" in head and "fvla sweep-time" in head and "ESTIMATE" not in head
    assert re.search(r"about \d+(\.\d)? h", head)  # the whole table's hours at 3 training seeds


def test_the_long_recipe_collects_fits_the_tokenizer_then_sweeps_three_seeds_on_that_store_and_tables_them(tmp_path):
    """launchers/long_recipe.sh: one store (collect, then its tokenizer + cache), then every training seed's pipeline
    trial on it with the reference rows, then the gating table ((a) wo/ JVPM, (d) w/ JVPM) over the trials."""
    log, stub = tmp_path / "calls.jsonl", tmp_path / "python"
    stub.write_text(STUB.format(log=str(log)))
    stub.chmod(0o755)
    env = {
        **os.environ,
        "FVLA_PYTHON": str(stub),
        "SWEEP_ROOT": str(tmp_path / "sweeps"),
        "LONG_ROOT": str(tmp_path / "long"),
        "EPISODES": "7",
    }
    out = subprocess.run(
        [str(REPO / "launchers" / "long_recipe.sh"), "align_steps=5"],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    calls = [line.split("\x1f")[:-1] for line in log.read_text().splitlines()]
    store = f"{tmp_path}/long/store"
    collect, tokenizer = calls[0], calls[1]
    assert collect[:2] == ["-m", "fvla_rl.stages.collect"] and value(collect, "store") == store
    assert value(collect, "episodes_per_task") == "7" and value(collect, "tasks") == "[PickCube,PushCube]"
    assert tokenizer[:2] == ["-m", "fvla_rl.stages.tokenizer"] and value(tokenizer, "store") == store
    assert value(tokenizer, "cache_stride") == "4" and value(tokenizer, "probe") == "false"
    (trials,) = multiruns(calls)
    assert (
        value(trials, "store") == store and value(trials, "seed") == "0,1,2" and value(trials, "references") == "true"
    )
    assert value(trials, "align_batch_size") == "32" and value(trials, "align_steps") == "3000"  # then the caller's
    assert value(trials, "eval_episodes") == "50" and trials[-1] == "align_steps=5"  # the caller's overrides come last
    assert value(trials, "model.backbone.patch_size") == "8"  # its measured setting, not the main job's patch 4
    assert value(trials, "recon_weight") == "0.5"  # the teacher's lambda measured at the recipe's 100 demos
    assert calls[-1][:3] == ["-m", "fvla_rl.cli", "ablation-table"] and calls[-1][3] == f"{tmp_path}/sweeps/long"


def test_encoding_builds_the_per_frame_cache_from_the_stores_weights_then_sweeps_both_encodings(tmp_path):
    calls = run(tmp_path, "encoding")
    the_cache(calls, tmp_path, "recon_frame=first", "encoding=per_frame")
    base, variants = multiruns(calls)
    assert value(base, "encoding") is None and value(variants, "encoding") == "per_frame"  # clip: the base's
    assert value(variants, "baseline") == "false" and calls[-1][-4:] == [
        "--table",
        "encoding",
        "--out",
        f"{tmp_path}/sweeps/encoding",
    ]


def each_trial(call: list[str], tmp_path) -> list[list[str]]:
    """The pipeline overrides of a multirun call, one list per value of each swept key (the others at their first
    value); Hydra's own keys left out, the trial directory's interpolation filled in."""
    given = [o for o in call[3:] if not o.startswith("hydra.")]
    pairs = [o.split("=", 1) for o in given]
    fixed = [f"{k}={v.split(',')[0] if k != 'tasks' else v}" for k, v in pairs]
    fixed = [o.replace("${hydra:job.num}", "0") for o in fixed]
    trials = [fixed]
    for i, (k, v) in enumerate(pairs):
        if k != "tasks" and "," in v:
            trials += [fixed[:i] + [f"{k}={one}"] + fixed[i + 1 :] for one in v.split(",")[1:]]
    return trials


@pytest.mark.parametrize("table", ["gating", "lambda", "recon_frame", "frames", "encoding"])
def test_every_trial_a_launcher_starts_composes_in_the_pipelines_config(tmp_path, table):
    # the stub above never parses the overrides: Hydra does, and `ablation=c` is a group choice there (it failed
    # with "Could not override 'ablation'" until the pipeline listed pretrain's groups)
    from fvla_rl.config import compose_stage

    calls = run(tmp_path, table)
    for call in multiruns(calls):
        for overrides in each_trial(call, tmp_path):
            cfg = compose_stage("pipeline", overrides)
            assert cfg.store == f"{tmp_path}/store", overrides
