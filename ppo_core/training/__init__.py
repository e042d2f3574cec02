"""The training loop (the Trainer), its weight loads, and its second worker process (workers=2).
"""
