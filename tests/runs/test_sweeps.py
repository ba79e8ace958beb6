"""Sweeps through Hydra multirun on the pretrain stage's small store: the basic launcher with a failing trial that
does not stop the others, the Ray launcher, an Optuna (TPE) study, and `fvla sweep-summary` on what they left."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from fvla_rl.runs.sweeps import format_summary, plot_summary, summarize
from tests.stages.test_pretrain_stage import store  # noqa: F401  (the module's small store fixture)

REPO = Path(__file__).resolve().parents[2]
TINY = [
    "horizon=5",
    "batch_size=4",
    "steps=4",
    "warmup_steps=1",
    "val_every=2",
    "val_batches=1",
    "checkpoint_every=4",
    "log_every=2",
    "logger=none",
    "progress=false",
    "threads=1",
]


def sweep(store, tmp_path, *overrides):
    cmd = [
        sys.executable,
        "-m",
        "fvla_rl.stages.pretrain",
        "-m",
        f"store={store}",
        f"run_root={tmp_path / 'runs'}",
        "name=trial_${hydra:job.num}",
        f"hydra.sweep.dir={tmp_path / 'sweep'}",
        *TINY,
        *overrides,
    ]
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900)


@pytest.mark.slow  # 3 trials of a few steps through the basic launcher (~40 s)
def test_a_lambda_sweep_runs_every_trial_reports_the_failed_one_and_summarises(store, tmp_path):
    out = sweep(store, tmp_path, "recon_weight=0.5,nan,1.5")
    assert out.returncode != 0  # Hydra reports the failed trial at the end ...
    rows = summarize(tmp_path / "sweep")  # ... after running all of them
    assert [r["swept"] for r in rows] == [{"recon_weight": "0.5"}, {"recon_weight": "nan"}, {"recon_weight": "1.5"}]
    assert [r["status"] for r in rows] == ["ok", "failed", "ok"]
    assert "non-finite loss" in rows[1]["error"]
    for r in (rows[0], rows[2]):
        run = Path(r["run_dir"])
        assert run == (tmp_path / "runs" / "pretrain" / f"trial_{r['trial']}").resolve()
        last = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()][-1]
        assert r["objective"] == last["val/loss_action"] == r["losses"]["val/loss_action"]
        assert json.loads((run / "config.json").read_text())["tags"] == [f"recon_weight={r['swept']['recon_weight']}"]
    table = format_summary(rows)
    assert len(table.splitlines()) == 2 + 3 and "failed: NonFiniteLossError" in table
    png = plot_summary(rows, tmp_path / "sweep.png")
    assert png.read_bytes()[:4] == b"\x89PNG"
    cli = subprocess.run(
        [sys.executable, "-m", "fvla_rl.cli", "sweep-summary", str(tmp_path / "sweep")],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert cli.returncode == 0 and "| recon_weight |" in cli.stdout.replace("| trial | recon_weight", "| recon_weight")


def test_a_partial_sweep_shows_unfinished_trials_and_an_empty_directory_says_what_to_give(tmp_path):
    (tmp_path / "0" / ".hydra").mkdir(parents=True)
    (tmp_path / "0" / ".hydra" / "overrides.yaml").write_text("- recon_weight=0.5\n")
    (tmp_path / "0" / "trial.json").write_text(json.dumps({"status": "ok", "objective": 0.25, "run_dir": None}))
    (tmp_path / "1" / ".hydra").mkdir(parents=True)
    (tmp_path / "1" / ".hydra" / "overrides.yaml").write_text("- recon_weight=1.0\n")
    rows = summarize(tmp_path)
    assert [(r["swept"]["recon_weight"], r["status"], r["objective"]) for r in rows] == [
        ("0.5", "ok", 0.25),
        ("1.0", "running or killed", None),
    ]
    with pytest.raises(FileNotFoundError, match="hydra.sweep.dir"):
        summarize(tmp_path / "0")


@pytest.mark.slow  # 2 trials on a private local Ray (~60 s)
def test_the_ray_launcher_runs_the_trials_as_ray_tasks(store, tmp_path):
    out = sweep(
        store,
        tmp_path,
        "recon_weight=0.5,1.5",
        "hydra/launcher=ray",
        "+hydra.launcher.ray.init.num_cpus=2",
        "+hydra.launcher.ray.remote.num_cpus=1",
    )
    assert out.returncode == 0, out.stderr[-3000:]
    rows = summarize(tmp_path / "sweep")
    assert [r["status"] for r in rows] == ["ok", "ok"] and all(Path(r["run_dir"]).is_dir() for r in rows)


@pytest.mark.slow  # 2 TPE trials (~40 s)
def test_an_optuna_study_searches_lambda_and_gets_each_trials_objective(store, tmp_path):
    out = sweep(
        store,
        tmp_path,
        "hydra/sweeper=optuna",
        "hydra.sweeper.n_trials=2",
        "hydra.sweeper.n_jobs=1",
        "hydra.sweeper.direction=minimize",
        "hydra.sweeper.sampler.seed=3",
        "recon_weight=interval(0.25,2.0)",
    )
    assert out.returncode == 0, out.stderr[-3000:]
    rows = summarize(tmp_path / "sweep")
    assert len(rows) == 2 and all(r["status"] == "ok" and r["objective"] > 0 for r in rows)
    values = [float(r["swept"]["recon_weight"]) for r in rows]
    assert all(0.25 <= v <= 2.0 for v in values) and values[0] != values[1]
    best = (tmp_path / "sweep" / "optimization_results.yaml").read_text()
    assert f"{min(r['objective'] for r in rows)}"[:6] in best
