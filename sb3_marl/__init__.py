"""sb3_marl: MADDPG and Rec-MADDPG for Stable-Baselines3."""
__version__ = "0.1.0"
