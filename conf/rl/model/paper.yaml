# @package _global_
# model=paper for rl: the paper preset's student (224x224 views) fine-tuned on ManiSkill's batched GPU env (64 envs
# in one process, CUDA), 512 chunks per iteration; our choice, the paper does no RL.
resolution: 224
num_envs: 64
frames_per_batch: 512
minibatch_size: 32
iterations: 200
critic_warmup: 5
eval_episodes: 50
