"""Speed benchmarks: throughput against the notebook, time to solve against Stable-Baselines3."""
