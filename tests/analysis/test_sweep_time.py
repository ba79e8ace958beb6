"""`fvla sweep-time`: a short run's stages scaled to the full step counts, scheduled as the pipeline runs them."""

import json

import pytest

from fvla_rl.analysis.sweep_time import main, scaled_stages, trial_wall


def write_run(run, steps, batch, samples_per_s):
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"steps": steps, "batch_size": batch}))
    rows = [{"step": i, "time/samples_per_s": samples_per_s} for i in range(10, steps + 1, 10)]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def write_trial(root, stages, concurrent=2):
    root.mkdir(parents=True, exist_ok=True)
    names = {"align_jvpm": ["name=jvpm"], "align_wo_jvpm": ["name=wo_jvpm"], "reference": ["name=cnn"]}  # as recorded
    record = {k: {"overrides": [f"run_root={root}", *names.get(k, [])], "seconds": v} for k, v in stages.items()}
    (root / "stages.json").write_text(json.dumps(record))
    (root / "summary.json").write_text(json.dumps({"config": {"concurrent": concurrent}}))


@pytest.fixture
def sweeps(tmp_path):
    """A base trial (the wo/ JVPM student beside the reference) and a variant trial (pretrain, then its student)."""
    base = tmp_path / "base" / "trial_0"
    write_run(base / "align/wo_jvpm", steps=100, batch=16, samples_per_s=40.0)  # 0.4 s a step
    write_run(base / "reference/cnn", steps=100, batch=32, samples_per_s=320.0)  # 0.1 s a step
    write_trial(base, {"align_wo_jvpm": 50.0, "reference": 15.0, "evaluate_demonstrator": 3.0, "evaluate_wo_jvpm": 4.0})
    var = tmp_path / "var" / "trial_0"
    write_run(var / "pretrain/default", steps=20, batch=32, samples_per_s=64.0)  # 0.5 s a step
    write_run(var / "align/jvpm", steps=100, batch=16, samples_per_s=40.0)
    write_trial(var, {"pretrain": 12.0, "align_jvpm": 45.0, "evaluate_jvpm": 5.0})
    return tmp_path


def test_each_training_stage_keeps_its_fixed_cost_and_scales_its_steps(sweeps):
    steps = {"pretrain": 200, "align_jvpm": 1000, "align_wo_jvpm": 1000, "reference": 2000}
    base = scaled_stages(sweeps / "base" / "trial_0", steps, evaluations={"evaluate_wo_jvpm": 40.0})
    # wo/ JVPM: 50 s - 100 x 0.4 s = 10 s fixed, + 1000 x 0.4 s; the reference: 15 - 10 = 5 s fixed + 2000 x 0.1 s
    assert base["align_wo_jvpm"] == pytest.approx(410.0) and base["reference"] == pytest.approx(205.0)
    assert base["evaluate_wo_jvpm"] == 40.0 and base["evaluate_demonstrator"] == 3.0  # replaced only where given
    var = scaled_stages(sweeps / "var" / "trial_0", steps)
    assert var["pretrain"] == pytest.approx(12.0 - 10.0 + 100.0) and var["align_jvpm"] == pytest.approx(405.0)


def test_the_trial_schedule_is_the_pipelines_side_by_side_trainings_then_the_evaluations():
    # two slots: the wo/ JVPM student beside the reference, then the evaluations one after the other
    assert trial_wall({"align_wo_jvpm": 400.0, "reference": 200.0, "evaluate_reference": 10.0}, slots=2) == 410.0
    # the w/ JVPM student waits for its teacher: pretrain then it on one lane (0-400), the wo/ JVPM student then the
    # reference on the other (0-300-550)
    wall = trial_wall({"pretrain": 100.0, "align_jvpm": 300.0, "align_wo_jvpm": 300.0, "reference": 250.0}, slots=2)
    assert wall == 550.0
    assert trial_wall({"pretrain": 100.0, "align_jvpm": 300.0, "reference": 250.0}, slots=1) == 650.0
    # the tokenizer fit is pretrain's prerequisite (a full pipeline): pretrain starts when it ends
    assert trial_wall({"tokenizer": 200.0, "pretrain": 100.0, "align_jvpm": 50.0}, slots=2) == 350.0


def test_the_command_prints_every_trial_and_the_total(sweeps, capsys):
    assert main([str(sweeps / "base"), str(sweeps / "var"), "--align-steps", "1000", "--reference-steps", "2000"]) == 0
    out = capsys.readouterr().out
    assert "| base/trial_0 |" in out and "| var/trial_0 |" in out and "2 trials:" in out
    assert main([str(sweeps / "var"), "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert row["trial"] == "var/trial_0" and row["measured_s"] == 62.0


def test_a_directory_without_finished_trials_is_an_error_that_says_what_it_needs(tmp_path, capsys):
    assert main([str(tmp_path)]) == 2
    assert "no finished pipeline trial" in capsys.readouterr().out
