# Stage `evaluate` (fvla_rl/stages/evaluate.py): closed-loop ManiSkill episodes of a trained policy on Ray workers.
defaults:
  - evaluate_schema
  - common/output   # Hydra's record, in the directory the run writes (hydra.run.dir below)
  - _self_

policy: runs/align/default/model   # a model directory written by `fvla align`
store: data/store                  # the training store: default tasks, resolution, seeds to avoid
tasks: []                          # empty: the store's tasks
episodes_per_task: 10
seed: 100000                       # seeds seed .. seed+episodes_per_task-1, disjoint from the store's
allow_seed_overlap: false
execute_steps: 8                   # env steps per chunk before replanning (of the 16-step chunk)
temporal_ensemble: null            # ACT's temporal ensembling m (e.g. 0.01): needs execute_steps=1; null: off
max_steps: null                    # episode limit; null: the imitation limit (100 for PushCube / PickCube, else 2x ManiSkill's)
resolution: null                   # null: the store's
workers: 2
videos_per_task: 2
name: default
run_root: runs
ray_address: null
normalizer_store: null   # a mixture-trained policy: the store whose statistics act on every task (needed for a task in none of its stores)
allow_render_mismatch: false  # true: evaluate a store rendered on a GPU (sapien_cuda) on a machine without CUDA anyway
progress: true

hydra:
  run:
    dir: ${run_root}/evaluate/${name}   # the run directory
