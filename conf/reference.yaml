# Stage `reference` (fvla_rl/stages/reference.py): the plain visuomotor reference policy (small CNN per view +
# proprio -> chunk) on the students' store, windows, normaliser and augmentation. The other fields take the
# schema's defaults (ReferenceStageConfig and the PolicyTrainConfig / TrainLoopConfig it extends); values written
# here equal the schema's (tests/test_config.py checks it).
defaults:
  - reference_schema
  - common/output   # Hydra's record, in the directory the run writes (hydra.run.dir below)
  - _self_

store: data/store
steps: 2000               # a batch-32 step costs about a student's batch-16 step; the pipeline sets its own reference_steps
batch_size: 32
lr: 3e-4
warmup_steps: 100
checkpoint_every: 500
val_every: 250

hydra:
  run:
    dir: ${run_root}/reference/${name}   # the run directory
