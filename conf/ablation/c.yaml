# @package _global_
# ablation=a|b|c|d: the variants of the paper's Table 5 (fvla_rl.models.gating).
# (c) split + reconstruction without the gate.
ablation: split_no_gate
