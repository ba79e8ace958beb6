# Stage `tokenizer` (fvla_rl/stages/tokenizer.py): fit the compact VAE on the store's frames (or load
# wan2.2), report reconstruction PSNR, build the latent cache under <store>/latents/.
# The embedded default is the CPU one: compact widths 16, 300 steps of 4 five-frame clips at 64x64, object-weighted
# loss (measured in docs/stages/tokenizer.md).
defaults:
  - tokenizer_schema
  - common/output   # Hydra's record, in the directory the run writes (hydra.run.dir below)
  - _self_
  - model: cpu            # cpu (fit the compact VAE, this file's values) | paper (load Wan2.2 from pretrained_path)
  - recon_frame: first    # first | last (Table 13)

store: data/store
preset: compact           # compact: fit on the store | wan2.2: load pretrained_path, no fitting
pretrained_path: null     # wan2.2: dir with config.json (+ weights) or a pipeline dir with vae/
out: null                 # null: <store>/tokenizer/<preset>; Hydra's record goes there too (hydra.run.dir)
horizon: 17
frames: null              # frame-index strategy 2/5/9/17 (paper Tab. 16); null = every frame
encoding: clip            # Table 12: the cache's encoding, clip (3D VAE over the window) | per_frame (each frame alone)

# fit (compact only)
steps: 300
batch_size: 4
fit_frames: 5             # train on the first 5 of each clip's frames (~3x cheaper; see the stage docstring)
lr: 0.002
lr_schedule: constant     # constant | cosine (linear warm-up over warmup_steps, cosine to 5% of lr)
warmup_steps: 0
object_weight: 3.0        # extra loss weight on pixels that differ from the batch background (cube, goal, arm)
kl_weight: 1.0e-06
base_dim: 16
decoder_base_dim: 16
num_res_blocks: 1
holdout_fraction: 0.25    # every 4th episode id held out (split_episodes), at least one: PSNR and the probe
eval_clips: 4
seed: 0
force: false

# latent cache
build_cache: true
cache_stride: 4           # a window every 4 frames of each episode to its end: ceil(L/4) distinct training starts
cache_batch_size: 8
cache_dtype: float16

# probe (fvla_rl/stages/probe.py): ridge from a window's first latent frame to the object positions, held out
probe: true
probe_stride: 2

plots: true
threads: 1                # torch intra-op threads (0: torch default); 2 under contention measured 10x slower
progress: true

hydra:
  searchpath: [pkg://fvla_rl.conf.tokenizer]   # the options of `model` (conf/tokenizer/model/)
  run:
    dir: ${fvla.or:${out},${store}/tokenizer/${preset}}   # the tokenizer's out (null: <store>/tokenizer/<preset>)
