# @package _global_
# model=paper for collect: the paper's 224x224 views (two cameras, as at the CPU scale).
resolution: 224
