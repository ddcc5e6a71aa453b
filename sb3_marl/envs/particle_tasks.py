"""The thesis's cooperative particle tasks (thesis §3.3), built on mpe2's scenarios and ``SimpleEnv``.

The thesis modified the particle environments to be goal based: a shared shaped reward, a bonus of +10
on the step that reaches the goal, and termination on success (or truncation after ``max_cycles``).

``thesis_code=True`` gives the tasks as the thesis's numbers ran them, on its code's env fork
(``nicoring/multiagent-particle-envs``): per-agent rewards, spread's collision term that counts the agent itself,
velocity integrated before position, and the original MPE's movement sign. docs/deviations.md lists every row.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import pygame
from mpe2._mpe_utils.core import Agent, World
from mpe2._mpe_utils.simple_env import SimpleEnv
from mpe2.simple_reference.simple_reference import Scenario as ReferenceScenario
from mpe2.simple_speaker_listener.simple_speaker_listener import Scenario as SpeakerListenerScenario
from mpe2.simple_spread.simple_spread import Scenario as SpreadScenario
from pettingzoo import ParallelEnv

SUCCESS_BONUS = 10.0


def _dist(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.sum(np.square(a - b))))


#: the movement entries of a soft action reordered so that mpe2's decoding ``u = (a[2] - a[1], a[4] - a[3])``
#: gives the fork's (the original MPE's) ``u = (a[1] - a[2], a[3] - a[4])``
FORK_MOVE_ORDER = np.array([0, 2, 1, 4, 3])


def fork_world_step(world: World) -> None:
    """``World.step`` of the thesis code's env fork: velocity is damped and accelerated first, then the position
    moves with the new velocity (mpe2 moves the position with the previous velocity first, then updates it)."""
    p_force: list[Any] = [None] * len(world.entities)
    p_force = world.apply_action_force(p_force)
    p_force = world.apply_environment_force(p_force)
    for i, entity in enumerate(world.entities):
        if not entity.movable:
            continue
        entity.state.p_vel = entity.state.p_vel * (1 - world.damping)
        if p_force[i] is not None:
            entity.state.p_vel += (p_force[i] / entity.mass) * world.dt
        if entity.max_speed is not None:
            speed = np.sqrt(np.square(entity.state.p_vel[0]) + np.square(entity.state.p_vel[1]))
            if speed > entity.max_speed:
                entity.state.p_vel = entity.state.p_vel / speed * entity.max_speed
        entity.state.p_pos += entity.state.p_vel * world.dt
    for agent in world.agents:
        world.update_agent_state(agent)


class SpeakerListenerTask(SpeakerListenerScenario):
    """Cooperative communication: a static speaker sees the goal colour, the listener must reach the goal.

    Speaker obs: goal colour (3). Listener obs: own velocity (2), landmarks relative (6), speaker's comm (3).
    """

    goal_radius = 0.1

    def _goal_distance(self, world: World) -> float:
        speaker = world.agents[0]
        return _dist(speaker.goal_a.state.p_pos, speaker.goal_b.state.p_pos)

    def shared_reward(self, world: World) -> float:
        return -self._goal_distance(world)

    def agent_rewards(self, world: World, thesis_code: bool = False) -> list[float]:
        """Each agent's reward, bonus excluded: the shared one (the fork's per-agent rewards are equal here)."""
        return [self.shared_reward(world)] * len(world.agents)

    def is_success(self, world: World) -> bool:
        return self._goal_distance(world) < self.goal_radius


class ReferenceTask(ReferenceScenario):
    """Both agents speak and listen: each sees the colour of the landmark the OTHER agent must reach.

    Obs per agent: velocity (2), landmarks relative (6), the other's goal colour (3), the other's comm (10).
    """

    goal_radius = 0.1

    def _goal_distances(self, world: World) -> list[float]:
        # agent.goal_a is the OTHER agent, agent.goal_b the landmark that agent must reach.
        return [_dist(a.goal_a.state.p_pos, a.goal_b.state.p_pos) for a in world.agents]

    def shared_reward(self, world: World) -> float:
        return -float(sum(self._goal_distances(world)))

    def agent_rewards(self, world: World, thesis_code: bool = False) -> list[float]:
        """Each agent's reward, bonus excluded: the shared one (the fork's per-agent rewards are equal here)."""
        return [self.shared_reward(world)] * len(world.agents)

    def is_success(self, world: World) -> bool:
        return all(d < self.goal_radius for d in self._goal_distances(world))


class SpreadTask(SpreadScenario):
    """Cooperative navigation with communication instead of the other agents' positions (thesis §3.3.2).

    Obs per agent: velocity (2), landmarks relative (6), landmark colours (9), the other agents' comm (2 x 5).
    A landmark is covered when an agent overlaps it (distance < agent size + landmark size = 0.2).
    """

    dim_c = 5

    def make_world(self, N: int = 3) -> World:  # noqa: N803 (mpe2's name)
        world = super().make_world(N)
        world.dim_c = self.dim_c
        for agent in world.agents:
            agent.silent = False
            agent.collide = True
            agent.size = 0.15
        return world

    def observation(self, agent: Agent, world: World) -> np.ndarray:
        landmark_pos = [lm.state.p_pos - agent.state.p_pos for lm in world.landmarks]
        landmark_colour = [lm.color for lm in world.landmarks]
        comm = [other.state.c for other in world.agents if other is not agent]
        return np.concatenate([agent.state.p_vel] + landmark_pos + landmark_colour + comm)

    def _min_distances(self, world: World) -> list[float]:
        return [min(_dist(a.state.p_pos, lm.state.p_pos) for a in world.agents) for lm in world.landmarks]

    def colliding_pairs(self, world: World) -> int:
        agents = world.agents
        return sum(
            self.is_collision(agents[i], agents[j]) for i in range(len(agents)) for j in range(i + 1, len(agents))
        )

    def shared_reward(self, world: World) -> float:
        return -float(sum(self._min_distances(world))) - float(self.colliding_pairs(world))

    def fork_reward(self, agent: Agent, world: World) -> float:
        """The fork's reward of one agent, bonus excluded: minus the covering distances, and -1 for every agent
        that overlaps this one, the agent itself included (its distance to itself, 0, is below 0.3)."""
        return -float(sum(self._min_distances(world))) - float(sum(self.is_collision(a, agent) for a in world.agents))

    def agent_rewards(self, world: World, thesis_code: bool = False) -> list[float]:
        """Each agent's reward, bonus excluded: the text's shared one, or under ``thesis_code`` the fork's own."""
        if thesis_code:
            return [self.fork_reward(agent, world) for agent in world.agents]
        return [self.shared_reward(world)] * len(world.agents)

    def is_success(self, world: World) -> bool:
        agent_size = world.agents[0].size
        return all(d < agent_size + lm.size for d, lm in zip(self._min_distances(world), world.landmarks))


