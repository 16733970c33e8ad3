"""Simulation: the DeepMimic humanoid imitation environment in pybullet, clips, rewards, features.

Importing this package registers the gymnasium id `dish/HumanoidImitation-v0`
(`gymnasium.make("dish/HumanoidImitation-v0", config=EnvConfig(...))`).
"""

import gymnasium as _gym

ENV_ID = "dish/HumanoidImitation-v0"

if ENV_ID not in _gym.registry:
    _gym.register(id=ENV_ID, entry_point="dishctl.sim.env:HumanoidImitationEnv")
