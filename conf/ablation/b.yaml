# @package _global_
# ablation=a|b|c|d: the variants of the paper's Table 5 (fvla_rl.models.gating).
# (b) motor tokens only.
ablation: motor_only
