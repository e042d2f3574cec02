"""Environments: making the (vector) envs a config names, reading their spaces, and the envs' solved thresholds.
"""
