"""PPO itself: the networks, the loss (loss.py) and the update (ppo.py), the two gradient engines, rollout
collection, the buffer with GAE, normalisation, and the health watchdog. Nothing here touches the disk.
"""
