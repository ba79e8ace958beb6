# @package _global_
# model=paper for the pipeline: every stage at the paper preset (needs vae_path and vlm_path).
model:
  name: paper
resolution: 224
