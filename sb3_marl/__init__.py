"""sb3_marl: multi-agent off-policy RL (MADDPG, Rec-MADDPG) for Stable-Baselines3."""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"
__all__ = ["MADDPG", "RecMADDPG", "__version__"]


def __getattr__(name: str) -> Any:
    # the algorithms import torch: loaded when first used, so that the zoo's command line answers a mistake at once
    if name == "MADDPG":
        from sb3_marl.maddpg import MADDPG

        return MADDPG
    if name == "RecMADDPG":
        from sb3_marl.rec_maddpg import RecMADDPG

        return RecMADDPG
    raise AttributeError(f"module 'sb3_marl' has no attribute {name!r}")
