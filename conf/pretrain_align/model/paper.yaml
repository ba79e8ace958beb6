# @package _global_
# model=paper for pretrain / align: the paper preset (224x224 views, Wan2.2 tokens, Qwen3-VL-4B student, chunk 16,
# see fvla_rl.models.presets.get_preset) and the paper's training protocol (appendix "Training Protocol": batch 256,
# base lr 1e-5, 5,000 linear warm-up steps; 17-frame clips).
model:
  name: paper
batch_size: 256
lr: 1e-5
warmup_steps: 5000
horizon: 17
