"""A package that registers its envs on import, like the ones RL Zoo's --gym-packages names: the lab imports it
first when a run sets env_modules=tests.custom_env_registry."""

import gymnasium as gym

gym.register("PPOLabTest/BitFlipper-v0", entry_point="tests.custom_envs:BitFlipper", max_episode_steps=5)
