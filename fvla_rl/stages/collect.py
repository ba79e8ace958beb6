"""Stage `collect`: Ray ManiSkill workers stream whole demonstration episodes into an episode store.

Run (defaults in ``conf/collect.yaml``: PickCube + PushCube, 2 workers, 64x64)::

    fvla collect                                   # or: python -m fvla_rl.stages.collect
    fvla collect tasks=[StackCube] episodes_per_task=20 workers=2 resolution=128 store=data/stack

Seeds: the k-th demonstration attempt of a task uses seed ``seed + k`` whatever the number of
workers or the order in which they finish. Episodes are committed in that job order (a result that
finishes early waits for the jobs before it), so a task keeps its lowest successful seeds and a
store's content depends only on the config, also across an interrupted run and its rerun.
Re-running the same command continues up to ``episodes_per_task`` (seeds already stored, known
to fail, or refused are skipped): no duplicates. A demo that succeeds within ``min_demo_steps`` frames (it
succeeded within its first few actions: the scene was solved at reset) is refused as a
demonstration: not stored, counted, and its seed recorded in the store's ``refused_seeds``.
``settle_steps=K`` records K more steps after each demo's first success (docs/data-engine.md "Settle
steps"); a store's demos all end one way, so a rerun with another K is refused.
Ctrl-C or a killed worker leaves whole episodes only (the store commits an episode by rewriting
meta.json atomically); a dead worker is replaced and its episode redone. ``workers=0`` runs one
worker in this process without Ray.

The store records its render settings (``meta.json: render``: the lite wrist camera and SAPIEN's
renderer, beside the resolution), decided by the driver for every worker; a rerun renders the
same way or is refused (:func:`render_for`).

The config is checked before anything is created: tasks (at least one, known, with a demonstration
source), episodes_per_task >= 1, resolution, workers against the CPUs this machine can schedule, and
the store path.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from fvla_rl import keys
from fvla_rl.data.store import EpisodeStore, StoreError, StoreFullError, StoreMeta, format_summary
from fvla_rl.machine import machine_info

log = logging.getLogger(__name__)


@dataclass
class CollectConfig:
    tasks: list[str] = field(default_factory=lambda: ["PickCube", "PushCube"])
    episodes_per_task: int = 2
    workers: int = 2  # Ray actors; 0 = one in-process worker, no Ray
    store: str = "data/store"
    resolution: int = 64
    control_mode: str = "pd_ee_delta_pose"
    lite_wrist_camera: bool | None = None  # None: the store's recorded setting, else on under software rendering
    seed: int = 0
    max_attempts_factor: int = 3  # give up on a task after factor * episodes_per_task + 5 failed seeds
    # a demo that succeeds in fewer frames was solved at (or next to) reset: refused, its seed recorded (refused_seeds)
    min_demo_steps: int = 5
    # steps recorded after a demo's first success (the rest of the plan, then holding still): 0 ends it at the success
    settle_steps: int = 0
    store_max_frames: int = 200_000
    ray_address: str | None = None  # e.g. "auto" to join a running Ray cluster
    progress: bool = True

    def __post_init__(self):
        from fvla_rl.envs.maniskill import canonical_task

        self.tasks = [canonical_task(t) for t in self.tasks]  # unknown task -> clear error now
        self.validate()

    def validate(self) -> None:
        """Every setting that would fail later (in a worker, or at the first commit), refused now."""
        from fvla_rl.envs.demos import SUPPORTED_DEMO_TASKS
        from fvla_rl.models.tokenizer import SPATIAL_FACTOR

        # Empty work is refused rather than done: it used to create an empty store and report success, which
        # hides a typo in an override (tasks=[] or episodes_per_task=0 from a script's variable).
        if not self.tasks:
            raise ValueError("tasks=[]: name at least one task to collect demonstrations of, e.g. tasks=[PickCube].")
        if self.episodes_per_task < 1:
            raise ValueError(
                f"episodes_per_task={self.episodes_per_task}: it must be >= 1 (the demonstrations to collect per "
                "task), e.g. episodes_per_task=2."
            )
        if self.workers < 0:
            raise ValueError(f"workers={self.workers}: it must be >= 0 (0 runs one worker in this process).")
        no_demos = [t for t in self.tasks if t not in SUPPORTED_DEMO_TASKS]
        if no_demos:
            raise ValueError(
                f"no demonstration source for {', '.join(no_demos)}: `fvla collect` records ManiSkill's "
                f"motion-planning demos, which exist for {', '.join(sorted(SUPPORTED_DEMO_TASKS))}. To bring "
                "episodes of other tasks into a store, import a LeRobot dataset (`fvla import-lerobot ROOT "
                "STORE`) or roll out a policy (`EpisodeWorker.rollout`) and append its episodes."
            )
        if not isinstance(self.resolution, int) or self.resolution <= 0 or self.resolution % SPATIAL_FACTOR:
            raise ValueError(
                f"resolution={self.resolution!r}: it must be a positive multiple of {SPATIAL_FACTOR} (the "
                f"tokenizer's VAE downsamples frames {SPATIAL_FACTOR}x), e.g. 64 or 128."
            )
        cpus = len(os.sched_getaffinity(0))
        if self.ray_address is None and self.workers > cpus:
            raise ValueError(
                f"workers={self.workers} but this machine can schedule {cpus} CPUs, and each worker needs one "
                f"(renderer and physics are single-threaded): use workers<={cpus}, or ray_address=... to "
                "join a larger Ray cluster."
            )
        if self.min_demo_steps < 1:
            raise ValueError(
                f"min_demo_steps={self.min_demo_steps}: it must be >= 1 (demos shorter than this many frames are "
                "refused; 1 keeps every demo)."
            )
        if self.settle_steps < 0:
            raise ValueError(
                f"settle_steps={self.settle_steps}: it must be >= 0 (steps recorded after a demo's first success; 0 "
                "ends the demo at it)."
            )
        if self.store_max_frames <= 0:
            raise ValueError(f"store_max_frames must be positive, got {self.store_max_frames}.")
        store = Path(self.store)
        if store.exists() and not store.is_dir():
            raise ValueError(f"store={self.store} is a file, not a store directory: choose a directory path.")


def plan_jobs(store: EpisodeStore, cfg: CollectConfig) -> tuple[Iterator[tuple[str, int]], dict[str, int]]:
    """Pending ``(task, seed)`` jobs, round-robin over tasks, and how many episodes each task lacks."""
    done = store.seeds_done()
    failed = {
        (t, s)
        for known in (store.meta.failed_seeds, store.meta.refused_seeds)
        for t, seeds in known.items()
        for s in seeds
    }
    have = {t: sum(1 for e in store.meta.episodes if e.task == t) for t in cfg.tasks}
    need = {t: max(0, cfg.episodes_per_task - have[t]) for t in cfg.tasks}
    budget = cfg.max_attempts_factor * cfg.episodes_per_task + 5

    def gen():
        for k in range(budget):
            for t in cfg.tasks:
                if need[t] and (t, cfg.seed + k) not in done and (t, cfg.seed + k) not in failed:
                    yield t, cfg.seed + k

    return gen(), need


def render_for(store: EpisodeStore, cfg: CollectConfig) -> dict:
    """The render settings this collect's workers are told to use (and a new store records): the store's where it
    holds episodes rendered with recorded settings, else ``cfg.lite_wrist_camera`` and this machine's renderer.

    One store is one rendering: continuing a store with another camera model or renderer is refused, naming both.
    The driver decides for every worker, so workers on other machines (``ray_address``) render alike; a worker
    that cannot (``sapien_cuda`` without CUDA) fails with that message instead of falling back to the CPU."""
    from fvla_rl.envs.maniskill import render_settings, software_rendering

    recorded = store.meta.render if store.meta.episodes else None  # a store without episodes takes this command's
    if recorded is None:
        return render_settings(cfg.lite_wrist_camera)
    lite, backend = recorded["lite_wrist_camera"], recorded["render_backend"]
    if cfg.lite_wrist_camera is not None and cfg.lite_wrist_camera != lite:
        raise StoreError(
            f"the store at {store.path} was rendered with lite_wrist_camera={lite} but this command asks for "
            f"lite_wrist_camera={cfg.lite_wrist_camera}: one store is rendered one way. Leave lite_wrist_camera unset "
            "(null) to continue the store, or collect into a new store=... path."
        )
    if backend == "sapien_cuda" and software_rendering():
        raise StoreError(
            f"the store at {store.path} was rendered on a GPU (render_backend=sapien_cuda) and this machine has no "
            "CUDA (it renders with sapien_cpu): continue the store on a machine with CUDA, or collect into a new "
            "store=... path here."
        )
    return render_settings(lite, backend)


class DeferredInterrupt:
    """Ctrl-C (SIGINT) during collection: the first one is noted and raised as ``KeyboardInterrupt`` by :meth:`check`,
    which the loop calls between commits; a second one interrupts at once. With Python's default handling (the
    exception raised wherever the signal lands, often inside Ray's calls) a Ctrl-C was seen lost now and then: the run
    went on to its last episode and exited 0. Installed in the main thread only (elsewhere Python's handling stays)."""

    def __enter__(self) -> "DeferredInterrupt":
        import signal
        import threading

        self.requested, self._previous = False, None
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print(
            "\nCtrl-C: stopping after the episodes that have arrived are committed (Ctrl-C again to stop now)",
            file=sys.stderr,
        )

    def check(self) -> None:
        if self.requested:
            raise KeyboardInterrupt

    def __exit__(self, *exc) -> bool:
        import signal

        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
        return False


def check_proprio_layout(store: EpisodeStore) -> None:
    """A store with episodes must hold the proprio this collector records (qpos, qvel, task goal), else every new
    episode would be refused at its commit, minutes into the run."""
    from fvla_rl.envs.maniskill import PROPRIO_DIM

    shape = (store.meta.row_schema.get(keys.PROPRIO) or [[None]])[0]
    if store.meta.episodes and shape[-1] != PROPRIO_DIM:
        raise StoreError(
            f"{store.path} holds {shape[-1]}-d proprio and this collector records {PROPRIO_DIM}-d (qpos, qvel, "
            "then the task goal the cameras cannot see, fvla_rl.envs.maniskill.PROPRIO_FIELDS): it was "
            "collected by an earlier version. Collect into a new store=... (policies trained on this one "
            "still evaluate: they read the first entries of the proprio)"
        )


def check_settle_steps(store: EpisodeStore, cfg: CollectConfig) -> None:
    """A store's demos all end the same way: a rerun with another ``settle_steps`` is refused before any work."""
    recorded = store.meta.settle_steps or 0  # None: collected before it was recorded; its demos end at the success
    if store.meta.episodes and recorded != cfg.settle_steps:
        raise StoreError(
            f"the demos in {store.path} were recorded with settle_steps={recorded} and this command asks for "
            f"settle_steps={cfg.settle_steps}: one store's demos end one way. Pass settle_steps={recorded} to continue "
            "it, or collect into a new store=... path."
        )


def collect(cfg: CollectConfig) -> EpisodeStore:
    """Collect demonstrations into ``cfg.store`` until every task has ``episodes_per_task``.

    Returns the store with its writer lock released (readable).
    """
    store = EpisodeStore.create(
        cfg.store,
        StoreMeta(resolution=cfg.resolution, control_mode=cfg.control_mode, max_frames=cfg.store_max_frames),
        exist_ok=True,
    )
    try:
        _collect_into(store, cfg)
    except StoreFullError as exc:
        raise StoreFullError(
            f"{exc} With `fvla collect`: a new `store=` path and a larger `store_max_frames`."
        ) from exc
    finally:
        store.close()
    return store


def _collect_into(store: EpisodeStore, cfg: CollectConfig) -> None:
    from tqdm.auto import tqdm

    from fvla_rl.collectors.pool import WorkerPool
    from fvla_rl.envs.demos import demo_refusal
    from fvla_rl.envs.maniskill import PROPRIO_FIELDS, instruction_for

    jobs, need = plan_jobs(store, cfg)
    remaining = dict(need)
    total = sum(need.values())
    if not total:
        log.info("store %s already holds %d episodes per task", cfg.store, cfg.episodes_per_task)
        return
    # Commit in dispatch order: a result waits in `finished` until every job dispatched before it is done.
    dispatched: deque = deque()
    finished: dict[tuple[str, int], tuple[object, str | None]] = {}  # job -> (result, why it is refused or None)
    waiting_ok: Counter = Counter()  # finished successes not committed yet, per task

    def stop(job) -> bool:
        # every waiting success has a lower seed than `job`: enough of them already complete the task
        if remaining[job[0]] <= waiting_ok[job[0]]:
            return True
        dispatched.append(job)
        return False

    render = render_for(store, cfg)
    check_proprio_layout(store)
    check_settle_steps(store, cfg)
    if not store.meta.episodes:
        store.meta.render, store.meta.proprio_fields = render, PROPRIO_FIELDS
        store.meta.settle_steps = cfg.settle_steps
        store.commit()
    elif store.meta.render is None:  # its episodes' settings are unknown: recording ours would claim them for all
        log.warning(
            "the store at %s was collected before render settings were recorded: they stay unrecorded "
            "(meta.json render: null) and this run renders with %s",
            store.path,
            render,
        )
    pool = WorkerPool(
        cfg.workers,
        dict(resolution=cfg.resolution, control_mode=cfg.control_mode, settle_steps=cfg.settle_steps, **render),
        ray_address=cfg.ray_address,
    )
    bar = tqdm(total=total, desc="collect", unit="ep", disable=not cfg.progress, dynamic_ncols=True)
    t0, frames, attempts, failed, refused = time.perf_counter(), 0, 0, 0, 0
    with DeferredInterrupt() as interrupt:
        try:
            for res in pool.run(jobs, "demo", stop=stop):
                attempts += 1
                # judged on arrival: a refused demo must not count as a waiting success, or `stop` would skip the
                # seeds that replace it and the content would depend on finishing order
                refusal = demo_refusal(res.episode, cfg.min_demo_steps) if res.ok else None
                finished[(res.task, res.seed)] = res, refusal
                waiting_ok[res.task] += int(res.ok and refusal is None)
                while dispatched and dispatched[0] in finished:
                    r, refusal = finished.pop(dispatched.popleft())
                    waiting_ok[r.task] -= int(r.ok and refusal is None)
                    if not remaining[r.task]:  # a surplus job of a complete task: not part of the content
                        continue
                    if not r.ok:
                        store.mark_failed(r.task, r.seed)
                        failed += 1
                        continue
                    if refusal is not None:
                        store.mark_refused(r.task, r.seed)
                        refused += 1
                        log.info("refused the demo of %s seed %d: %s", r.task, r.seed, refusal)
                        continue
                    store.meta.control_freq = store.meta.control_freq or r.info["control_freq"]
                    store.append_episode(
                        r.episode,
                        task=r.task,
                        instruction=instruction_for(r.task),
                        seed=r.seed,
                        worker=r.worker,
                        source="motion_planning",
                        privileged_layout=r.info.get("privileged_layout"),
                    )
                    remaining[r.task] -= 1
                    frames += r.info["length"]
                    bar.update(1)
                dt = time.perf_counter() - t0
                bar.set_postfix(
                    ep_s=f"{bar.n / dt:.2f}",
                    fr_s=f"{frames / dt:.1f}",
                    tried=attempts,
                    failed=failed,
                    refused=refused,
                    restarts=pool.restarts,
                )
                interrupt.check()
                if not any(remaining.values()):
                    break
        except KeyboardInterrupt:
            bar.close()
            print(
                f"\ninterrupted: {store.path} holds {len(store)} whole episodes; rerun the same command to continue.",
                file=sys.stderr,
            )
            raise
        finally:
            bar.close()
            pool.shutdown()
    short = {t: n for t, n in remaining.items() if n}
    if short:
        log.warning("gave up on %s after the seed budget (planner or conversion failures, or refused demos)", short)
    log.info(
        "collect: %d episodes stored, %d seeds failed (planner or conversion), %d demos refused (shorter than "
        "min_demo_steps=%d frames) in %d attempts",
        total - sum(remaining.values()),
        failed,
        refused,
        cfg.min_demo_steps,
        attempts,
    )
    store.meta.provenance.setdefault("collect", []).append(
        dict(
            tasks=cfg.tasks,
            workers=cfg.workers,
            seed=cfg.seed,
            seconds=round(time.perf_counter() - t0, 1),
            frames=frames,
            attempts=attempts,
            failed=failed,
            refused=refused,
            min_demo_steps=cfg.min_demo_steps,
            settle_steps=cfg.settle_steps,
            worker_restarts=pool.restarts,
            machine=machine_info(),  # the driver's host (Ray workers on other hosts are not recorded)
            # the content after this run, to compare with another machine's store of the same seeds (fvla store-summary)
            digest=store.digest()["all"],
        )
    )
    store.commit()


def collect_and_report(cfg: CollectConfig) -> None:
    try:
        store = collect(cfg)
    except KeyboardInterrupt:
        raise SystemExit(130) from None  # collect() said what the store holds
    print(format_summary(store.summary()))


SCHEMA = CollectConfig  # what conf/collect.yaml is checked against (tests/test_config.py)


def main(argv: list[str] | None = None) -> None:
    from fvla_rl.config import run_stage

    run_stage("collect", collect_and_report, argv)


if __name__ == "__main__":
    main()
