"""fvla_rl.benchmarks."""
