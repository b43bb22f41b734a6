"""Standard RL interfaces over the world: Gymnasium (one ego) and PettingZoo (all agents).

Importing this package registers ``charsim/Roundabout-v0`` with Gymnasium::

    import gymnasium as gym
    env = gym.make("charsim.envs:charsim/Roundabout-v0")
"""

from __future__ import annotations

import gymnasium as gym

from charsim.envs.gym_env import RoundaboutEnv
from charsim.envs.pz_env import RoundaboutParallelEnv

ENV_ID = "charsim/Roundabout-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="charsim.envs.gym_env:RoundaboutEnv")

__all__ = ["ENV_ID", "RoundaboutEnv", "RoundaboutParallelEnv"]
