"""The rl-zoo-like runner: ``python -m sb3_marl.zoo --task spread`` (train) and ``python -m sb3_marl.zoo.enjoy``."""
