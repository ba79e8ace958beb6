"""The training stages on a Ray cluster through Ray Train's ``TorchTrainer`` (``ray_workers=N``).

    fvla pretrain store=/shared/store ray_workers=2                        # a private local Ray, 2 CPU workers
    fvla align store=... teacher=... ray_workers=8 ray_address=auto        # the cluster this node belongs to

Each Ray Train worker runs the same stage function as a torchrun rank: Ray Train creates the torch process group
(gloo on the CPU, NCCL with GPUs), :func:`fvla_rl.runs.distributed.init_ranks` reads the ranks from it, and
everything else (the per-rank sampler streams, rank 0's run directory, checkpoints, logging, resume) is the DDP
path of docs/distributed.md. The run directory must be on storage every worker's node sees.

Ray Train 2.61 imports ``ray.data``, which checks for pyarrow >= 23; our numpy < 2 pin (mplib) keeps pyarrow at 21.
We use no Ray Data, so that check is switched off here (``RAY_DISABLE_PYARROW_VERSION_CHECK=1``).
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, replace
from pathlib import Path

from fvla_rl.ray_init import init_ray


def in_ray_train() -> bool:
    """True inside a Ray Train worker (where the stage runs as one rank)."""
    return os.environ.get("FVLA_RAY_TRAIN_WORKER") == "1"


def run_on_ray_train(stage: str, fn, cfg):
    """Run ``fn(cfg)`` on ``cfg.ray_workers`` Ray Train workers; rank 0's result, rebuilt from its run directory."""
    os.environ.setdefault("RAY_DISABLE_PYARROW_VERSION_CHECK", "1")
    import torch
    from ray.train import RunConfig, ScalingConfig
    from ray.train.torch import TorchTrainer

    init_ray(None if cfg.ray_address else cfg.ray_workers, cfg.ray_address)
    run_root = Path(cfg.run_root).resolve()
    worker_cfg = asdict(replace(cfg, run_root=str(run_root), ray_workers=0, ray_address=None))
    schema = type(cfg)

    def loop(config: dict) -> None:  # on every worker
        os.environ["FVLA_RAY_TRAIN_WORKER"] = "1"
        fn(schema(**config))

    use_gpu = cfg.device != "cpu" and torch.cuda.is_available()
    trainer = TorchTrainer(
        loop,
        train_loop_config=worker_cfg,
        scaling_config=ScalingConfig(num_workers=cfg.ray_workers, use_gpu=use_gpu, resources_per_worker={"CPU": 1}),
        run_config=RunConfig(name=f"{stage}_{cfg.name}", storage_path=str(run_root / "ray_train")),
    )
    trainer.fit()
    run_dir = run_root / stage / cfg.name
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return run_dir, {k: v for r in rows for k, v in r.items()} if rows else {}
