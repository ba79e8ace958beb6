# Stage `collect` (fvla_rl/stages/collect.py): motion-planning demos from Ray ManiSkill workers.
# The embedded default: two tasks, two Ray workers, 64x64 views, a small store.
defaults:
  - collect_schema
  - common/output   # Hydra's record, in the directory the run writes (hydra.run.dir below)
  - _self_
  - model: cpu   # cpu (this file's values) | paper (224x224 views)

tasks: [PickCube, PushCube]
episodes_per_task: 2
workers: 2                # Ray actors, one CPU each (at most the CPUs this machine can schedule); 0 = in-process
store: data/store
resolution: 64            # a positive multiple of 16 (the tokenizer VAE's factor)
control_mode: pd_ee_delta_pose
lite_wrist_camera: null   # null: the store's recorded setting when continuing one, else on under software rendering (no CUDA)
seed: 0
min_demo_steps: 5         # a demo that succeeds in fewer frames (solved at reset) is refused; its seed is recorded and skipped on reruns
settle_steps: 0           # steps recorded after a demo's first success (rest of the plan, then holding still; docs/data-engine.md); 0: it ends there
store_max_frames: 200000  # capacity, fixed when the store is created
ray_address: null
progress: true

hydra:
  searchpath: [pkg://fvla_rl.conf.collect]   # the options of `model` (conf/collect/model/)
  run:
    dir: ${fvla.path:${store}}.collect   # beside the store: a store is created only in an empty directory
