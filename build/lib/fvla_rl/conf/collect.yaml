# Stage `collect` (fvla_rl/stages/collect.py): motion-planning demos from Ray ManiSkill workers.
# The embedded default: two tasks, two Ray workers, 64x64 views, a small store.
defaults:
  - collect_schema
  - _self_

tasks: [PickCube, PushCube]
episodes_per_task: 2
workers: 2
store: data/store
resolution: 64
control_mode: pd_ee_delta_pose
lite_wrist_camera: null   # null: on under software rendering (no CUDA)
seed: 0
store_max_frames: 200000
ray_address: null
progress: true

hydra:
  run:
    dir: outputs/collect/${now:%Y-%m-%d_%H-%M-%S}
