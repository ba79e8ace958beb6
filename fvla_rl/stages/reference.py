"""Stage `reference`: the plain visuomotor reference policy that every results table reads the students against
(design "evaluate": the floor a VLA must clear).

    current views (2 x [3, R, R]) + proprio of each training window -> a small CNN per view + MLP -> 16-step chunk
    loss: masked L1 on the normalised chunk (:class:`fvla_rl.objectives.BCLoss`)

It trains with the students' machinery and data: the same loop (:func:`fvla_rl.runs.train.fit`: checkpoints, exact
resume, NaN stop, DDP), the same store split, windows (``window_stride``), normaliser, random-shift augmentation and
optional ``eval_every`` (:mod:`fvla_rl.stages.policy_training`), and its ``model/`` is a policy directory that
``fvla evaluate`` loads like a student's. No language, no VLM, no teacher. The pipeline gives it the students'
training time budget, not their step count: a step at batch 32 takes about as long as a student's at batch 16
(docs/stages/reference.md).

Run (defaults in ``conf/reference.yaml``)::

    fvla reference store=data/store steps=2000 name=cnn
    fvla evaluate policy=runs/reference/cnn/model store=data/store
"""

from __future__ import annotations

from dataclasses import dataclass, field

from fvla_rl.runs.train import TrainResult
from fvla_rl.stages.policy_training import PolicyTrainConfig


@dataclass
class ReferenceStageConfig(PolicyTrainConfig):
    """The fields of a policy's training plus the network's sizes
    (:class:`fvla_rl.models.reference.ReferenceConfig`)."""

    channels: list[int] = field(default_factory=lambda: [32, 64, 128, 128])  # conv widths per view (stride 2 each)
    view_features: int = 256
    width: int = 512
    layers: int = 2
    horizon: int = 17  # the window length the students use (only its mask is read here)
    # a step at batch 32 costs about a student step at batch 16; the pipeline sets reference_steps for the students'
    # wall time
    steps: int = 2000
    batch_size: int = 32
    warmup_steps: int = 100
    checkpoint_every: int = 500
    val_every: int = 250


def reference(cfg: ReferenceStageConfig) -> TrainResult:
    from fvla_rl.models.reference import ReferenceConfig, ReferencePolicyNet
    from fvla_rl.objectives import BCLoss
    from fvla_rl.runs.train import TrainData, make_normalizer
    from fvla_rl.stages.policy_training import PeriodicEvaluation, proprio_dim, train_policy

    # --- 1. data: the students' split, windows and normaliser
    data = TrainData.open(cfg)
    mix, store = data.mix, data.store
    evaluation = PeriodicEvaluation(cfg, store, data.ranks)
    streams, val_batches = data.windows(cfg, None, None, "none", pixels=True, stride=cfg.window_stride)
    normalizer = make_normalizer(mix, cfg.norm_mode)

    # --- 2. network and loss
    action_dim = int(store.meta.row_schema["action"][0][-1])
    net = ReferencePolicyNet(
        ReferenceConfig(
            channels=list(cfg.channels),
            view_features=cfg.view_features,
            width=cfg.width,
            layers=cfg.layers,
            action_dim=action_dim,
            proprio_dim=proprio_dim(cfg, mix),
            resolution=store.meta.resolution,
        )
    ).to(data.device)

    # --- 3. the students' optimiser, run directory and loop
    return train_policy(
        "reference", cfg, data, net, "policy", BCLoss(net, normalizer), normalizer, streams, val_batches, evaluation
    )


SCHEMA = ReferenceStageConfig  # what conf/reference.yaml is checked against (tests/test_config.py)


def main(argv: list[str] | None = None) -> None:
    from fvla_rl.config import run_stage

    run_stage("reference", reference, argv)


if __name__ == "__main__":
    main()
