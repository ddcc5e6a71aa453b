"""A batched NumPy particle world: many copies of a particle task stepped at once, as one SB3 VecEnv.

The physics is mpe2's (``mpe2._mpe_utils.core.World``) in float64, written over arrays of shape
``(n_envs, entities, 2)`` instead of Python objects: action forces, the soft contact force between colliding
entities, damping, integration and communication, in mpe2's order of operations. The scenarios are the three
thesis tasks (:mod:`sb3_marl.envs.particle_tasks`) and their mpe2 originals (``simple_speaker_listener_v4``,
``simple_reference_v3``, ``simple_spread_v3`` / ``_v4``). Spaces, agent spec, rewards, ``info`` keys, termination and
truncation are those of ``make_vec_env(task, backend="mpe2")`` (a ``DummyVecEnv`` of
``Monitor(MultiAgentEnv(...))``); ``tests/test_batched.py`` checks them step by step against it.

One difference: the copies share one random generator (seeded by ``seed()``, the first copy's seed), so a
batched run is reproducible but does not draw the same initial states as ``n_envs`` separately seeded mpe2
envs.
"""

from __future__ import annotations

import copy
import time
from collections import OrderedDict
from typing import Any

import numpy as np
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices

from sb3_marl.envs.adapter import MultiAgentEnv
from sb3_marl.envs.agents import AgentSpec
from sb3_marl.envs.particle_tasks import SUCCESS_BONUS
from sb3_marl.envs.registry import make_parallel_env, mpe2_task

#: the installed mpe2's spread: ``simple_spread_v3`` (mpe2 1.1) or ``simple_spread_v4`` (1.2)
SPREAD_ORIGINAL = mpe2_task("simple_spread")

# mpe2 World constants
DT = 0.1
DAMPING = 0.25
CONTACT_FORCE = 1e2
CONTACT_MARGIN = 1e-3
SENSITIVITY = 5.0  # SimpleEnv._set_action without agent.accel
MOVE_DIM = 5  # no-op, -x, +x, -y, +y


