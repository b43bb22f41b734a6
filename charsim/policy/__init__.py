"""The universal policy: training (SB3 SAC over a slot VecEnv) and the deployed controller.

Importing this package does not import torch or Stable-Baselines3; its modules do.
"""
