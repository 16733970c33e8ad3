"""Simulation: the DeepMimic humanoid imitation environment in pybullet, clips, rewards, features.

Importing this package registers two gymnasium ids:
- `dish/HumanoidImitation-v0` (`HumanoidImitationEnv`): actions are raw DeepMimic PD targets, the
  observation box is unbounded; what dishctl's own PPO trains on;
- `dish/HumanoidImitationNormalized-v0` (`HumanoidImitationNormalizedEnv`): actions in [-1, 1]
  (DeepMimic's action offset and scale applied inside) and a finite observation box, for
  Stable-Baselines3's defaults.
`gymnasium.make(ENV_ID, config=EnvConfig(...))`. Both print nothing: pybullet's C-level output is
silenced unless `quiet=False` is passed or DISHCTL_VERBOSE=1 is set (dishctl.quiet).
"""

import gymnasium as _gym

from dishctl.quiet import quiet_c_output as _quiet

with _quiet():  # pybullet prints its build banner at C level when first imported
    import pybullet as _pybullet  # noqa: F401

ENV_ID = "dish/HumanoidImitation-v0"
ENV_ID_NORMALIZED = "dish/HumanoidImitationNormalized-v0"

if ENV_ID not in _gym.registry:
    _gym.register(id=ENV_ID, entry_point="dishctl.sim.env:HumanoidImitationEnv")
if ENV_ID_NORMALIZED not in _gym.registry:
    _gym.register(id=ENV_ID_NORMALIZED, entry_point="dishctl.sim.env:HumanoidImitationNormalizedEnv")
