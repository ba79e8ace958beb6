# Stage `pipeline` (fvla_rl/stages/pipeline.py): collect -> tokenizer -> pretrain -> align w/ and wo/ JVPM ->
# evaluate both. The embedded default: PickCube + PushCube, two Ray workers, 64x64, CPU scale.
defaults:
  - pipeline_schema
  - common/output   # Hydra's record, in the directory the run writes (hydra.run.dir below)
  - _self_
  - model: cpu   # cpu (this file's values) | paper (every stage at the paper preset: set vae_path and vlm_path)
  - head: oft    # oft | flow, for pretrain and both students (oft: the cpu student reads its image tokens, docs/results.md "Levers")
  # the ablations' variant knobs (launchers/ablate_*.sh) that are pretrain's groups, passed on only where they differ:
  - ablation: d      # Tab. 5: a (no pretraining: only the wo/ JVPM student) | b motor only | c no gate | d full
  - recon_frame: first   # Tab. 13: first | last (tokenizer cache and pretrain)

root: runs/pipeline
store: null               # an existing store (with its tokenizer + latent cache): skip collect and tokenizer (sweeps share one)
experiment: default       # wandb group of the training runs
tasks: [PickCube, PushCube]
episodes_per_task: 25
workers: 2
resolution: 64
tokenizer_steps: 150      # the compact VAE's fit (null: conf/tokenizer.yaml's 300): minutes go to demos and training
tokenizer_probe: false    # the tokenizer's linear probe (tokens -> object positions): a diagnostic, about a minute here
pretrain_steps: 300
align_steps: 1000          # at patch 4 (conf/pipeline/model/cpu.yaml): 20/30 PushCube validation scenes, 1,500 steps 17/30 (docs/results.md)
align_batch_size: 16      # both students' batch (align's batch_size); the long recipe uses 32 (docs/results.md "More demos")
align_weight: 1.0         # beta of the w/ JVPM student (cosine-decayed to 0); the baseline runs with 0
recon_weight: 1.0         # the paper's lambda (pretrain; Tab. 11)
# the ablations' other variant knobs (launchers/ablate_*.sh), passed on only where they differ from these defaults:
horizon: 17               # clip window in frames, 4N+1 (Fig. 5): tokenizer cache, pretrain, both students
frames: null              # frame strategy 2 | 5 | 9 | 17 (Tab. 16, Fig. 4); null: every frame of the window
encoding: clip            # Tab. 12: clip | per_frame (each frame encoded alone): tokenizer cache and pretrain
baseline: true            # also the wo/ JVPM student (beta = 0) and its evaluation
references: true          # the table's reference rows: the demonstrator (motion planner, same seeds) and the CNN reference policy
reference_steps: 2500     # the reference's steps at batch 32: a patch-4 student's 1,000 steps at batch 16 in wall time (0.145 s vs 0.35-0.38 s a step)
proprio_dropout: 0.3       # the students' (align): a third of training samples with their proprio at its mean, so the views must carry the rest
window_stride: 4          # the latent cache's stride and the windows every policy trains on
concurrent: 2             # the tokenizer fit and the trainings side by side, one process (one core) each; 1: one after the other
vae_path: null    # model=paper: the Wan2.2 VAE directory (the tokenizer's pretrained_path)
vlm_path: null    # model=paper: the Qwen3-VL-4B-Instruct directory (align's pretrained_path)
eval_episodes: 10
eval_max_steps: null      # the episode limit; null: the imitation limit (100 for PushCube / PickCube)
eval_seed: 100000         # every row's first scene seed: the test scenes; levers are chosen on the validation scenes (200000)
execute_steps: 8
ema_decay: 0.0            # the students' and the reference's moving average of the weights, saved as their model (0: off)
seed: 0
logger: wandb             # offline: files under each run directory
progress: true

hydra:
  searchpath: [pkg://fvla_rl.conf.pipeline]   # the options of `model` (conf/pipeline/model/)
  run:
    dir: ${root}   # the pipeline's root
