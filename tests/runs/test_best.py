"""model_best/ + best.json: the best evaluation so far by overall success, ties keep the earlier step, and a
reopened run (a resume) knows the best and does not rewrite model_best for a repeated, equal evaluation."""

import json

import torch

from fvla_rl.models.checkpoint import read_config, save_model
from fvla_rl.runs.best import BestCheckpoint


def results(success: float, n: int = 4) -> dict:
    s = round(success * n)
    one = {"episodes": n, "successes": s, "success_rate": s / n, "ci95": [0.0, 1.0], "mean_length": 10.0}
    return {"overall": one, "tasks": {"PushCube-v1": {**one, "runs": []}}, "seconds": 1.0}


def saver(saved: list, step: int):
    """A ``save(directory)`` that writes a model directory whose weights are all ``step`` and records the call."""

    def save(directory):
        saved.append(step)
        module = torch.nn.Linear(2, 2, bias=False)
        torch.nn.init.constant_(module.weight, float(step))
        save_model(directory, "student", {"step": step}, module)

    return save


def test_the_best_is_the_max_success_and_a_tie_keeps_the_earlier_step(tmp_path):
    best, saved = BestCheckpoint(tmp_path), []
    for step, success in [(3, 0.0), (6, 0.5), (9, 0.5), (12, 0.25)]:
        best.offer(step, results(success), saver(saved, step))
    assert saved == [3, 6]
    on_disk = json.loads((tmp_path / "best.json").read_text())
    assert on_disk["step"] == 6 and on_disk["success_rate"] == 0.5 and on_disk["tasks"]["PushCube-v1"]["episodes"] == 4
    assert [e["step"] for e in on_disk["evals"]] == [3, 6, 9, 12]
    assert read_config(tmp_path / "model_best")["weights"] == on_disk["weights"]
    assert read_config(tmp_path / "model_best")["config"] == {"step": 6}


def test_a_reopened_run_knows_its_best_and_repeated_evaluations_do_not_rewrite_it(tmp_path):
    saved = []
    first = BestCheckpoint(tmp_path)
    for step, success in [(3, 0.25), (6, 0.5)]:
        first.offer(step, results(success), saver(saved, step))
    again = BestCheckpoint(tmp_path)  # a resume from the step-3 checkpoint repeats the evaluation of step 6
    assert again.best["step"] == 6
    assert not again.offer(6, results(0.5), saver(saved, 6))
    assert again.offer(9, results(0.75), saver(saved, 9))
    assert saved == [3, 6, 9]
    assert [e["step"] for e in json.loads((tmp_path / "best.json").read_text())["evals"]] == [3, 6, 9]
