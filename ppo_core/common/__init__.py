"""The floor everything stands on: bounded reading of untrusted input, atomic files, the records a run
emits, the choice lists, processes, lab paths, the code version. It imports nothing else of ppo_core.
"""
