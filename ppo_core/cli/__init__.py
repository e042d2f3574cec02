"""The command line: ``python -m ppo_core`` (main.py and its sub-commands) and the ``ppo-lab`` launcher.
"""