def _dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance over the last axis (2-D), as ``np.sqrt(np.sum(np.square(a - b)))``."""
    d = a - b
    return np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])


class BatchedScenario:
    """The task logic of one scenario over ``n`` copies: layout, resets, observations, rewards, success.

    Entities are the agents (first) and the landmarks, as in ``World.entities``.
    """

    #: per agent: can move (has the 5 movement entries), is silent (no communication entries)
    movable: tuple[bool, ...]
    silent: tuple[bool, ...]
    collide: tuple[bool, ...]
    size: tuple[float, ...]
    n_landmarks: int
    dim_c: int
    #: episodes end on success (the thesis tasks) rather than only by truncation
    terminate_on_success = False
    has_success = False
    #: a terminal state on the last cycle is a truncation (mpe2 <= 1.1), not a termination (mpe2 1.2's ``_v4``)
    time_limit_first = True
    #: the thesis code's env fork: velocity integrated before position, the original MPE's movement sign (and in
    #: spread its per-agent rewards); ``thesis_code=True`` of the thesis tasks
    thesis_code = False

    @property
    def n_agents(self) -> int:
        return len(self.movable)

    def reset(self, sim: BatchedParticleVecEnv, idx: np.ndarray, rng: np.random.Generator) -> None:
        raise NotImplementedError

    def observations(self, sim: BatchedParticleVecEnv) -> list[np.ndarray]:
        raise NotImplementedError

    def rewards(self, sim: BatchedParticleVecEnv) -> np.ndarray:
        """Per-agent rewards ``(n, n_agents)`` of the current state (success bonus excluded)."""
        raise NotImplementedError

    def success(self, sim: BatchedParticleVecEnv) -> np.ndarray:
        raise NotImplementedError

    def goals_from_world(self, world: Any) -> np.ndarray:
        """The goal indices of an mpe2 ``World`` (to load its state into a copy)."""
        return np.zeros(0, dtype=np.int64)

    @staticmethod
    def _uniform_positions(sim: BatchedParticleVecEnv, idx: np.ndarray, rng: np.random.Generator) -> None:
        sim.pos[idx] = rng.uniform(-1.0, 1.0, size=(len(idx), sim.n_entities, 2))
        sim.vel[idx] = 0.0
        sim.comm[idx] = 0.0


def _landmark_index(world: Any, landmark: Any) -> int:
    return next(i for i, lm in enumerate(world.landmarks) if lm is landmark)


class SpeakerListener(BatchedScenario):
    """``simple_speaker_listener_v4``: the speaker (static) sees the goal colour, the listener moves."""

    movable = (False, True)
    silent = (False, True)
    collide = (False, False, False, False, False)
    size = (0.075, 0.075, 0.04, 0.04, 0.04)
    n_landmarks = 3
    dim_c = 3
    colours = np.array([[0.65, 0.15, 0.15], [0.15, 0.65, 0.15], [0.15, 0.15, 0.65]])

    def reset(self, sim: BatchedParticleVecEnv, idx: np.ndarray, rng: np.random.Generator) -> None:
        sim.goals[idx, 0] = rng.integers(self.n_landmarks, size=len(idx))
        self._uniform_positions(sim, idx, rng)

    def goals_from_world(self, world: Any) -> np.ndarray:
        return np.array([_landmark_index(world, world.agents[0].goal_b)])

    def _goal_distance(self, sim: BatchedParticleVecEnv) -> np.ndarray:
        return sim.cache("goal_dist", lambda: _dist(sim.pos[:, 1], sim.pos[sim.rows, 2 + sim.goals[:, 0]]))

    def observations(self, sim: BatchedParticleVecEnv) -> list[np.ndarray]:
        speaker = self.colours[sim.goals[:, 0]]
        listener = np.concatenate(
            [sim.vel[:, 1], (sim.pos[:, 2:] - sim.pos[:, 1:2]).reshape(sim.num_envs, -1), sim.comm[:, 0]], axis=1
        )
        return [speaker, listener]

    def rewards(self, sim: BatchedParticleVecEnv) -> np.ndarray:
        d = sim.pos[:, 1] - sim.pos[sim.rows, 2 + sim.goals[:, 0]]
        reward = -(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])  # mpe2: minus the squared distance
        return np.repeat(reward[:, None], 2, axis=1)


class SpeakerListenerTask(SpeakerListener):
    """The thesis task: reward minus the listener-goal distance, success within 0.1 (thesis §3.3.1)."""

    terminate_on_success = True
    has_success = True
    goal_radius = 0.1

    def __init__(self, thesis_code: bool = False) -> None:
        self.thesis_code = thesis_code

    def rewards(self, sim: BatchedParticleVecEnv) -> np.ndarray:
        reward = -self._goal_distance(sim)
        return np.repeat(reward[:, None], 2, axis=1)

    def success(self, sim: BatchedParticleVecEnv) -> np.ndarray:
        return self._goal_distance(sim) < self.goal_radius


class Reference(BatchedScenario):
    """``simple_reference_v3``: each agent sees the colour of the landmark the other must reach."""

    movable = (True, True)
    silent = (False, False)
    collide = (False,) * 5
    size = (0.05,) * 5
    n_landmarks = 3
    dim_c = 10
    colours = np.array([[0.75, 0.25, 0.25], [0.25, 0.75, 0.25], [0.25, 0.25, 0.75]])

    def __init__(self, local_ratio: float = 0.5) -> None:
        self.local_ratio = local_ratio

    def reset(self, sim: BatchedParticleVecEnv, idx: np.ndarray, rng: np.random.Generator) -> None:
        sim.goals[idx] = rng.integers(self.n_landmarks, size=(len(idx), 2))
        self._uniform_positions(sim, idx, rng)

    def goals_from_world(self, world: Any) -> np.ndarray:
        return np.array([_landmark_index(world, agent.goal_b) for agent in world.agents])

    def _goal_distances(self, sim: BatchedParticleVecEnv) -> np.ndarray:
        """``(n, 2)``: agent i's goal_a is the other agent, its goal_b the landmark that agent must reach."""
        return sim.cache("goal_dist", lambda: _dist(sim.pos[:, 1::-1], sim.pos[sim.rows[:, None], 2 + sim.goals]))

    def observations(self, sim: BatchedParticleVecEnv) -> list[np.ndarray]:
        pos, envs = sim.pos, sim.num_envs
        obs = np.empty((envs, 2, 21), dtype=np.float32)
        obs[:, :, 0:2] = sim.vel[:, :2]
        obs[:, :, 2:8] = (pos[:, None, 2:, :] - pos[:, :2, None, :]).reshape(envs, 2, 6)
        obs[:, :, 8:11] = self.colours[sim.goals]
        obs[:, :, 11:21] = sim.comm[:, ::-1]
        return [obs[:, 0], obs[:, 1]]

    def rewards(self, sim: BatchedParticleVecEnv) -> np.ndarray:
        local = -self._goal_distances(sim)
        global_reward = (0.0 + local[:, 0] + local[:, 1]) / 2  # python sum() over the agents, then the mean
        return global_reward[:, None] * (1 - self.local_ratio) + local * self.local_ratio


