# @package _global_
# model=paper for the tokenizer: load the frozen Wan2.2 VAE from pretrained_path (no fitting).
preset: wan2.2
horizon: 17
