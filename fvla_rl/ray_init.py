"""Start or join Ray once per process, for the episode workers (:mod:`fvla_rl.collectors`) and Ray Train
(:mod:`fvla_rl.runs.ray_train`). A leaf module: it imports nothing from fvla_rl, so both may use it without
importing each other (docs/architecture.md); Ray itself is imported only when called.
"""

from __future__ import annotations

import logging


def init_ray(num_cpus: int | None = None, address: str | None = None) -> None:
    """Start (or join) Ray; with Ray already up, check it has ``num_cpus`` CPUs for the workers.

    Each worker actor asks for one CPU: on a Ray with fewer CPUs than workers the extra actors would
    wait forever for a CPU, so that is an error here rather than a hang.
    """
    import ray

    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(
                num_cpus=num_cpus,
                log_to_driver=False,
                include_dashboard=False,
                configure_logging=True,
                logging_level=logging.WARNING,
            )
    have = ray.cluster_resources().get("CPU", 0)
    if num_cpus and have < num_cpus:
        raise RuntimeError(
            f"Ray is already running with {have:g} CPUs but {num_cpus} workers need one each: "
            "call fvla_rl.ray_init.init_ray(num_cpus=N) with the largest worker count first, "
            "ray.shutdown() before starting more workers, or join a cluster with enough CPUs."
        )