class ReferenceTask(Reference):
    """The thesis task: reward minus the sum of both goal distances, success when both are within 0.1."""

    terminate_on_success = True
    has_success = True
    goal_radius = 0.1

    def __init__(self, thesis_code: bool = False) -> None:
        super().__init__()
        self.thesis_code = thesis_code

    def rewards(self, sim: BatchedParticleVecEnv) -> np.ndarray:
        d = self._goal_distances(sim)
        reward = -(0.0 + d[:, 0] + d[:, 1])
        return np.repeat(reward[:, None], 2, axis=1)

    def success(self, sim: BatchedParticleVecEnv) -> np.ndarray:
        return np.all(self._goal_distances(sim) < self.goal_radius, axis=1)


class Spread(BatchedScenario):
    """``simple_spread_v3`` (mpe2 1.1) / ``simple_spread_v4`` (mpe2 1.2): N agents cover N landmarks and avoid
    each other (silent, full observability). With ``terminate_on_success``, v4 terminates an episode that succeeds
    on its last cycle, where v3 truncates it.
    """

    capture_radius = 0.1
    time_limit_first = SPREAD_ORIGINAL == "simple_spread_v3"

    def __init__(self, N: int = 3, local_ratio: float = 0.5, terminate_on_success: bool = False) -> None:  # noqa: N803
        self.n = N
        self.local_ratio = local_ratio
        self.terminate_on_success = terminate_on_success
        self.movable = (True,) * N
        self.silent = (True,) * N
        self.collide = (True,) * N + (False,) * N
        self.size = (0.15,) * N + (0.05,) * N
        self.n_landmarks = N
        self.dim_c = 2
        # index tables of the observations and rewards, built once (they are read at every step)
        self._diag = np.arange(N)
        self._others = np.array([[j for j in range(N) if j != i] for i in range(N)])  # each agent's others
        self._off_diagonal = ~np.eye(N, dtype=bool)[:, :, None]

    def reset(self, sim: BatchedParticleVecEnv, idx: np.ndarray, rng: np.random.Generator) -> None:
        self._uniform_positions(sim, idx, rng)

    def _min_distances(self, sim: BatchedParticleVecEnv) -> np.ndarray:
        """``(n, landmarks)``: each landmark's distance to its nearest agent."""

        def compute() -> np.ndarray:
            p = sim.pos.transpose(2, 1, 0)  # (2, entities, envs): the inner loops run over the copies
            d = p[:, : self.n, None, :] - p[:, None, self.n :, :]
            return np.sqrt(d[0] * d[0] + d[1] * d[1]).min(axis=0).T

        return sim.cache("min_dist", compute)

    def _collisions(self, sim: BatchedParticleVecEnv) -> np.ndarray:
        """``(n, agents, agents)``: overlapping pairs (``is_collision``), the diagonal excluded."""
        p = sim.pos[:, : self.n].transpose(2, 1, 0)
        d = p[:, :, None, :] - p[:, None, :, :]
        hits = (np.sqrt(d[0] * d[0] + d[1] * d[1]) < 2 * self.size[0]) & self._off_diagonal
        return hits.transpose(2, 0, 1)

    def _global_reward(self, sim: BatchedParticleVecEnv) -> np.ndarray:
        min_dists = self._min_distances(sim)
        total = np.zeros(sim.num_envs)
        for j in range(min_dists.shape[1]):  # mpe2's left-to-right float sum
            total = total - min_dists[:, j]
        return total

    def observations(self, sim: BatchedParticleVecEnv) -> list[np.ndarray]:
        n, pos, envs = self.n, sim.pos, sim.num_envs
        rel = pos[:, None, :, :] - pos[:, :n, None, :]  # (envs, agent, entity, 2): entity minus agent
        others = self._others
        obs = np.empty((envs, n, 4 + 2 * n + 4 * (n - 1)), dtype=np.float32)
        obs[:, :, 0:2] = sim.vel[:, :n]
        obs[:, :, 2:4] = pos[:, :n]
        obs[:, :, 4 : 4 + 2 * n] = rel[:, :, n:].reshape(envs, n, 2 * n)
        obs[:, :, 4 + 2 * n : 2 + 4 * n] = rel[:, self._diag[:, None], others].reshape(envs, n, 2 * (n - 1))
        obs[:, :, 2 + 4 * n :] = sim.comm[:, others].reshape(envs, n, 2 * (n - 1))
        return [obs[:, i] for i in range(n)]

    def rewards(self, sim: BatchedParticleVecEnv) -> np.ndarray:
        local = -self._collisions(sim).sum(axis=2).astype(np.float64)
        return self._global_reward(sim)[:, None] * (1 - self.local_ratio) + local * self.local_ratio

    def terminal(self, sim: BatchedParticleVecEnv) -> np.ndarray:
        return np.all(self._min_distances(sim) < self.capture_radius, axis=1)


