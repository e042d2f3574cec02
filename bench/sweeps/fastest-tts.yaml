# Issue 27: re-tune `fastest` with the lab's own seed-robust search (BENCHMARKS.md, "Issue 27").
# PPO_LAB_HOME=/tmp/lab nice -n 5 python -m ppo_core sweep bench/sweeps/fastest-tts.yaml   (--resume to go on)
name: fastest-tts
method: optuna
preset: fastest
config: {workers: 1, tensorboard: false, checkpoint_history_every: null, eval_every: 32768, eval_episodes: 10}
seeds: [0, 1, 2, 3, 4]
aggregate: iqm
objective: time_to_solve
trials: 6
sampler: {type: tpe, startup_trials: 3}
pruner: {type: median, startup_trials: 2}
max_concurrent: 2
space:
  learning_rate: {low: 0.00025, high: 0.0005, log: true}
  gae_lambda: {low: 0.96, high: 0.99}
  ent_coef: {low: 0.0, high: 0.01}
enqueue:
  - {learning_rate: 0.0003, gae_lambda: 0.98, ent_coef: 0.0}
