"""Stage `evaluate`: closed-loop episodes of a trained policy on ManiSkill, in parallel on the data engine's
Ray workers (design "evaluate").

    policy model directory (align's ``model/``: student + normaliser) -> FutureVLAPolicy
    per task, seeds seed, seed+1, ...: reset, then every ``execute_steps`` env steps the policy predicts a
    chunk from the current views + instruction and MultiAction executes its first k actions

Rendering: the envs are built with the store's recorded render settings (lite wrist camera, SAPIEN renderer), so
the policy sees the pixels it was trained on; a store rendered on a GPU is refused on a machine without CUDA unless
``allow_render_mismatch=true``. A store without the record (imported, or collected before it) renders with this
machine's defaults.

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
prints the table. The episodes themselves run in :class:`fvla_rl.collectors.evaluation.PolicyEvaluator`,
which `align`'s ``eval_every`` uses too.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

# the evaluation library (one code path with align's eval_every); re-exported for the pipeline and tests
from fvla_rl.collectors.evaluation import DEMONSTRATOR, TEST_SEED, format_results, summarize, wilson_interval  # noqa: F401


@dataclass
class EvaluateConfig:
    # a policy directory (student or reference), or "demonstrator" (the motion planner)
    policy: str = "runs/align/default/model"
    store: str | None = "data/store"  # the training store: default tasks, resolution, and the seeds to avoid
    tasks: list[str] = field(default_factory=list)  # empty: the store's tasks
    episodes_per_task: int = 10
    seed: int = TEST_SEED  # the test scenes; align picks model_best on its own validation seeds (200000..)
    allow_seed_overlap: bool = False
    execute_steps: int = 8
    # ACT's temporal ensembling (its m, e.g. 0.01): replan every step (needs execute_steps=1) and act with the weighted
    # mean of the last H chunks' predictions of that step (H: the chunk, 16); None: off
    temporal_ensemble: float | None = None
    # the episode limit; None: the imitation limit (100 for PushCube / PickCube; envs.maniskill.imitation_limit)
    max_steps: int | None = None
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
    # the envs render as the store records (lite wrist camera, renderer); a store rendered on a GPU is refused on a
    # machine without CUDA unless this is true (then this machine's renderer: other pixels than in training)
    allow_render_mismatch: bool = False

    def __post_init__(self):
        if self.episodes_per_task < 1 or self.execute_steps < 1 or self.workers < 0:
            raise ValueError("episodes_per_task and execute_steps must be >= 1 and workers >= 0")
        from fvla_rl.models.policy import check_temporal_ensemble

        check_temporal_ensemble(self.execute_steps, self.temporal_ensemble)


def evaluate(cfg: EvaluateConfig, evaluators: dict | None = None) -> dict:
    """Evaluate ``cfg.policy`` on its seeds (module docstring). ``evaluators``: a dict that keeps the
    :class:`~fvla_rl.collectors.evaluation.PolicyEvaluator` (its Ray workers and their envs) of each setting for the
    next call, as the pipeline does for its rows; the caller closes them. None: one pool, closed on return."""
    from fvla_rl.atomic import atomic_write_json
    from fvla_rl.collectors.evaluation import PolicyEvaluator, check_seeds_unused, seed_range, store_render
    from fvla_rl.data.export import write_mp4
    from fvla_rl.data.store import EpisodeStore, as_numpy_video
    from fvla_rl.envs.maniskill import canonical_task
    from fvla_rl.models.checkpoint import read_config
    from fvla_rl.models.normalizer import StoreNormalizers, normalizer_from_extra
    from fvla_rl.models.policy import POLICY_KINDS

    demonstrator = cfg.policy == DEMONSTRATOR  # the motion planner on the same seeds and limit: the ceiling row
    # a clear error before any worker starts
    normalizer = None if demonstrator else normalizer_from_extra(read_config(cfg.policy, POLICY_KINDS).get("extra", {}))
    store = EpisodeStore.open(cfg.store) if cfg.store else None
    tasks = [canonical_task(t) for t in (cfg.tasks or (store.meta.tasks if store else []))]
    if not tasks:
        raise ValueError("no tasks to evaluate: pass tasks=[...] or the training store=...")
    if demonstrator:
        from fvla_rl.envs.demos import SUPPORTED_DEMO_TASKS

        if unplanned := [t for t in tasks if t not in SUPPORTED_DEMO_TASKS]:
            raise ValueError(
                f"policy=demonstrator needs ManiSkill's motion-planning solution of each task; {unplanned} have none "
                f"(tasks with one: {sorted(SUPPORTED_DEMO_TASKS)})"
            )
    if isinstance(normalizer, StoreNormalizers):  # a mixture's policy: every task must map to one store's statistics
        for t in tasks:
            normalizer.for_task(t, cfg.normalizer_store)
    resolution = cfg.resolution or (store.meta.resolution if store else None)
    if resolution is None:
        raise ValueError("pass resolution=... (the training store's frame size) or store=...")
    seeds = seed_range(tasks, cfg.seed, cfg.episodes_per_task)
    if store is not None and not cfg.allow_seed_overlap:
        check_seeds_unused(
            store,
            seeds,
            "choose another seed=..., or allow_seed_overlap=true to evaluate on training scenes on purpose",
        )
    render = store_render(store, cfg.allow_render_mismatch)  # before any worker starts
    out = Path(cfg.run_root) / "evaluate" / cfg.name
    out.mkdir(parents=True, exist_ok=True)

    def video(task, seed, frames):
        write_mp4(as_numpy_video(frames), out / "videos" / f"{task}_seed{seed}.mp4", fps=4, scale=2)

    args = (seeds, resolution, cfg.workers, cfg.execute_steps, cfg.max_steps, cfg.ray_address, cfg.normalizer_store)
    key = repr((args, sorted(render.items()), cfg.temporal_ensemble))
    evaluator = evaluators.get(key) if evaluators is not None else None
    if evaluator is None:
        evaluator = PolicyEvaluator(*args, **render, temporal_ensemble=cfg.temporal_ensemble)
        if evaluators is not None:
            evaluators[key] = evaluator
    try:
        results = evaluator(cfg.policy, cfg.videos_per_task, video, cfg.progress)
    finally:
        if evaluators is None:
            evaluator.close()
    results = {"policy": str(cfg.policy), "config": asdict(cfg), **results}
    atomic_write_json(out / "results.json", results)
    print(format_results(results))
    print(f"results: {out / 'results.json'}; videos: {out / 'videos'}")
    return results


SCHEMA = EvaluateConfig  # what conf/evaluate.yaml is checked against (tests/test_config.py)


def main(argv: list[str] | None = None) -> None:
    from fvla_rl.config import run_stage

    run_stage("evaluate", evaluate, argv)


if __name__ == "__main__":
    main()