class SpreadTask(Spread):
    """The thesis task: communication (dim 5) instead of the others' positions, success when every landmark is
    covered (distance < agent size + landmark size), reward minus the covering distances and the colliding pairs.
    """

    terminate_on_success = True
    has_success = True

    def __init__(self, thesis_code: bool = False) -> None:
        super().__init__(N=3)
        self.thesis_code = thesis_code
        self.silent = (False,) * 3
        self.dim_c = 5
        self.colours = np.full((3, 3), 0.25)

    def observations(self, sim: BatchedParticleVecEnv) -> list[np.ndarray]:
        n, pos, envs = self.n, sim.pos, sim.num_envs
        obs = np.empty((envs, n, 2 + 2 * n + 3 * n + self.dim_c * (n - 1)), dtype=np.float32)
        obs[:, :, 0:2] = sim.vel[:, :n]
        obs[:, :, 2 : 2 + 2 * n] = (pos[:, None, n:, :] - pos[:, :n, None, :]).reshape(envs, n, 2 * n)
        obs[:, :, 2 + 2 * n : 2 + 5 * n] = self.colours.reshape(-1)
        obs[:, :, 2 + 5 * n :] = sim.comm[:, self._others].reshape(envs, n, -1)
        return [obs[:, i] for i in range(n)]

    def rewards(self, sim: BatchedParticleVecEnv) -> np.ndarray:
        collisions = self._collisions(sim)
        if self.thesis_code:  # the fork: each agent its own, -1 for every agent overlapping it, itself included
            return self._global_reward(sim)[:, None] - (collisions.sum(axis=2) + 1)
        pairs = collisions.sum(axis=(1, 2)) // 2  # each overlapping pair counted once
        reward = self._global_reward(sim) - pairs
        return np.repeat(reward[:, None], self.n, axis=1)

    def success(self, sim: BatchedParticleVecEnv) -> np.ndarray:
        return np.all(self._min_distances(sim) < self.size[0] + self.size[-1], axis=1)


