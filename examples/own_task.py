"""An own task for the zoo: a PettingZoo ParallelEnv with Discrete actions and observations of different sizes.

Train it by its factory, or by the name this module registers when ``--gym-packages`` imports it::

    PYTHONPATH=examples python -m sb3_marl.zoo --task own_task:make_env --algo maddpg -n 20000
    PYTHONPATH=examples python -m sb3_marl.zoo --gym-packages own_task --task pointer --env-kwargs n_targets:4

``pointer`` is a discrete speaker-listener: a target is drawn at reset; the ``guide`` sees it (one-hot) and sends
one of ``n_targets`` messages; the ``pointer`` sees the last message (one-hot) and the time left, and points at one
of ``n_targets`` targets. Both are rewarded +1 on every step the pointer points at the target; an episode that
ends pointing at it is a success (``info["is_success"]``). Pointing at random succeeds 1 / ``n_targets`` of the time.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from sb3_marl.envs import register_task


class PointerEnv(ParallelEnv):
    """Two agents, ``max_cycles`` steps, a shared reward (see the module's docstring)."""

    metadata = {"name": "pointer_v0"}

    def __init__(self, n_targets: int = 3, max_cycles: int = 5) -> None:
        if n_targets < 2 or max_cycles < 1:
            raise ValueError(f"n_targets must be >= 2 and max_cycles >= 1, got {n_targets}, {max_cycles}")
        self.n_targets, self.max_cycles = n_targets, max_cycles  # max_cycles: the episode length both algorithms read
        self.possible_agents = ["guide", "pointer"]
        self.agents: list[str] = []
        self._observation_spaces = {
            "guide": spaces.Box(0.0, 1.0, (n_targets,), np.float32),
            "pointer": spaces.Box(0.0, 1.0, (n_targets + 1,), np.float32),
        }
        self._rng = np.random.default_rng()

    def observation_space(self, agent: str) -> spaces.Space:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return spaces.Discrete(self.n_targets)

    def _observations(self, message: int | None) -> dict[str, np.ndarray]:
        guide = np.eye(self.n_targets, dtype=np.float32)[self.target]
        heard = np.zeros(self.n_targets + 1, np.float32)
        if message is not None:
            heard[message] = 1.0
        heard[-1] = 1.0 - self.t / self.max_cycles
        return {"guide": guide, "pointer": heard}

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.agents, self.t = list(self.possible_agents), 0
        self.target = int(self._rng.integers(self.n_targets))
        return self._observations(None), {a: {} for a in self.agents}

    # Optional: with these two, a zoo run resumes exactly, mid-episode (otherwise it resumes in new episodes).
    def get_state(self) -> dict:
        return {"t": self.t, "target": self.target, "agents": list(self.agents), "rng": self._rng.bit_generator.state}

    def set_state(self, state: dict) -> None:
        self.t, self.target, self.agents = state["t"], state["target"], list(state["agents"])
        self._rng.bit_generator.state = state["rng"]

    def step(self, actions: dict[str, int]):
        hit = int(actions["pointer"]) == self.target
        self.t += 1
        done = self.t >= self.max_cycles
        observations = self._observations(int(actions["guide"]))
        infos = {a: ({"is_success": hit} if done else {}) for a in self.agents}
        out = (
            observations,
            {a: float(hit) for a in self.agents},
            {a: False for a in self.agents},
            {a: done for a in self.agents},
            infos,
        )
        if done:
            self.agents = []
        return out


def make_env(n_targets: int = 3, max_cycles: int = 5) -> PointerEnv:
    """The task's factory: what ``--task own_task:make_env`` calls with ``--env-kwargs``."""
    return PointerEnv(n_targets=n_targets, max_cycles=max_cycles)


register_task("pointer", make_env)
