# Stage `pretrain` (fvla_rl/stages/pretrain.py): Joint Visuomotor Pretraining, L_1 = recon_weight * L_I + L_A.
# The embedded default is the CPU one: the cpu model preset on the store's latent cache, a few hundred steps.
# Config groups (YAML files: conf/pretrain_align/model/, conf/head/, conf/ablation/, conf/recon_frame/), chosen like
# fields: model=cpu|paper head=flow|oft ablation=a|b|c|d recon_frame=first|last. model=paper sets the paper's batch 256,
# lr 1e-5, 5,000 warm-up steps on top of this file.
defaults:
  - pretrain_schema
  - common/output   # Hydra's record, in the directory the run writes (hydra.run.dir below)
  - _self_
  - model: cpu            # cpu (this file's values) | paper
  - head: flow            # flow (GR00T-style) | oft (OFT-style)
  - ablation: d           # Table 5: a (no pretraining) | b motor only | c split, no gate | d full JVPM
  - recon_frame: first    # first | last (Table 13)

store: data/store
# several stores mixed by weight, each normalised with its own statistics (replaces `store`):
#   'stores=[{path: data/store, weight: 0.7}, {path: data/libero, weight: 0.3}]'
stores: []
name: default             # run directory: <run_root>/pretrain/<name>
run_root: runs
experiment: default       # wandb group
recon_weight: 1.0         # the paper's lambda
tokens: cache             # cache (from `fvla tokenizer`) | pixels (VAE in the loop)
tokenizer_dir: null       # null: <store>/tokenizer/compact
horizon: 17
frames: null
encoding: clip            # Table 12: clip (the 3D VAE over the window) | per_frame (each frame on its own)
steps: 300
batch_size: 32
lr: 0.0003
weight_decay: 0.01
warmup_steps: 30
min_lr_ratio: 0.1
grad_clip: 1.0
ema_decay: 0.0            # > 0: a moving average of the weights, validated as val_ema/* and saved as the model (model_raw: the last step's)
norm_mode: quantile       # quantile (q01/q99 -> [-1, 1]) | mean_std
holdout_fraction: 0.1
val_every: 50
val_batches: 4
checkpoint_every: 100
log_every: 10
seed: 0
threads: 1
device: auto
precision: auto           # auto: bf16 autocast on CUDA, fp32 on the CPU | bf16 | fp32
grad_accum: 1             # micro-batches per step; batch_size is the global batch (docs/distributed.md)
parallel: ddp             # several ranks: ddp (replicas) | fsdp (FSDP2 shards; the paper-size student)
logger: wandb             # wandb (offline, files in the run directory) | csv | none
wandb_mode: offline
progress: true

hydra:
  searchpath: [pkg://fvla_rl.conf.pretrain_align]   # the options of `model` (conf/pretrain_align/model/)
  run:
    dir: ${run_root}/pretrain/${name}   # the run directory
