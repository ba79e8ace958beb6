"""fvla_rl's Hydra configs, installed as the package ``fvla_rl.conf`` (loaded as ``pkg://fvla_rl.conf``)."""
