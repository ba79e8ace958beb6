"""Stage `evaluate`: closed-loop episodes of a trained policy on ManiSkill, in parallel on the data engine's
Ray workers (design "evaluate").

    policy model directory (align's ``model/``: student + normaliser) -> FutureVLAPolicy
    per task, seeds seed, seed+1, ...: reset, then every ``execute_steps`` env steps the policy predicts a
    chunk from the current views + instruction and MultiAction executes its first k actions

Seeds: by default ``seed`` = 100000 and up, disjoint from every seed the training store holds for the task
(an overlap is refused unless ``allow_seed_overlap=true``). The same seeds and settings give the same
results: each job seeds the scene and the flow head's sampling noise with its seed (tested).

``execute_steps`` (k): 8 by default, half of the 16-step chunk (ours: replanning more often costs more VLM
passes; the paper does not give its value for these tasks).

Run (defaults in ``conf/evaluate.yaml``)::

    fvla evaluate policy=runs/align/default/model store=data/store episodes_per_task=20 workers=2

Writes ``runs/evaluate/<name>/``: ``results.json`` (per task and overall: success rate with a 95% Wilson
interval, mean episode length, every episode's seed / success / length / return), ``videos/<task>_seed<seed>.mp4``
(both views side by side, one frame per replanning step) for the first ``videos_per_task`` episodes, and
prints the table.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path


@dataclass
class EvaluateConfig:
    policy: str = "runs/align/default/model"
    store: str | None = "data/store"  # the training store: default tasks, resolution, and the seeds to avoid
    tasks: list[str] = field(default_factory=list)  # empty: the store's tasks
    episodes_per_task: int = 10
    seed: int = 100_000
    allow_seed_overlap: bool = False
    execute_steps: int = 8
    max_steps: int | None = None  # None: the task's max_episode_steps
    resolution: int | None = None  # None: the store's
    workers: int = 2  # Ray actors; 0 = in this process
    videos_per_task: int = 2
    name: str = "default"
    run_root: str = "runs"
    ray_address: str | None = None
    progress: bool = True
    # a policy trained on a mixture of stores acts with the statistics of the store holding the task; this
    # names one of its stores (by directory name) whose statistics act on every task: needed for a task in none
    normalizer_store: str | None = None

    def __post_init__(self):
        if self.episodes_per_task < 1 or self.execute_steps < 1 or self.workers < 0:
            raise ValueError("episodes_per_task and execute_steps must be >= 1 and workers >= 0")


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate (sensible at 0/n and n/n, unlike the normal approximation)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def summarize(episodes: list[dict]) -> dict:
    n, s = len(episodes), sum(e["success"] for e in episodes)
    lo, hi = wilson_interval(s, n)
    return {"episodes": n, "successes": s, "success_rate": s / n if n else 0.0, "ci95": [lo, hi],
            "mean_length": sum(e["length"] for e in episodes) / n if n else 0.0}


def format_results(results: dict) -> str:
    lines = [f"{'task':<22}{'success':>9}{'95% CI':>16}{'episodes':>10}{'mean len':>10}"]
    for task, r in list(results["tasks"].items()) + [("overall", results["overall"])]:
        lo, hi = r["ci95"]
        lines.append(f"{task:<22}{r['success_rate']:>9.0%}{f'[{lo:.0%}, {hi:.0%}]':>16}{r['episodes']:>10}{r['mean_length']:>10.1f}")
    return "\n".join(lines)


def evaluate(cfg: EvaluateConfig) -> dict:
    from tqdm.auto import tqdm

    from fvla_rl.atomic import atomic_write_json
    from fvla_rl.collectors.pool import WorkerPool
    from fvla_rl.data.export import write_mp4
    from fvla_rl.data.store import EpisodeStore, as_numpy_video
    from fvla_rl.envs.maniskill import canonical_task
    from fvla_rl.models.checkpoint import read_config
    from fvla_rl.models.normalizer import StoreNormalizers, normalizer_from_extra

    normalizer = normalizer_from_extra(read_config(cfg.policy, "student").get("extra", {}))  # a clear error before any worker starts
    store = EpisodeStore.open(cfg.store) if cfg.store else None
    tasks = [canonical_task(t) for t in (cfg.tasks or (store.meta.tasks if store else []))]
    if not tasks:
        raise ValueError("no tasks to evaluate: pass tasks=[...] or the training store=...")
    if isinstance(normalizer, StoreNormalizers):  # a mixture's policy: every task must map to one store's statistics
        for t in tasks:
            normalizer.for_task(t, cfg.normalizer_store)
    resolution = cfg.resolution or (store.meta.resolution if store else None)
    if resolution is None:
        raise ValueError("pass resolution=... (the training store's frame size) or store=...")
    seeds = {t: list(range(cfg.seed, cfg.seed + cfg.episodes_per_task)) for t in tasks}
    if store is not None and not cfg.allow_seed_overlap:
        used = store.seeds_done()
        clash = {t: sorted(s for s in seeds[t] if (t, s) in used) for t in tasks}
        clash = {t: s for t, s in clash.items() if s}
        if clash:
            raise ValueError(f"evaluation seeds overlap the training store's ({clash}): choose another seed=..., or "
                             "allow_seed_overlap=true to evaluate on training scenes on purpose")
    out = Path(cfg.run_root) / "evaluate" / cfg.name
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(t, s, str(Path(cfg.policy).resolve()), cfg.execute_steps, cfg.max_steps, k < cfg.videos_per_task, cfg.normalizer_store)
            for k in range(cfg.episodes_per_task) for t in tasks for s in [seeds[t][k]]]
    pool = WorkerPool(cfg.workers, dict(resolution=resolution), ray_address=cfg.ray_address)
    per_task: dict[str, list[dict]] = {t: [] for t in tasks}
    t0 = time.perf_counter()
    try:
        with tqdm(total=len(jobs), desc="evaluate", unit="ep", disable=not cfg.progress, dynamic_ncols=True) as bar:
            for res in pool.run(jobs, "evaluate"):
                per_task[res.task].append({"seed": res.seed, **{k: res.info[k] for k in ("success", "length", "ret")}})
                if res.episode is not None:
                    write_mp4(as_numpy_video(res.episode), out / "videos" / f"{res.task}_seed{res.seed}.mp4", fps=4, scale=2)
                bar.update(1)
                done = [e for eps in per_task.values() for e in eps]
                bar.set_postfix(success=f"{sum(e['success'] for e in done)}/{len(done)}")
    finally:
        pool.shutdown()
    for eps in per_task.values():
        eps.sort(key=lambda e: e["seed"])
    results = {"policy": str(cfg.policy), "config": asdict(cfg), "seconds": round(time.perf_counter() - t0, 1),
               "tasks": {t: {**summarize(eps), "runs": eps} for t, eps in per_task.items()},
               "overall": summarize([e for eps in per_task.values() for e in eps])}
    atomic_write_json(out / "results.json", results)
    print(format_results(results))
    print(f"results: {out / 'results.json'}; videos: {out / 'videos'}")
    return results


SCHEMA = EvaluateConfig  # what conf/evaluate.yaml is checked against (tests/test_config.py)


def main(argv: list[str] | None = None) -> None:
    from fvla_rl.config import run_stage

    run_stage("evaluate", SCHEMA, evaluate, argv)


if __name__ == "__main__":
    main()