#: task -> (scenario class, the task kwargs it implements; the others need backend="mpe2")
BATCHED_SCENARIOS: dict[str, tuple[type[BatchedScenario], tuple[str, ...]]] = {
    "speaker_listener": (SpeakerListenerTask, ("thesis_code",)),
    "reference": (ReferenceTask, ("thesis_code",)),
    "spread": (SpreadTask, ("thesis_code",)),
    "simple_speaker_listener_v4": (SpeakerListener, ()),
    "simple_reference_v3": (Reference, ("local_ratio",)),
    SPREAD_ORIGINAL: (Spread, ("N", "local_ratio", "terminate_on_success")),
}
#: task kwargs that change nothing in the simulation (rendering) or that are checked and then passed on
_COMMON_KWARGS = ("max_cycles", "dynamic_rescaling")
#: kwargs whose default value the batched backend implements, and nothing else
_DEFAULT_ONLY = {"curriculum": False, "num_agent_neighbors": None, "num_landmark_neighbors": None}


def batched_unsupported(task: str, env_kwargs: dict[str, Any]) -> str | None:
    """Why ``task`` with ``env_kwargs`` cannot run on the batched backend (``None`` when it can)."""
    if task not in BATCHED_SCENARIOS:
        return f"task {task!r} has no batched implementation (batched tasks: {', '.join(BATCHED_SCENARIOS)})"
    _, options = BATCHED_SCENARIOS[task]
    for key, value in env_kwargs.items():
        if key in options or key in _COMMON_KWARGS:
            continue
        if key in _DEFAULT_ONLY and value == _DEFAULT_ONLY[key]:
            continue
        if key == "render_mode" and value is None:
            continue
        return f"{key}={value!r} is not implemented by the batched backend for task {task!r}"
    return None


class _Copies:
    """Some copies of a :class:`BatchedParticleVecEnv`, with the attributes the scenarios' observations read."""

    def __init__(self, sim: BatchedParticleVecEnv, idx: np.ndarray) -> None:
        self.pos, self.vel, self.comm, self.goals = sim.pos[idx], sim.vel[idx], sim.comm[idx], sim.goals[idx]
        self.num_envs = len(idx)
        self.rows = np.arange(self.num_envs)

    def cache(self, key: str, compute: Any) -> np.ndarray:
        return compute()


