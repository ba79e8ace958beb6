"""Stage `collect`: Ray ManiSkill workers stream whole demonstration episodes into an episode store.

Run (defaults in ``conf/collect.yaml``: PickCube + PushCube, 2 workers, 64x64)::

    fvla collect                                   # or: python -m fvla_rl.stages.collect
    fvla collect tasks=[StackCube] episodes_per_task=20 workers=2 resolution=128 store=data/stack

Seeds: the k-th demonstration attempt of a task uses seed ``seed + k`` whatever the number of
workers or the order in which they finish, so a store's content depends only on the config.
Re-running the same command continues up to ``episodes_per_task`` (seeds already stored or known
to fail are skipped): no duplicates. Ctrl-C or a killed worker leaves whole episodes only (the
store commits an episode by rewriting meta.json atomically); a dead worker is replaced and its
episode redone. ``workers=0`` runs one worker in this process without Ray.
"""

from __future__ import annotations

import logging
import sys
import time
from dataclasses import dataclass, field
from typing import Iterator

from fvla_rl.data.store import EpisodeStore, StoreMeta, format_summary

log = logging.getLogger(__name__)


@dataclass
class CollectConfig:
    tasks: list[str] = field(default_factory=lambda: ["PickCube", "PushCube"])
    episodes_per_task: int = 2
    workers: int = 2  # Ray actors; 0 = one in-process worker, no Ray
    store: str = "data/store"
    resolution: int = 64
    control_mode: str = "pd_ee_delta_pose"
    lite_wrist_camera: bool | None = None  # None: on under software rendering
    seed: int = 0
    max_attempts_factor: int = 3  # give up on a task after factor * episodes_per_task + 5 failed seeds
    store_max_frames: int = 200_000
    ray_address: str | None = None  # e.g. "auto" to join a running Ray cluster
    progress: bool = True

    def __post_init__(self):
        from fvla_rl.envs.maniskill import canonical_task

        self.tasks = [canonical_task(t) for t in self.tasks]  # unknown task -> clear error now
        if self.episodes_per_task < 0 or self.workers < 0:
            raise ValueError("episodes_per_task and workers must be >= 0.")


def plan_jobs(store: EpisodeStore, cfg: CollectConfig) -> tuple[Iterator[tuple[str, int]], dict[str, int]]:
    """Pending ``(task, seed)`` jobs, round-robin over tasks, and how many episodes each task lacks."""
    done = store.seeds_done()
    failed = {(t, s) for t, seeds in store.meta.failed_seeds.items() for s in seeds}
    have = {t: sum(1 for e in store.meta.episodes if e.task == t) for t in cfg.tasks}
    need = {t: max(0, cfg.episodes_per_task - have[t]) for t in cfg.tasks}
    budget = cfg.max_attempts_factor * cfg.episodes_per_task + 5

    def gen():
        for k in range(budget):
            for t in cfg.tasks:
                if need[t] and (t, cfg.seed + k) not in done and (t, cfg.seed + k) not in failed:
                    yield t, cfg.seed + k

    return gen(), need


def collect(cfg: CollectConfig) -> EpisodeStore:
    """Collect demonstrations into ``cfg.store`` until every task has ``episodes_per_task``."""
    from tqdm.auto import tqdm

    from fvla_rl.collectors.pool import WorkerPool
    from fvla_rl.envs.maniskill import instruction_for

    store = EpisodeStore.create(
        cfg.store,
        StoreMeta(resolution=cfg.resolution, control_mode=cfg.control_mode, max_frames=cfg.store_max_frames),
        exist_ok=True,
    )
    jobs, need = plan_jobs(store, cfg)
    remaining = dict(need)
    total = sum(need.values())
    if not total:
        log.info("store %s already holds %d episodes per task", cfg.store, cfg.episodes_per_task)
        return store
    pool = WorkerPool(cfg.workers, dict(resolution=cfg.resolution, control_mode=cfg.control_mode,
                                        lite_wrist_camera=cfg.lite_wrist_camera), ray_address=cfg.ray_address)
    bar = tqdm(total=total, desc="collect", unit="ep", disable=not cfg.progress, dynamic_ncols=True)
    t0, frames, attempts = time.perf_counter(), 0, 0
    try:
        for res in pool.run(jobs, "demo", stop=lambda job: remaining[job[0]] == 0):
            attempts += 1
            if not res.ok:
                store.mark_failed(res.task, res.seed)
            elif remaining[res.task] > 0:  # an in-flight job may finish after its task completed
                store.meta.control_freq = store.meta.control_freq or res.info["control_freq"]
                store.append_episode(res.episode, task=res.task, instruction=instruction_for(res.task),
                                     seed=res.seed, worker=res.worker, source="motion_planning",
                                     privileged_layout=res.info.get("privileged_layout"))
                remaining[res.task] -= 1
                frames += res.info["length"]
                bar.update(1)
            dt = time.perf_counter() - t0
            bar.set_postfix(ep_s=f"{bar.n / dt:.2f}", fr_s=f"{frames / dt:.1f}", tried=attempts,
                            restarts=pool.restarts)
            if not any(remaining.values()):
                break
    except KeyboardInterrupt:
        bar.close()
        print(f"\ninterrupted: {store.path} holds {len(store)} whole episodes; rerun the same command to "
              "continue.", file=sys.stderr)
        raise
    finally:
        bar.close()
        pool.shutdown()
    short = {t: n for t, n in remaining.items() if n}
    if short:
        log.warning("gave up on %s after the seed budget (planner or conversion failures)", short)
    store.meta.provenance.setdefault("collect", []).append(
        dict(tasks=cfg.tasks, workers=cfg.workers, seed=cfg.seed, seconds=round(time.perf_counter() - t0, 1),
             frames=frames, attempts=attempts, worker_restarts=pool.restarts))
    store.commit()
    return store


def _hydra_main():
    import hydra
    from omegaconf import OmegaConf

    from fvla_rl.config import CONF_DIR, register_configs

    register_configs()

    @hydra.main(config_path=str(CONF_DIR), config_name="collect", version_base="1.3")
    def main(dcfg) -> None:
        cfg = CollectConfig(**OmegaConf.to_container(dcfg, resolve=True))
        try:
            store = collect(cfg)
        except KeyboardInterrupt:
            sys.exit(130)
        print(format_summary(store.summary()))

    main()


if __name__ == "__main__":
    _hydra_main()
