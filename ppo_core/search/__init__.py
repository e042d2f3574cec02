"""Hyperparameter search over ordinary runs: grid, random, Optuna (with pruning) and population-based training.

Modules, one job each: ``spec`` (the sweep file and its validation), ``records`` (the sweeps tables),
``grid`` (grid/random queueing and the per-run summaries every method shares), ``optuna_search`` (an Optuna
study whose trials are runs), ``pbt`` (the PBT scheduler and runner), ``runner`` (drive any method to its
end on a RunManager), ``cli`` (``python -m ppo_core sweep FILE``). Import a name from the module that does its
job. Neither Optuna nor Ray is imported until a search needs it.
"""