class BatchedParticleVecEnv(VecEnv):
    """``n_envs`` copies of a particle task as one SB3 VecEnv, simulated together in NumPy.

    Observations are an ``OrderedDict`` of ``(n_envs, obs_dim)`` float32 arrays in agent order, the reward the
    mean of the agents' rewards; each step's ``info`` has ``agent_rewards`` and, at the end of an episode,
    ``agent_returns``, ``episode`` (Monitor's ``r``, ``l``, ``t``), ``terminal_observation``,
    ``TimeLimit.truncated`` and, for the thesis tasks, ``is_success``. Finished copies reset automatically.

    :param task: a task in :data:`BATCHED_SCENARIOS`
    :param n_envs: number of copies
    :param seed: seed of the copies' shared random generator (applied at the first reset)
    :param env_kwargs: the task's kwargs (``max_cycles``, and for the originals ``local_ratio``, ``N``, ...)
    """

    def __init__(self, task: str, n_envs: int = 1, seed: int | None = None, **env_kwargs: Any) -> None:
        reason = batched_unsupported(task, env_kwargs)
        if reason is not None:
            raise ValueError(reason + "; use backend='mpe2'")
        # The reference env gives the exact spaces and agent spec of the mpe2 path (and checks the kwargs).
        reference = MultiAgentEnv(make_parallel_env(task, **env_kwargs))
        cls, options = BATCHED_SCENARIOS[task]
        self.scenario: BatchedScenario = cls(**{k: v for k, v in env_kwargs.items() if k in options})
        self.task = task
        self.env_kwargs = dict(env_kwargs)
        #: as :attr:`MultiAgentEnv.thesis_code`: the thesis code's version of a thesis task, None for the others
        self.thesis_code: bool | None = reference.thesis_code
        self.agent_spec: AgentSpec = reference.agent_spec
        self.max_episode_steps: int = int(reference.max_episode_steps)
        self.render_mode = None
        observation_space, action_space = reference.observation_space, reference.action_space
        reference.close()
        super().__init__(n_envs, observation_space, action_space)

        sc = self.scenario
        self.n_agents = sc.n_agents
        self.n_entities = sc.n_agents + sc.n_landmarks
        self.rows = np.arange(n_envs)
        self.pos = np.zeros((n_envs, self.n_entities, 2))
        self.vel = np.zeros((n_envs, self.n_entities, 2))
        self.comm = np.zeros((n_envs, self.n_agents, sc.dim_c))
        self.goals = np.zeros((n_envs, 2), dtype=np.int64)
        self.steps = np.zeros(n_envs, dtype=np.int64)
        self.episode_returns = np.zeros((n_envs, self.n_agents))
        self.episode_mean_returns = np.zeros(n_envs)
        self.episode_starts = np.zeros(n_envs)
        self._actions: np.ndarray | None = None
        self._rng = np.random.default_rng(seed)
        self._obs: OrderedDict[str, np.ndarray] | None = None
        if seed is not None:
            self.seed(seed)
        # Where each agent's action entries sit in the joint action.
        self._action_slices = self.agent_spec.action_slices()
        self._cache: dict[str, np.ndarray] = {}
        movable = [i for i, m in enumerate(sc.movable) if m]
        # a slice where the movable agents are contiguous (a view, no copy), else their indices
        self._moving = (
            slice(movable[0], movable[-1] + 1) if movable == list(range(movable[0], movable[-1] + 1)) else movable
        )
        self._uniform_agents = len(set(zip(sc.movable, sc.silent, self.agent_spec.action_dims))) == 1
        colliders = [e for e in range(self.n_entities) if sc.collide[e]]
        self._colliders = np.array(colliders, dtype=np.int64)
        sizes = np.array([sc.size[e] for e in colliders])
        self._contact_dist = np.add.outer(sizes, sizes)[:, :, None]
        self._collider_eye = np.eye(len(colliders))[:, :, None]
        self._collider_off = 1.0 - self._collider_eye
        # contacts only push movable entities (the agents); landmarks here never move
        self._collider_movable = np.array([k for k, e in enumerate(colliders) if self._entity_movable(e)], dtype=int)
        self._collider_agents = self._colliders[self._collider_movable]

    # -- simulation ------------------------------------------------------------------------------------
    def _reset_copies(self, idx: np.ndarray) -> None:
        self.scenario.reset(self, idx, self._rng)
        self.steps[idx] = 0
        self.episode_returns[idx] = 0.0
        self.episode_mean_returns[idx] = 0.0
        self.episode_starts[idx] = time.time()

    def _apply_actions(self, actions: np.ndarray) -> np.ndarray:
        """Decode the soft actions like ``SimpleEnv._set_action``; set the utterances; return the agents' forces.

        The movement difference is taken in float32 (the action's dtype), then scaled in float64, as in mpe2; the
        thesis code's fork has the opposite sign, ``u = (a[1] - a[2], a[3] - a[4])``.
        """
        sc = self.scenario
        actions = np.clip(actions.astype(np.float32, copy=False), self.action_space.low, self.action_space.high)
        force = np.zeros((self.num_envs, self.n_agents, 2))
        sensitivity = -SENSITIVITY if sc.thesis_code else SENSITIVITY
        if self._uniform_agents:  # every agent has the same layout: one reshape, no loop
            a = actions.reshape(self.num_envs, self.n_agents, -1)
            if sc.movable[0]:
                force[..., 0] = a[..., 2] - a[..., 1]
                force[..., 1] = a[..., 4] - a[..., 3]
                force *= sensitivity
                a = a[..., MOVE_DIM:]
            # World.update_agent_state: the utterance is the action itself (no comm noise), zeros when silent.
            if not sc.silent[0]:
                self.comm[:] = a
            return force
        for i, sl in enumerate(self._action_slices):
            a = actions[:, sl]
            if sc.movable[i]:
                force[:, i, 0] = a[:, 2] - a[:, 1]
                force[:, i, 1] = a[:, 4] - a[:, 3]
                force[:, i] *= sensitivity
                a = a[:, MOVE_DIM:]
            if not sc.silent[i]:
                self.comm[:, i] = a
        return force

    def _physics(self, agent_force: np.ndarray) -> None:
        """``World.apply_environment_force`` and ``World.integrate_state`` over all copies.

        The contact forces of all colliding pairs are computed at once; each entity's force is its action plus
        the sum over its contacts (mpe2 adds the same terms pair by pair: the sums can differ in the last bit).
        """
        force = agent_force
        c = self._colliders
        if len(c) > 1:
            # components first and copies last, (2, a, b, envs): numpy's inner loops then run over the copies
            pos = self.pos[:, c].transpose(2, 1, 0)
            delta = pos[:, :, None, :] - pos[:, None, :, :]  # a minus b
            dist = np.sqrt(delta[0] * delta[0] + delta[1] * delta[1]) + self._collider_eye  # no self-contact
            penetration = np.logaddexp(0, -(dist - self._contact_dist) / CONTACT_MARGIN) * CONTACT_MARGIN
            penetration *= self._collider_off
            contact = (CONTACT_FORCE * delta / dist * penetration).sum(axis=2).transpose(2, 1, 0)  # (envs, a, 2)
            force = force.copy()
            force[:, self._collider_agents] += contact[:, self._collider_movable]
        m = self._moving  # only agents move in these scenarios; their mass is 1
        if self.scenario.thesis_code:  # the fork: the velocity first, then the position moves with the new one
            self.vel[:, m] = self.vel[:, m] * (1 - DAMPING) + force[:, m] * DT
            self.pos[:, m] += self.vel[:, m] * DT
        else:  # mpe2: the position moves with the previous velocity, then the velocity is updated
            self.pos[:, m] += self.vel[:, m] * DT
            self.vel[:, m] = self.vel[:, m] * (1 - DAMPING) + force[:, m] * DT
        self._cache.clear()

    def _entity_movable(self, e: int) -> bool:
        return e < self.n_agents and bool(self.scenario.movable[e])

    def cache(self, key: str, compute: Any) -> np.ndarray:
        """A quantity of the current state that rewards, success and observations share (cleared every step)."""
        value = self._cache.get(key)
        if value is None:
            value = self._cache[key] = compute()
        return value

    def _observe(self, sim: Any = None) -> OrderedDict[str, np.ndarray]:
        """The observations of all copies (or of the copies of a :class:`_Copies` view)."""
        return OrderedDict(
            (name, obs.astype(np.float32, copy=False))
            for name, obs in zip(self.agent_spec.names, self.scenario.observations(sim or self))
        )

    # -- VecEnv API --------------------------------------------------------------------------------------
    def reset(self) -> OrderedDict[str, np.ndarray]:
        if self._seeds[0] is not None:
            self._rng = np.random.default_rng(self._seeds[0])
        self._reset_seeds()
        self._reset_options()
        self._reset_copies(self.rows)
        self._obs = self._observe()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return self._obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions).reshape(self.num_envs, -1)

    def step_wait(self):
        if self._obs is None:
            raise RuntimeError("step() called before reset()")
        sc = self.scenario
        self._physics(self._apply_actions(self._actions))
        self.steps += 1
        agent_rewards = sc.rewards(self)
        if sc.has_success:
            success = sc.success(self)
            agent_rewards = agent_rewards + np.where(success, SUCCESS_BONUS, 0.0)[:, None]
            terminated = success
            truncated = ~success & (self.steps >= self.max_episode_steps)
        else:
            time_up = self.steps >= self.max_episode_steps
            terminal = sc.terminal(self) if sc.terminate_on_success else np.zeros_like(time_up)
            if sc.time_limit_first:  # mpe2 1.1: a terminal state on the last cycle is a truncation
                truncated, terminated = time_up, terminal & ~time_up
            else:  # mpe2 1.2 checks success first
                truncated, terminated = time_up & ~terminal, terminal
        rewards = agent_rewards.mean(axis=1)
        self.episode_returns += agent_rewards
        self.episode_mean_returns += rewards
        dones = terminated | truncated
        obs = self._observe()
        infos: list[dict[str, Any]] = [{"agent_rewards": r} for r in agent_rewards]
        done_idx = np.flatnonzero(dones)
        if len(done_idx):
            # the done copies' values taken once, then handed out as views (no per-copy copies)
            terminal = {name: o[done_idx] for name, o in obs.items()}
            returns = self.episode_returns[done_idx]
            mean_returns = np.round(self.episode_mean_returns[done_idx], 6).tolist()
            lengths = self.steps[done_idx].tolist()
            elapsed = np.round(time.time() - self.episode_starts[done_idx], 6).tolist()
            truncated_done = truncated[done_idx].tolist()
            success_done = terminated[done_idx].tolist()
            for j, k in enumerate(done_idx):
                info = infos[k]
                info["agent_returns"] = returns[j]
                info["terminal_observation"] = OrderedDict((name, t[j]) for name, t in terminal.items())
                info["TimeLimit.truncated"] = truncated_done[j]
                episode = {"r": mean_returns[j], "l": lengths[j], "t": elapsed[j]}
                if sc.has_success:
                    info["is_success"] = episode["is_success"] = success_done[j]
                info["episode"] = episode
            self._reset_copies(done_idx)
            fresh = self._observe(_Copies(self, done_idx))  # only the restarted copies
            for name in obs:
                obs[name][done_idx] = fresh[name]
        self._obs = obs
        return obs, rewards.astype(np.float32), dones, infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        value = getattr(self, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        raise AttributeError(f"the copies of a {type(self).__name__} share their attributes; cannot set {attr_name!r}")

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        method = getattr(self, method_name)
        return [method(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        # every copy reports its episodes as SB3's Monitor does (info["episode"] with r, l, t), so SB3's tools
        # (evaluate_policy, EvalCallback) read them as a Monitor-wrapped env's
        return [issubclass(Monitor, wrapper_class) for _ in self._get_indices(indices)]

    def get_images(self):
        raise NotImplementedError("the batched backend does not render; use make_vec_env(..., backend='mpe2')")

    # -- state (checkpoints, parity tests) ----------------------------------------------------------------
    _STATE = ("pos", "vel", "comm", "goals", "steps", "episode_returns", "episode_mean_returns", "episode_starts")

    def get_state(self) -> dict[str, Any]:
        """Everything needed to continue exactly from here: the copies' worlds, counters and the generator."""
        state = {key: getattr(self, key).copy() for key in self._STATE}
        state["rng"] = copy.deepcopy(self._rng.bit_generator.state)
        state["obs"] = copy.deepcopy(self._obs)
        return state

    def set_state(self, state: dict[str, Any]) -> None:
        for key in self._STATE:
            if state[key].shape != getattr(self, key).shape:
                raise ValueError(
                    f"state {key!r} has shape {state[key].shape}, this env {getattr(self, key).shape} "
                    f"(n_envs={self.num_envs})"
                )
            setattr(self, key, state[key].copy())
        self._rng.bit_generator.state = copy.deepcopy(state["rng"])
        self._obs = copy.deepcopy(state["obs"])

    def load_world(self, k: int, world: Any, steps: int = 0) -> OrderedDict[str, np.ndarray]:
        """Put the state of an mpe2 ``World`` (e.g. ``ParticleTaskEnv.world``) into copy ``k``.

        :return: the observations of all copies afterwards
        """
        entities = world.agents + world.landmarks
        if len(entities) != self.n_entities:
            raise ValueError(f"the world has {len(entities)} entities, this task {self.n_entities}")
        self.pos[k] = [e.state.p_pos for e in entities]
        self.vel[k] = [e.state.p_vel for e in entities]
        self.comm[k] = [a.state.c for a in world.agents]
        goals = self.scenario.goals_from_world(world)
        self.goals[k, : len(goals)] = goals
        self.steps[k] = steps
        self.episode_returns[k] = 0.0
        self.episode_mean_returns[k] = 0.0
        self._obs = self._observe()
        return self._obs
