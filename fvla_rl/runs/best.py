"""The best checkpoint of a run by closed-loop success (align's ``eval_every``):

    <run>/model_best/   the policy directory (FutureVLAPolicy format) of the best evaluation so far
    <run>/best.json     {"step", "success_rate", "ci95", "episodes", "successes", "mean_length", "tasks": {...},
                         "weights": the weights file of model_best/, "evals": [{"step", "success_rate"}, ...]}

Ties keep the earlier step: a later checkpoint with the same success adds no evidence that it is better, and
a resumed run that repeats an evaluation (exact resume repeats every one after its checkpoint) never rewrites
``model_best/`` with an equal score. ``model_best/`` is written first (its own config.json is its commit
point), then ``best.json`` atomically, so best.json never names weights that are not on disk.

On resume the run reads best.json and knows the best so far, including a best found after the checkpoint
it resumes from (a real evaluated checkpoint: the repeated evaluations then reproduce it, and an equal
score does not replace it).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Callable

from fvla_rl.atomic import atomic_write_json
from fvla_rl.models.checkpoint import CheckpointError, read_config

log = logging.getLogger(__name__)

BEST_JSON = "best.json"
MODEL_BEST = "model_best"


class BestCheckpoint:
    def __init__(self, run_path: str | Path):
        self.dir = Path(run_path) / MODEL_BEST
        self.path = Path(run_path) / BEST_JSON
        self.best: dict | None = json.loads(self.path.read_text()) if self.path.exists() else None
        if self.best is not None:
            self._check_weights()

    def _check_weights(self) -> None:
        try:
            on_disk = read_config(self.dir)["weights"]
        except CheckpointError:
            on_disk = None
        if on_disk != self.best.get("weights"):
            # a kill between writing model_best/ and best.json: the next better evaluation rewrites both
            log.warning(
                "%s does not hold the weights %s names (a run killed while saving it); it is replaced at the next "
                "better evaluation",
                self.dir,
                self.path,
            )

    def offer(self, step: int, results: dict, save: Callable[[Path], None]) -> bool:
        """Record the evaluation of ``step`` (:class:`~fvla_rl.collectors.evaluation.PolicyEvaluator` results);
        if its overall success beats the best so far, ``save(model_best_dir)`` and rewrite best.json. True if it did."""
        overall = results["overall"]
        evals = [e for e in (self.best or {}).get("evals", []) if e["step"] != step] + [
            {"step": step, "success_rate": overall["success_rate"]}
        ]
        better = self.best is None or overall["success_rate"] > self.best["success_rate"]
        if better:
            save(self.dir)
            self.best = {
                "step": step,
                **{k: overall[k] for k in ("success_rate", "ci95", "episodes", "successes", "mean_length")},
                "tasks": {
                    t: {k: r[k] for k in ("success_rate", "ci95", "episodes", "mean_length")}
                    for t, r in results["tasks"].items()
                },
                "weights": read_config(self.dir)["weights"],
            }
        self.best["evals"] = sorted(evals, key=lambda e: e["step"])
        atomic_write_json(self.path, self.best)
        return better
