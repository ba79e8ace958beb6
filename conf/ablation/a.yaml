# @package _global_
# ablation=a|b|c|d: the variants of the paper's Table 5 (fvla_rl.models.gating).
# (a) no future guidance: no pretraining (the student with align_weight=0), so pretrain refuses it.
ablation: no_future
