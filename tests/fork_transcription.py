"""A plain transcription of the thesis code's env fork (``nicoring/multiagent-particle-envs`` at its HEAD) for the
three thesis tasks: ``core.World.step``, ``environment.MultiAgentEnv._set_action`` / ``step`` (``shared_reward =
False``) and the scenarios' ``reward`` / ``done`` / ``observation`` (``simple_speaker_listener``,
``simple_reference``, ``simple_spread_comm``), loop by loop and entity by entity as the fork writes them.

The tests hold ``thesis_code=True`` of our tasks (the mpe2 path and the batched simulator) to it step by step. It
shares no code with ``sb3_marl``: a state is loaded from plain arrays and every step computes from them alone.
"""

from __future__ import annotations

import numpy as np

DIM_P = 2
DT, DAMPING, CONTACT_FORCE, CONTACT_MARGIN = 0.1, 0.25, 1e2, 1e-3
SENSITIVITY = 5.0
MIN_COVER_DIST = 0.1  # scenario.BaseScenario


class Entity:
    def __init__(self, size: float = 0.050, movable: bool = False, collide: bool = True) -> None:
        self.size, self.movable, self.collide = size, movable, collide
        self.mass = 1.0
        self.max_speed = None
        self.p_pos = np.zeros(DIM_P)
        self.p_vel = np.zeros(DIM_P)


class Agent(Entity):
    def __init__(self, size: float = 0.050, movable: bool = True, silent: bool = False, collide: bool = True) -> None:
        super().__init__(size, movable, collide)
        self.silent = silent
        self.c = None
        self.u = None
        self.action_c = None
        self.goal_a = self.goal_b = None
        self.color = None


class ForkWorld:
    """``core.World``: the fork integrates the velocity first, then moves the position with it."""

    def __init__(self, agents: list[Agent], landmarks: list[Entity], dim_c: int) -> None:
        self.agents, self.landmarks, self.dim_c = agents, landmarks, dim_c

    @property
    def entities(self) -> list[Entity]:
        return self.agents + self.landmarks

    def step(self) -> None:
        p_force = [None] * len(self.entities)
        for i, agent in enumerate(self.agents):  # apply_action_force (no motor noise)
            if agent.movable:
                p_force[i] = agent.u + 0.0
        for a, entity_a in enumerate(self.entities):  # apply_environment_force
            for b, entity_b in enumerate(self.entities):
                if b <= a:
                    continue
                f_a, f_b = self.get_collision_force(entity_a, entity_b)
                if f_a is not None:
                    p_force[a] = f_a + (0.0 if p_force[a] is None else p_force[a])
                if f_b is not None:
                    p_force[b] = f_b + (0.0 if p_force[b] is None else p_force[b])
        for i, entity in enumerate(self.entities):  # integrate_state
            if not entity.movable:
                continue
            entity.p_vel = entity.p_vel * (1 - DAMPING)
            if p_force[i] is not None:
                entity.p_vel += (p_force[i] / entity.mass) * DT
            entity.p_pos += entity.p_vel * DT
        for agent in self.agents:  # update_agent_state (no comm noise)
            agent.c = np.zeros(self.dim_c) if agent.silent else agent.action_c

    @staticmethod
    def get_collision_force(entity_a: Entity, entity_b: Entity):
        if (not entity_a.collide) or (not entity_b.collide):
            return [None, None]
        delta_pos = entity_a.p_pos - entity_b.p_pos
        dist = np.sqrt(np.sum(np.square(delta_pos)))
        dist_min = entity_a.size + entity_b.size
        penetration = np.logaddexp(0, -(dist - dist_min) / CONTACT_MARGIN) * CONTACT_MARGIN
        force = CONTACT_FORCE * delta_pos / dist * penetration
        return [+force if entity_a.movable else None, -force if entity_b.movable else None]


def dist(e1: Entity, e2: Entity) -> float:
    return float(np.sqrt(np.sum(np.square(e1.p_pos - e2.p_pos))))


def is_collision(e1: Entity, e2: Entity) -> bool:
    return dist(e1, e2) < e1.size + e2.size


def does_cover(e1: Entity, e2: Entity) -> bool:
    return dist(e1, e2) < MIN_COVER_DIST


