# @package _global_
# Hydra's output, the same for every stage: each conf/<stage>.yaml lists this file in its defaults (before its _self_).
hydra:
  # under torchrun only rank 0 writes Hydra's record (null elsewhere)
  output_subdir: ${fvla.rank0:.hydra}
