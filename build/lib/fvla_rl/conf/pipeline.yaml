# Stage `pipeline` (fvla_rl/stages/pipeline.py): collect -> tokenizer -> pretrain -> align w/ and wo/ JVPM ->
# evaluate both. The embedded default: PickCube + PushCube, two Ray workers, 64x64, CPU scale.
defaults:
  - pipeline_schema
  - _self_

root: runs/pipeline
tasks: [PickCube, PushCube]
episodes_per_task: 10
workers: 2
resolution: 64
tokenizer_steps: null     # null: conf/tokenizer.yaml's
pretrain_steps: 300
align_steps: 200
align_weight: 1.0         # beta of the w/ JVPM student (cosine-decayed to 0); the baseline runs with 0
head: flow
eval_episodes: 10
execute_steps: 8
seed: 0
logger: wandb             # offline: files under each run directory
progress: true

hydra:
  run:
    dir: outputs/pipeline/${now:%Y-%m-%d_%H-%M-%S}
