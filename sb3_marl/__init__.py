"""sb3_marl: multi-agent off-policy RL (MADDPG, Rec-MADDPG) for Stable-Baselines3."""

from sb3_marl.maddpg import MADDPG
from sb3_marl.rec_maddpg import RecMADDPG

__version__ = "0.1.0"
__all__ = ["MADDPG", "RecMADDPG", "__version__"]
