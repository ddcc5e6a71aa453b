"""MADDPG policies: feedforward actors and critics (thesis §4.1: 64-64, ReLU)."""

from sb3_marl.common.policies import MultiAgentPolicy


class MlpPolicy(MultiAgentPolicy):
    """Per agent an MLP actor ``mu_i(o_i)`` and an MLP centralized critic ``Q_i(o_1..o_n, a_1..a_n)``."""


__all__ = ["MlpPolicy"]
