"""The hyperparameters: each declared once with ``hp()`` (ppo_config.py), checked (declaring.py), read from
files (files.py), turned into form specs (form.py); the named presets.
"""
