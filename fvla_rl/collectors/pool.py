"""A pool of episode workers (Ray actors, or one in-process worker) that replaces dead workers.

``WorkerPool.run(jobs, method)`` keeps every worker busy with one job at a time and yields results
as they finish. A worker whose process dies (killed, OOM, segfault in the renderer) is replaced by a
fresh actor and its job is resubmitted, so a job's episode is produced exactly once.
"""

from __future__ import annotations

import logging
from collections import deque
from typing import Iterable, Iterator

from fvla_rl.collectors.workers import EpisodeResult, EpisodeWorker, ray_worker_class
from fvla_rl.ray_init import init_ray  # also reached as fvla_rl.collectors.pool.init_ray by the stages (and tests)

log = logging.getLogger(__name__)


class WorkerPool:
    """``num_workers`` Ray actors (``num_workers=0``: one worker in this process, no Ray)."""

    def __init__(self, num_workers: int, worker_kwargs: dict, ray_address: str | None = None, max_restarts: int = 10):
        self.num_workers, self.worker_kwargs, self.max_restarts = num_workers, worker_kwargs, max_restarts
        self.restarts = 0
        if num_workers == 0:
            self._local = EpisodeWorker(0, **worker_kwargs)
            self.actors = []
        else:
            init_ray(num_cpus=num_workers, address=ray_address)
            self._cls = ray_worker_class()
            self.actors = [self._spawn(i) for i in range(num_workers)]

    def _spawn(self, idx: int):
        return self._cls.remote(idx, **self.worker_kwargs)

    def run(
        self, jobs: Iterable[tuple], method: str, stop=lambda job: False, parallel: int | None = None
    ) -> Iterator[EpisodeResult]:
        """Run ``getattr(worker, method)(*job)`` for every job; yield results in completion order.

        ``stop(job)`` is asked before a job is dispatched; True skips it (e.g. its task is complete).
        ``parallel`` uses only the first ``parallel`` workers (default: all).
        """
        jobs = iter(jobs)
        retry: deque = deque()

        def next_job():
            while retry:
                return retry.popleft()
            for job in jobs:
                if not stop(job):
                    return job
            return None

        if not self.actors:
            while (job := next_job()) is not None:
                yield getattr(self._local, method)(*job)
            return

        import ray
        from ray.exceptions import RayActorError

        in_flight: dict = {}  # ref -> (worker index, job)
        for idx in range(min(parallel or len(self.actors), len(self.actors))):
            job = next_job()
            if job is None:
                break
            in_flight[getattr(self.actors[idx], method).remote(*job)] = (idx, job)
        while in_flight:
            done, _ = ray.wait(list(in_flight), num_returns=1)
            ref = done[0]
            idx, job = in_flight.pop(ref)
            try:
                result = ray.get(ref)
            except RayActorError as exc:
                self.restarts += 1
                if self.restarts > self.max_restarts:
                    raise RuntimeError(f"workers died {self.restarts} times; last: {exc}") from exc
                log.warning("worker %d died (%s); replacing it and redoing job %s", idx, type(exc).__name__, job)
                self.actors[idx] = self._spawn(idx)
                retry.appendleft(job)
                result = None
            if result is not None:
                yield result
            job = next_job()
            if job is not None:
                in_flight[getattr(self.actors[idx], method).remote(*job)] = (idx, job)

    def shutdown(self) -> None:
        if self.actors:
            import ray

            for a in self.actors:
                ray.kill(a)
            self.actors = []
        else:
            self._local.close()