class _TaskSimpleEnv(SimpleEnv):
    """mpe2's ``SimpleEnv`` for a thesis task: spaces, action decoding and rendering come from mpe2."""

    metadata = {"render_modes": ["human", "rgb_array"], "is_parallelizable": True, "render_fps": 10}

    def close(self) -> None:
        # mpe2's close() calls pygame.quit(), which breaks the fonts of every other open env (a render env
        # next to training envs): close only this env's window.
        if self.renderOn:
            pygame.display.quit()
            self.renderOn = False
        self.screen = None


class ParticleTaskEnv(ParallelEnv):
    """A thesis task as a PettingZoo ``ParallelEnv`` with continuous (soft) actions.

    Every agent receives the same reward: the task's shaped reward, plus ``SUCCESS_BONUS`` on the step that
    succeeds. The episode terminates on success (also on the last step) and is truncated after
    ``max_cycles`` steps otherwise. ``infos[agent]["is_success"]`` is set on the final step.

    :param task: one of ``speaker_listener``, ``reference``, ``spread``
    :param max_cycles: steps per episode
    :param render_mode: ``None``, ``"rgb_array"`` or ``"human"``
    :param dynamic_rescaling: mpe2's rendering option
    :param thesis_code: the task as the thesis code's env fork has it (per-agent rewards, spread's self-collision
        term, the fork's integration order and movement sign; docs/deviations.md) instead of the thesis text's
    """

    metadata = {"render_modes": ["human", "rgb_array"], "is_parallelizable": True, "render_fps": 10}

    def __init__(
        self,
        task: str,
        max_cycles: int = 25,
        render_mode: str | None = None,
        dynamic_rescaling: bool = True,
        thesis_code: bool = False,
    ) -> None:
        if not isinstance(thesis_code, (bool, np.bool_)):
            raise ValueError(f"thesis_code must be True or False, got {thesis_code!r}")
        scenario = THESIS_SCENARIOS[task]()
        world = scenario.make_world()
        self.scenario = scenario
        self.raw_env = _TaskSimpleEnv(
            scenario=scenario,
            world=world,
            max_cycles=max_cycles,
            render_mode=render_mode,
            continuous_actions=True,
            dynamic_rescaling=dynamic_rescaling,
        )
        self.world = world
        self.task = task
        self.max_cycles = max_cycles
        self.thesis_code = bool(thesis_code)
        self.render_mode = render_mode
        self.metadata = dict(self.metadata, name=task)
        self.possible_agents = list(self.raw_env.possible_agents)
        self.agents: list[str] = []
        self._world_agents = list(world.agents)
        self._action_spaces = {a: self.raw_env.action_space(a) for a in self.possible_agents}
        self._movable_dim = world.dim_p * 2 + 1
        self.steps = 0

    def observation_space(self, agent: str):
        return self.raw_env.observation_space(agent)

    def action_space(self, agent: str):
        return self._action_spaces[agent]

    def _observations(self) -> dict[str, np.ndarray]:
        return {
            agent.name: self.scenario.observation(agent, self.world).astype(np.float32) for agent in self._world_agents
        }

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        self.raw_env.reset(seed=seed)
        self.agents = self.possible_agents[:]
        self.steps = 0
        return self._observations(), {agent: {} for agent in self.agents}

    def step(self, actions: dict[str, np.ndarray]):
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        for agent in self._world_agents:
            space = self._action_spaces[agent.name]
            action = np.clip(np.asarray(actions[agent.name], dtype=np.float32), space.low, space.high)
            scenario_action = []
            if agent.movable:
                move = action[: self._movable_dim]
                scenario_action.append(move[FORK_MOVE_ORDER] if self.thesis_code else move)
                action = action[self._movable_dim :]
            if not agent.silent:
                scenario_action.append(action)
            self.raw_env._set_action(scenario_action, agent, space)
        if self.thesis_code:
            fork_world_step(self.world)
        else:
            self.world.step()
        self.steps += 1
        self.raw_env.steps = self.steps

        success = bool(self.scenario.is_success(self.world))
        bonus = SUCCESS_BONUS if success else 0.0
        agent_rewards = self.scenario.agent_rewards(self.world, self.thesis_code)
        truncated = (not success) and self.steps >= self.max_cycles
        done = success or truncated
        observations = self._observations()
        rewards = {agent.name: float(r) + bonus for agent, r in zip(self._world_agents, agent_rewards)}
        terminations = {a: success for a in self.agents}
        truncations = {a: truncated for a in self.agents}
        infos = {a: ({"is_success": success} if done else {}) for a in self.agents}
        if done:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terminations, truncations, infos

    def get_state(self) -> dict[str, Any]:
        """Everything a run needs to continue this env exactly (world, RNG, step counter)."""
        return copy.deepcopy(
            {"world": self.world, "np_random": self.raw_env.np_random, "steps": self.steps, "agents": self.agents}
        )

    def set_state(self, state: dict[str, Any]) -> None:
        state = copy.deepcopy(state)
        self.world = self.raw_env.world = state["world"]
        self._world_agents = list(self.world.agents)
        self.raw_env.np_random = state["np_random"]
        self.steps = self.raw_env.steps = state["steps"]
        self.agents = list(state["agents"])

    def render(self):
        return self.raw_env.render()

    def state(self) -> np.ndarray:
        return np.concatenate(list(self._observations().values()))

    def close(self) -> None:
        self.raw_env.close()


THESIS_SCENARIOS = {
    "speaker_listener": SpeakerListenerTask,
    "reference": ReferenceTask,
    "spread": SpreadTask,
}
