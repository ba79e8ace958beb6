"""fvla_rl: FutureVLA (joint visuomotor prediction) for VLA policies on TorchRL, Ray and ManiSkill3.

Importing this package is cheap: heavy dependencies (mani_skill, ray, wandb, transformers,
diffusers) are imported inside the functions that need them.
"""

__version__ = "0.1.0"
