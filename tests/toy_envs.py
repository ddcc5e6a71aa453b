"""Small PettingZoo ParallelEnvs shared by the tests."""

from __future__ import annotations

import numpy as np
from pettingzoo import ParallelEnv


class FiveStepEnv(ParallelEnv):
    """Base of the toy envs: every agent observes ``t / 5`` (2 floats) and the episode truncates after 5 steps;
    subclasses give the spaces and the reward of a step."""

    max_cycles = 5

    def reward(self, actions: dict) -> float:
        raise NotImplementedError

    def reset(self, seed=None, options=None):
        self.t, self.agents = 0, list(self.possible_agents)
        return {a: np.zeros(2, np.float32) for a in self.agents}, {a: {} for a in self.agents}

    def step(self, actions):
        reward = self.reward(actions)
        self.t += 1
        done = self.t >= self.max_cycles
        obs = {a: np.full(2, self.t / self.max_cycles, np.float32) for a in self.agents}
        out = (
            obs,
            {a: reward for a in self.agents},
            {a: False for a in self.agents},
            {a: done for a in self.agents},
            {a: {} for a in self.agents},
        )
        if done:
            self.agents = []
        return out