class ForkTask:
    """One thesis task of the fork: its world, and ``MultiAgentEnv.step`` with ``shared_reward = False``."""

    def __init__(self, task: str) -> None:
        self.task = task
        if task == "speaker_listener":
            agents = [Agent(0.075, movable=False, collide=False), Agent(0.075, silent=True, collide=False)]
            landmarks = [Entity(0.04, collide=False) for _ in range(3)]
            self.colours = [np.array([0.65, 0.15, 0.15]), np.array([0.15, 0.65, 0.15]), np.array([0.15, 0.15, 0.65])]
            dim_c = 3
        elif task == "reference":
            agents = [Agent(collide=False), Agent(collide=False)]
            landmarks = [Entity(collide=False) for _ in range(3)]
            self.colours = [np.array([0.75, 0.25, 0.25]), np.array([0.25, 0.75, 0.25]), np.array([0.25, 0.25, 0.75])]
            dim_c = 10
        elif task == "spread":
            agents = [Agent(0.15) for _ in range(3)]
            landmarks = [Entity(collide=False) for _ in range(3)]
            self.colours = [np.array([0.25, 0.25, 0.25])] * 3
            dim_c = 5
        else:
            raise ValueError(task)
        for lm, colour in zip(landmarks, self.colours):
            lm.color = colour
        self.world = ForkWorld(agents, landmarks, dim_c)

    def load(self, pos: np.ndarray, vel: np.ndarray, comm: np.ndarray, goals: np.ndarray) -> None:
        """A state: entity positions / velocities (agents first), the agents' utterances, the goal landmarks."""
        w = self.world
        for e, entity in enumerate(w.entities):
            entity.p_pos, entity.p_vel = np.array(pos[e], dtype=float), np.array(vel[e], dtype=float)
        for a, agent in enumerate(w.agents):
            agent.c = np.array(comm[a], dtype=float)
        if self.task == "speaker_listener":
            w.agents[0].goal_a, w.agents[0].goal_b = w.agents[1], w.landmarks[int(goals[0])]
        elif self.task == "reference":
            w.agents[0].goal_a, w.agents[0].goal_b = w.agents[1], w.landmarks[int(goals[0])]
            w.agents[1].goal_a, w.agents[1].goal_b = w.agents[0], w.landmarks[int(goals[1])]

    # -- scenarios ---------------------------------------------------------------------------------------
    def reward(self, agent: Agent) -> float:
        w = self.world
        if self.task == "speaker_listener":
            a = w.agents[0]
            reward = -dist(a.goal_a, a.goal_b)
            if self.done(agent):
                reward += 10.0
            return reward
        if self.task == "reference":
            reward = 0.0
            for other in w.agents:
                reward -= dist(other.goal_a, other.goal_b)
            if self.done(agent):
                reward += 10.0
            return reward
        rew = 0.0
        for lm in w.landmarks:
            rew -= min(dist(a, lm) for a in w.agents)
        for a in w.agents:  # the fork's loop includes the agent itself
            if is_collision(a, agent):
                rew -= 1
        if self.done(agent):
            rew += 10.0
        return rew

    def done(self, agent: Agent) -> bool:
        w = self.world
        if self.task == "speaker_listener":
            return does_cover(w.agents[0].goal_a, w.agents[0].goal_b)
        if self.task == "reference":
            return all(does_cover(a.goal_a, a.goal_b) for a in w.agents)
        return all(any(is_collision(a, lm) for a in w.agents) for lm in w.landmarks)

    def observation(self, agent: Agent) -> np.ndarray:
        w = self.world
        entity_pos = [lm.p_pos - agent.p_pos for lm in w.landmarks]
        if self.task == "speaker_listener":
            if not agent.movable:
                return np.concatenate([self.colours[w.landmarks.index(agent.goal_b)]])
            comm = [other.c for other in w.agents if other is not agent]
            return np.concatenate([agent.p_vel] + entity_pos + comm)
        comm = [other.c for other in w.agents if other is not agent]
        if self.task == "reference":
            return np.concatenate([agent.p_vel] + entity_pos + [agent.goal_b.color] + comm)
        return np.concatenate([agent.p_vel] + entity_pos + self.colours + comm)

    # -- environment -------------------------------------------------------------------------------------
    def step(self, actions: list[np.ndarray]):
        """``MultiAgentEnv.step`` with soft actions: per-agent observations, rewards and dones."""
        w = self.world
        for agent, action in zip(w.agents, actions):
            agent.u = np.zeros(DIM_P)
            agent.action_c = np.zeros(w.dim_c)
            rest = np.asarray(action)
            if agent.movable:
                agent.u[0] += rest[1] - rest[2]
                agent.u[1] += rest[3] - rest[4]
                agent.u *= SENSITIVITY
                rest = rest[5:]
            if not agent.silent:
                agent.action_c = rest
        w.step()
        obs = [self.observation(a) for a in w.agents]
        rewards = [self.reward(a) for a in w.agents]
        dones = [self.done(a) for a in w.agents]
        return obs, rewards, dones
