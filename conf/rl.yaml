# Stage `rl` (fvla_rl/stages/rl.py): PPO fine-tuning of a post-trained student on one ManiSkill task (docs/stages/rl.md).
# One env step of the workers is one executed chunk (execute_steps actions); its reward is the chunk's discounted return.
defaults:
  - rl_schema
  - common/output   # Hydra's record, in the directory the run writes (hydra.run.dir below)
  - _self_
  - model: cpu   # cpu (this file's values: Ray workers, one CPU env each) | paper (224x224, 64 batched GPU envs, CUDA)

policy: runs/pipeline/align/jvpm/model   # a student model directory (align's model/; this one: the README's `fvla pipeline`)
store: runs/pipeline/store         # the student's training store: resolution, and the seeds evaluation avoids
task: PushCube
name: default
run_root: runs
experiment: default
iterations: 10            # collect -> learn -> push weights
workers: 2                # Ray workers, one ManiSkill env each
frames_per_batch: 128     # chunks per iteration over all workers (a multiple of workers); 32 starved the critic
execute_steps: 8          # k: env steps per chunk before the policy acts again
reward: normalized_dense  # normalized_dense (ManiSkill's shaped reward, [0, 1] per step) | sparse (1 on success)
success_bonus: null       # + this on the step that succeeds; null: 1 / (1 - gamma) (envs/chunks.py SuccessBonus); 0: none
max_steps: null           # episode limit in env steps (training and both evaluations); null: the imitation limit (100 for PushCube)
resolution: null          # null: the store's
gamma: 0.99               # per env step: a chunk of n steps bootstraps with gamma^n
lmbda: 0.95               # GAE lambda over chunks
epochs: 4
minibatch_size: 32        # drawn without replacement (TorchRL replay buffer): every chunk once per epoch
lr: null                  # the actor (student, head); null: the head's default (stages/rl.py HEAD_DEFAULTS: oft 1e-5, flow 5e-6)
sigma_lr: 1e-3            # the noise scale's own optimiser group (no weight decay)
critic_lr: 3e-4
weight_decay: 0.0
grad_clip: 1.0            # max gradient norm, actor and critic clipped separately
clip_epsilon: null        # null: the head's default (oft 0.2, flow 0.15)
entropy_coef: 0.0
critic_coef: 0.5
kl_coef: 0.0              # > 0: KL anchor to the initial policy (loads a frozen copy)
init_std: null            # initial Gaussian std (OFT) / per-step noise scale (flow), normalised units; null: oft 0.1, flow 0.05
value_norm: true          # the critic learns value targets normalised by running statistics (PopArt-style)
critic_warmup: 3          # first iterations train only the critic
train_backbone: true      # false: freeze the VLM; the head, noise scale and critic still train
sync: true                # false: asynchronous collection (stale batches are counted)
num_envs: 1               # > 1: ManiSkill's batched GPU env in this process (CUDA) instead of Ray workers
eval_episodes: 10         # held-out episodes before and after (0: off)
eval_seed: 100000         # evaluate's test seeds
eval_workers: 2
allow_render_mismatch: false  # true: run on a store rendered on a GPU on a machine without CUDA anyway
checkpoint_every: 5
seed: 0
threads: 1
device: auto
logger: wandb
wandb_mode: offline
progress: true
tags: []
ray_address: null         # join an existing Ray cluster ("auto"); null: a local Ray

hydra:
  searchpath: [pkg://fvla_rl.conf.rl]   # the options of `model` (conf/rl/model/)
  run:
    dir: ${run_root}/rl/${name}   # the run directory
