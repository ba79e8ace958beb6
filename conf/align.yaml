# Stage `align` (fvla_rl/stages/align.py): L_2 = align_weight * ||M_f - F_a||^2 + L_A, teacher frozen.
# align_weight=0 trains the wo/ JVPM baseline. beta decays along a cosine from align_weight to align_weight_end.
defaults:
  - align_schema
  - common/output   # Hydra's record, in the directory the run writes (hydra.run.dir below)
  - _self_
  - model: cpu   # student preset: cpu (tiny Qwen3-VL, this file's values) | paper (Qwen3-VL-4B from pretrained_path; batch 256, lr 1e-5, 5,000 warm-up)
  - head: flow   # the student's head: flow | oft

store: data/store
# several stores mixed by weight, each normalised with its own statistics (replaces `store`):
#   'stores=[{path: data/store, weight: 0.7}, {path: data/libero, weight: 0.3}]'
stores: []
teacher: runs/pretrain/default/model   # a pretrain model directory (unused when align_weight=0)
name: default
run_root: runs
experiment: default
pretrained_path: null   # local Qwen3-VL-4B-Instruct directory for model=paper
align_weight: 1.0   # beta at step 0
align_weight_end: 0.0   # beta at the last step (cosine decay)
tokens: cache   # the teacher's input: cache | pixels
teacher_cache: true   # M_f of every latent-cache window precomputed once into <store>/teacher_cache/ (ignored with tokens=pixels)
teacher_cache_dtype: float16   # float16 | float32 storage of the cached M_f
horizon: 17
frames: null
state_aux_weight: 0.0     # > 0 (head=oft): the action queries also predict the privileged xyz of state_aux_fields (training only)
state_aux_fields: [cube]  # privileged fields (fvla_rl/envs/privileged.py) whose positions the auxiliary loss predicts
# windows, pixels and proprio: the same for both students and the reference (fvla_rl/stages/policy_training.py)
window_stride: 4          # windows every 4 frames of each episode: the latent cache's grid (tokenizer cache_stride), which must hold it
shift: 4                  # random-shift augmentation of the current views, +-4 px (training batches only); 0: off
proprio: true             # the action head reads the proprioception
proprio_dropout: 0.0      # fraction of training samples whose proprio is set to its mean (the views must carry the rest)
steps: 300
batch_size: 16
lr: 1e-3
weight_decay: 0.01
warmup_steps: 100
min_lr_ratio: 0.1
grad_clip: 1.0
ema_decay: 0.0            # > 0: a moving average of the weights, validated as val_ema/* and saved as the model (model_raw: the last step's)
norm_mode: quantile
holdout_fraction: 0.1
val_every: 50
val_batches: 2
# closed-loop evaluation during training, keeping model_best/ + best.json by success (docs/stages/align.md).
# Off by default: one evaluation of 5 episodes x 2 tasks costs minutes on a CPU.
eval_every: null          # every N steps and at the last step; null: off
eval_episodes: 5          # per task of the store
eval_seed: 200000         # validation seeds eval_seed.. (model selection); evaluate's test seeds are 100000..199999
eval_workers: 2           # Ray actors, kept alive between evaluations; 0 = in this process
eval_execute_steps: 8     # env steps per chunk before replanning, as evaluate's execute_steps
eval_max_steps: null      # null: the imitation limit, as evaluate's max_steps
eval_allow_render_mismatch: false  # true: evaluate a store rendered on a GPU on a machine without CUDA anyway
checkpoint_every: 100
log_every: 10
seed: 0
threads: 1
device: auto
precision: auto           # auto: bf16 autocast on CUDA, fp32 on the CPU | bf16 | fp32
grad_accum: 1             # micro-batches per step; batch_size is the global batch (docs/distributed.md)
parallel: ddp             # several ranks: ddp (replicas) | fsdp (FSDP2 shards; the paper-size student)
logger: wandb
wandb_mode: offline
progress: true

hydra:
  searchpath: [pkg://fvla_rl.conf.pretrain_align]   # the options of `model` (conf/pretrain_align/model/)
  run:
    dir: ${run_root}/align/${name}   # the run directory
