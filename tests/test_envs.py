"""Tests of the thesis tasks (``sb3_marl.envs``) and the ParallelEnv -> SB3 adapter (issue 2).

Physics facts the hand-made states rely on (mpe2 ``World.step``): the position moves by the velocity *before*
the action's force is applied (``p += v * dt``, then ``v = v * (1 - damping) + F / m * dt``), so an entity
placed by hand with ``p_vel = 0`` stays exactly where it was put for the step that follows, whatever the
action. Rewards and success are computed after the world step, i.e. on those positions.
"""

from __future__ import annotations

import itertools
import warnings

import gymnasium as gym
import numpy as np
import pytest
import supersuit
from gymnasium import spaces
from mpe2 import simple_adversary_v3
from mpe2.all_modules import mpe_environments
from pettingzoo import ParallelEnv
from pettingzoo.test import parallel_api_test
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_marl.envs import (
    MPE2_TASKS,
    MPE2_VERSION,
    THESIS_TASKS,
    ParticleTaskEnv,
    known_tasks,
    make_parallel_env,
    mpe2_task,
)
from sb3_marl.envs.adapter import MultiAgentEnv, get_agent_spec
from sb3_marl.envs.agents import ONEHOT, SIMPLEX
from sb3_marl.envs.particle_tasks import SUCCESS_BONUS
from sb3_marl.envs.vec_env import make_vec_env

SPREAD = mpe2_task("simple_spread")  # simple_spread_v3 on mpe2 1.1, simple_spread_v4 on 1.2

MAX_CYCLES = 25
DT, DAMPING, SENSITIVITY = 0.1, 0.25, 5.0
NOOP_MOVE = np.array([1.0, 0.0, 0.0, 0.0, 0.0], dtype=np.float32)


# ---------------------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------------------
def _world(env: ParticleTaskEnv):
    return env.world


def _still(entity, pos) -> None:
    """Put an entity at ``pos`` at rest (it stays there for the next step)."""
    entity.state.p_pos = np.asarray(pos, dtype=np.float64).copy()
    entity.state.p_vel = np.zeros(2)


def _dist(a, b) -> float:
    return float(np.linalg.norm(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)))


def _noop_actions(env: ParticleTaskEnv) -> dict[str, np.ndarray]:
    """Movement no-op, silent comm (all zeros) for every agent."""
    actions = {}
    for agent in env.world.agents:
        parts = []
        if agent.movable:
            parts.append(NOOP_MOVE)
        if not agent.silent:
            parts.append(np.zeros(env.world.dim_c, dtype=np.float32))
        actions[agent.name] = np.concatenate(parts).astype(np.float32)
    return actions


def _move(rel: np.ndarray, vel: np.ndarray, gain: float = 0.5) -> np.ndarray:
    """Damping-aware proportional controller -> mpe2 movement vector ``[noop, left, right, down, up]``.

    The next position is already fixed (``p + dt v``); choose the force so that the step after closes
    ``gain`` of the then-remaining gap: ``dt * v' = gain * (rel - dt v)`` with ``v' = (1-damping) v + 0.5 u``.
    """
    rel_next = np.asarray(rel, dtype=np.float64) - DT * np.asarray(vel, dtype=np.float64)
    v_desired = gain * rel_next / DT
    u = np.clip((v_desired - (1 - DAMPING) * vel) / (SENSITIVITY * DT), -1.0, 1.0)
    return np.array([0.0, max(-u[0], 0.0), max(u[0], 0.0), max(-u[1], 0.0), max(u[1], 0.0)], dtype=np.float32)


def _one_hot(index: int, size: int) -> np.ndarray:
    vector = np.zeros(size, dtype=np.float32)
    vector[index] = 1.0
    return vector


class SpeakerListenerScript:
    """Speaker sends the one-hot goal index (argmax of the goal colour); the listener decodes it and goes."""

    def __call__(self, obs):
        speaker, listener = obs["speaker_0"], obs["listener_0"]
        comm = _one_hot(int(np.argmax(speaker)), 3)
        heard = listener[8:11]
        if heard.max() <= 0.0:  # nothing heard yet (first step)
            move = NOOP_MOVE
        else:
            k = int(np.argmax(heard))
            move = _move(listener[2 + 2 * k : 4 + 2 * k], listener[0:2])
        return {"speaker_0": comm, "listener_0": move}


class ReferenceScript:
    """Each agent says the index of the OTHER agent's goal (from the colour it sees) and goes where it is told."""

    def __call__(self, obs):
        actions = {}
        for name, o in obs.items():
            comm = _one_hot(int(np.argmax(o[8:11])), 10)
            heard = o[11:21]
            if heard.max() <= 0.0:
                move = NOOP_MOVE
            else:
                k = int(np.argmax(heard[:3]))
                move = _move(o[2 + 2 * k : 4 + 2 * k], o[0:2])
            actions[name] = np.concatenate([move, comm])
        return actions


class SpreadScript:
    """Agents broadcast their distances to the three landmarks (a point of the 5-simplex: ``[d/10, 1 - sum, 0]``);
    after one round every agent holds the same 3x3 cost matrix, computes the same optimal assignment and goes
    to its landmark. Landmarks are in world order for every agent, so indices agree.
    """

    def __init__(self) -> None:
        self.sent: dict[str, np.ndarray] = {}
        self.assignment: dict[str, int] = {}

    @staticmethod
    def _comm(d: np.ndarray) -> np.ndarray:
        return np.concatenate([d, [1.0 - d.sum(), 0.0]]).astype(np.float32)

    def __call__(self, obs):
        names = list(obs)
        if not self.sent:  # step 1: tell the others, don't move
            for name in names:
                self.sent[name] = np.linalg.norm(obs[name][2:8].reshape(3, 2), axis=1) / 10.0
            return {name: np.concatenate([NOOP_MOVE, self._comm(self.sent[name])]) for name in names}
        if not self.assignment:
            for i, name in enumerate(names):
                rows = {name: self.sent[name]}
                others = [other for other in names if other != name]
                for j, other in enumerate(others):
                    rows[other] = obs[name][17 + 5 * j : 20 + 5 * j]
                cost = np.array([rows[n] for n in names])
                best = min(itertools.permutations(range(3)), key=lambda p: sum(cost[a, p[a]] for a in range(3)))
                self.assignment[name] = best[i]
        actions = {}
        for name in names:
            k, o = self.assignment[name], obs[name]
            actions[name] = np.concatenate([_move(o[2 + 2 * k : 4 + 2 * k], o[0:2]), self._comm(self.sent[name])])
        return actions


SCRIPTS = {"speaker_listener": SpeakerListenerScript, "reference": ReferenceScript, "spread": SpreadScript}


def _random_soft_policy(task: str, rng: np.random.Generator):
    """Dirichlet(1) (uniform on the simplex) on each action sub-space of each agent."""
    spec = MultiAgentEnv(make_parallel_env(task)).agent_spec

    def policy(obs):
        return {
            name: np.concatenate([rng.dirichlet(np.ones(size)) for size in split]).astype(np.float32)
            for name, split in zip(spec.names, spec.action_splits)
        }

    return policy


def _success_rate(task: str, policy_factory, episodes: int = 100, seed: int = 1000) -> float:
    env = make_parallel_env(task)
    successes = 0
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        policy = policy_factory()
        for _ in range(MAX_CYCLES):
            obs, _, terminations, truncations, infos = env.step(policy(obs))
            if any(terminations.values()) or any(truncations.values()):
                successes += bool(infos[env.possible_agents[0]]["is_success"])
                break
        else:
            raise AssertionError("episode did not end after max_cycles steps")
    env.close()
    return successes / episodes


# ---------------------------------------------------------------------------------------------------------
# observation layouts, element by element
# ---------------------------------------------------------------------------------------------------------
def test_speaker_listener_observation_layout_and_action_decoding():
    env = make_parallel_env("speaker_listener")
    obs, infos = env.reset(seed=0)
    world = _world(env)
    speaker, listener = world.agents
    assert [a.name for a in world.agents] == ["speaker_0", "listener_0"]
    assert not speaker.movable and listener.silent
    goal = speaker.goal_b
    assert speaker.goal_a is listener and any(goal is lm for lm in world.landmarks)
    assert obs["speaker_0"].shape == (3,) and obs["listener_0"].shape == (11,)
    assert obs["speaker_0"].dtype == np.float32
    np.testing.assert_allclose(obs["speaker_0"], goal.color, atol=1e-6)
    np.testing.assert_allclose(obs["listener_0"][0:2], np.zeros(2))
    for k, lm in enumerate(world.landmarks):
        rel = lm.state.p_pos - listener.state.p_pos
        np.testing.assert_allclose(obs["listener_0"][2 + 2 * k : 4 + 2 * k], rel, atol=1e-6)
    np.testing.assert_allclose(obs["listener_0"][8:11], np.zeros(3))  # nothing said yet
    assert infos == {"speaker_0": {}, "listener_0": {}}

    # one step from a hand-set state: known velocity, known action
    _still(listener, [0.2, -0.3])
    v0 = np.array([0.4, -0.2])
    listener.state.p_vel = v0.copy()
    comm = np.array([0.1, 0.7, 0.2], dtype=np.float32)
    move = np.array([0.0, 0.1, 0.9, 0.6, 0.2], dtype=np.float32)  # u = (0.9 - 0.1, 0.2 - 0.6)
    obs, *_ = env.step({"speaker_0": comm, "listener_0": move})
    expected_pos = np.array([0.2, -0.3]) + DT * v0
    expected_vel = (1 - DAMPING) * v0 + SENSITIVITY * DT * np.array([0.8, -0.4])
    np.testing.assert_allclose(listener.state.p_pos, expected_pos, atol=1e-12)
    np.testing.assert_allclose(listener.state.p_vel, expected_vel, atol=1e-12)
    o = obs["listener_0"]
    np.testing.assert_allclose(o[0:2], expected_vel, atol=1e-6)
    for k, lm in enumerate(world.landmarks):
        np.testing.assert_allclose(o[2 + 2 * k : 4 + 2 * k], lm.state.p_pos - expected_pos, atol=1e-6)
    np.testing.assert_allclose(o[8:11], comm, atol=1e-7)
    np.testing.assert_allclose(speaker.state.c, comm, atol=1e-7)
    np.testing.assert_allclose(obs["speaker_0"], goal.color, atol=1e-6)

    # out-of-range actions are clipped to [0, 1]
    obs, *_ = env.step({"speaker_0": np.array([2.0, -1.0, 0.5], dtype=np.float32), "listener_0": NOOP_MOVE})
    np.testing.assert_allclose(obs["listener_0"][8:11], [1.0, 0.0, 0.5])


def test_speaker_listener_goal_colours_are_distinct_landmark_colours():
    env = make_parallel_env("speaker_listener")
    seen = set()
    for seed in range(30):
        obs, _ = env.reset(seed=seed)
        world = _world(env)
        k = next(i for i, lm in enumerate(world.landmarks) if lm is world.agents[0].goal_b)
        seen.add(k)
        np.testing.assert_allclose(obs["speaker_0"], world.landmarks[k].color, atol=1e-6)
        assert int(np.argmax(obs["speaker_0"])) == k  # the scripted speaker's decoding rule
    assert seen == {0, 1, 2}


def test_reference_observation_layout():
    env = make_parallel_env("reference")
    env.reset(seed=1)
    world = _world(env)
    a0, a1 = world.agents
    assert [a.name for a in world.agents] == ["agent_0", "agent_1"]
    assert a0.goal_a is a1 and a1.goal_a is a0
    _still(a0, [0.1, 0.2])
    _still(a1, [-0.5, 0.3])
    a0.state.p_vel = np.array([0.3, 0.0])
    a1.state.p_vel = np.array([0.0, -0.6])
    comm0 = np.linspace(0.0, 0.9, 10).astype(np.float32)
    comm1 = np.linspace(0.9, 0.0, 10).astype(np.float32)
    move0 = np.array([0, 0, 1, 0, 0], dtype=np.float32)
    move1 = np.array([0, 0, 0, 1, 0], dtype=np.float32)
    obs, *_ = env.step({"agent_0": np.concatenate([move0, comm0]), "agent_1": np.concatenate([move1, comm1])})
    for me, my_comm_heard in ((a0, comm1), (a1, comm0)):
        o = obs[me.name]
        assert o.shape == (21,)
        np.testing.assert_allclose(o[0:2], me.state.p_vel, atol=1e-6)
        for k, lm in enumerate(world.landmarks):
            np.testing.assert_allclose(o[2 + 2 * k : 4 + 2 * k], lm.state.p_pos - me.state.p_pos, atol=1e-6)
        # me.goal_b is the landmark the OTHER agent (me.goal_a) must reach
        np.testing.assert_allclose(o[8:11], me.goal_b.color, atol=1e-6)
        assert any(me.goal_b is lm for lm in world.landmarks)
        np.testing.assert_allclose(o[11:21], my_comm_heard, atol=1e-7)
    np.testing.assert_allclose(obs["agent_0"][0:2], [0.3 * 0.75 + 0.5, 0.0], atol=1e-6)
    np.testing.assert_allclose(obs["agent_1"][0:2], [0.0, -0.6 * 0.75 - 0.5], atol=1e-6)


def test_spread_observation_layout_and_no_other_positions():
    env = make_parallel_env("spread")
    env.reset(seed=2)
    world = _world(env)
    assert world.dim_c == 5 and len(world.agents) == 3 and len(world.landmarks) == 3
    assert all(a.size == 0.15 and a.collide and not a.silent for a in world.agents)
    for i, agent in enumerate(world.agents):  # far apart: no collision forces
        _still(agent, [-0.8 + 0.8 * i, 0.9])
    comms = [np.full(5, 0.1 * (i + 1), dtype=np.float32) for i in range(3)]
    comms[1][0] = 0.95
    actions = {a.name: np.concatenate([NOOP_MOVE, comms[i]]) for i, a in enumerate(world.agents)}
    obs, *_ = env.step(actions)
    for i, me in enumerate(world.agents):
        o = obs[me.name]
        assert o.shape == (27,)
        np.testing.assert_allclose(o[0:2], me.state.p_vel, atol=1e-6)
        for k, lm in enumerate(world.landmarks):  # world order, the same for every agent
            np.testing.assert_allclose(o[2 + 2 * k : 4 + 2 * k], lm.state.p_pos - me.state.p_pos, atol=1e-6)
        np.testing.assert_allclose(o[8:17], np.concatenate([lm.color for lm in world.landmarks]), atol=1e-6)
        others = [j for j in range(3) if j != i]
        np.testing.assert_allclose(o[17:22], comms[others[0]], atol=1e-7)
        np.testing.assert_allclose(o[22:27], comms[others[1]], atol=1e-7)

    # moving another agent changes nothing in agent_0's observation: no positions of other agents
    before = env.scenario.observation(world.agents[0], world).copy()
    world.agents[1].state.p_pos = world.agents[1].state.p_pos + np.array([0.37, -0.21])
    world.agents[2].state.p_vel = np.array([1.0, 1.0])
    np.testing.assert_array_equal(env.scenario.observation(world.agents[0], world), before)


# ---------------------------------------------------------------------------------------------------------
# rewards, success, termination
# ---------------------------------------------------------------------------------------------------------
def test_speaker_listener_reward_success_and_bonus():
    env = make_parallel_env("speaker_listener")
    env.reset(seed=3)
    world = _world(env)
    listener, goal = world.agents[1], world.agents[0].goal_b
    _still(goal, [0.0, 0.0])
    for k, lm in enumerate(world.landmarks):
        if lm is not goal:
            _still(lm, [0.9, -0.9 + 0.3 * k])
    _still(listener, [0.3, 0.4])
    _, rewards, terminations, truncations, infos = env.step(_noop_actions(env))
    assert rewards == {"speaker_0": pytest.approx(-0.5), "listener_0": pytest.approx(-0.5)}
    assert not any(terminations.values()) and not any(truncations.values())
    assert infos == {"speaker_0": {}, "listener_0": {}}
    assert env.agents == ["speaker_0", "listener_0"]

    _still(listener, [0.0, 0.11])  # just outside 0.1: no success
    _, rewards, terminations, _, _ = env.step(_noop_actions(env))
    assert rewards["listener_0"] == pytest.approx(-0.11)
    assert not any(terminations.values())

    _still(listener, [0.06, -0.08])  # 0.1 away: still not (strictly) inside
    _, rewards, terminations, _, _ = env.step(_noop_actions(env))
    assert not any(terminations.values())

    _still(listener, [0.03, 0.04])  # 0.05 from the goal: success
    _, rewards, terminations, truncations, infos = env.step(_noop_actions(env))
    assert rewards == {"speaker_0": pytest.approx(-0.05 + SUCCESS_BONUS), "listener_0": pytest.approx(9.95)}
    assert terminations == {"speaker_0": True, "listener_0": True}
    assert truncations == {"speaker_0": False, "listener_0": False}
    assert infos == {"speaker_0": {"is_success": True}, "listener_0": {"is_success": True}}
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step(_noop_actions(env))


def test_reference_reward_uses_each_agents_own_goal():
    env = make_parallel_env("reference")
    env.reset(seed=4)
    world = _world(env)
    a0, a1 = world.agents
    l0, l1, l2 = world.landmarks
    _still(l0, [-0.5, 0.0])
    _still(l1, [0.5, 0.0])
    _still(l2, [0.0, 0.5])
    a1.goal_b = l2  # agent_0 must reach l2 (a1.goal_b is the landmark a1.goal_a = agent_0 must reach)
    a0.goal_b = l0  # agent_1 must reach l0

    _still(a0, [0.0, 0.8])  # d0 = 0.3
    _still(a1, [-0.5, -0.4])  # d1 = 0.4
    _, rewards, terminations, _, _ = env.step(_noop_actions(env))
    assert rewards == {"agent_0": pytest.approx(-0.7), "agent_1": pytest.approx(-0.7)}
    assert not any(terminations.values())

    _still(a0, [0.0, 0.5])  # only agent_0 there: no success
    _still(a1, [-0.5, -0.4])
    _, rewards, terminations, _, _ = env.step(_noop_actions(env))
    assert rewards["agent_0"] == pytest.approx(-0.4)
    assert not any(terminations.values())

    _still(a0, [-0.5, 0.0])  # swapped: each agent on the OTHER's goal is not a success
    _still(a1, [0.0, 0.5])
    _, rewards, terminations, _, _ = env.step(_noop_actions(env))
    expected = -(_dist(a0.state.p_pos, l2.state.p_pos) + _dist(a1.state.p_pos, l0.state.p_pos))
    assert rewards["agent_1"] == pytest.approx(expected)
    assert rewards["agent_1"] == pytest.approx(-2 * np.sqrt(0.5))
    assert not any(terminations.values())

    _still(a0, [0.03, 0.54])  # 0.05 from l2
    _still(a1, [-0.5, 0.09])  # 0.09 from l0
    _, rewards, terminations, truncations, infos = env.step(_noop_actions(env))
    assert rewards == {"agent_0": pytest.approx(-0.14 + 10), "agent_1": pytest.approx(9.86)}
    assert all(terminations.values()) and not any(truncations.values())
    assert all(info["is_success"] for info in infos.values())


def _spread_landmarks(world):
    for lm, pos in zip(world.landmarks, ([-0.8, 0.0], [0.0, 0.8], [0.8, 0.0])):
        _still(lm, pos)


def test_spread_reward_min_distances_and_collisions():
    env = make_parallel_env("spread")
    env.reset(seed=5)
    world = _world(env)
    _spread_landmarks(world)
    a0, a1, a2 = world.agents
    _still(a0, [-0.8, 0.1])  # 0.1 from landmark 0
    _still(a1, [0.7, 0.0])  # 0.1 from landmark 2
    _still(a2, [0.7, 0.2])  # 0.2 from a1: colliding (< 0.15 + 0.15)
    _, rewards, terminations, _, _ = env.step(_noop_actions(env))
    # landmark 1 (0, 0.8): nearest is a2 at sqrt(0.49 + 0.36)
    expected = -(0.1 + np.sqrt(0.85) + 0.1) - 1.0
    assert all(r == pytest.approx(expected) for r in rewards.values())
    assert len(set(rewards.values())) == 1
    assert not any(terminations.values())  # landmark 1 uncovered

    _still(a0, [0.0, 0.0])  # three mutually colliding agents, far from every landmark
    _still(a1, [0.1, 0.0])
    _still(a2, [0.05, 0.1])
    _, rewards, _, _, _ = env.step(_noop_actions(env))
    min_dists = [min(_dist(a.state.p_pos, lm.state.p_pos) for a in world.agents) for lm in world.landmarks]
    assert rewards["agent_0"] == pytest.approx(-sum(min_dists) - 3.0)

    _still(a0, [-0.8, 0.0])  # pairs at 0.29 < 0.3 collide, at 0.31 don't
    _still(a1, [-0.8, 0.29])
    _still(a2, [-0.8, 0.6])
    _, rewards, _, _, _ = env.step(_noop_actions(env))
    min_dists = [min(_dist(a.state.p_pos, lm.state.p_pos) for a in world.agents) for lm in world.landmarks]
    assert rewards["agent_0"] == pytest.approx(-sum(min_dists) - 1.0)

    _still(a0, [-0.8, 0.25])  # 0.25 from landmark 0: not covered (needs < 0.2)
    _still(a1, [0.0, 0.8])
    _still(a2, [0.8, 0.0])
    _, rewards, terminations, _, _ = env.step(_noop_actions(env))
    assert rewards["agent_0"] == pytest.approx(-0.25)
    assert not any(terminations.values())

    _still(a0, [-0.8, 0.15])  # every landmark covered (0.15 < 0.2), no collisions: success
    _, rewards, terminations, truncations, infos = env.step(_noop_actions(env))
    assert rewards == {name: pytest.approx(-0.15 + 10) for name in ("agent_0", "agent_1", "agent_2")}
    assert all(terminations.values()) and not any(truncations.values())
    assert all(info["is_success"] for info in infos.values())


def _listener_far_and_goal(env):
    world = _world(env)
    goal = world.agents[0].goal_b
    _still(goal, [-0.5, 0.0])
    _still(world.agents[1], [1.0, 0.0])
    return world, goal


@pytest.mark.parametrize("max_cycles", [25, 4])
def test_truncation_after_max_cycles_without_success(max_cycles):
    env = make_parallel_env("speaker_listener", max_cycles=max_cycles)
    env.reset(seed=6)
    _listener_far_and_goal(env)
    for step in range(1, max_cycles + 1):
        _, rewards, terminations, truncations, infos = env.step(_noop_actions(env))
        assert rewards["listener_0"] == pytest.approx(-1.5)
        assert not any(terminations.values())
        if step < max_cycles:
            assert not any(truncations.values()) and infos["listener_0"] == {}
    assert truncations == {"speaker_0": True, "listener_0": True}
    assert infos == {"speaker_0": {"is_success": False}, "listener_0": {"is_success": False}}
    assert env.agents == []


def test_success_on_the_last_step_is_a_termination():
    env = make_parallel_env("speaker_listener")
    env.reset(seed=7)
    world, goal = _listener_far_and_goal(env)
    for _ in range(MAX_CYCLES - 1):
        _, _, terminations, truncations, _ = env.step(_noop_actions(env))
        assert not any(terminations.values()) and not any(truncations.values())
    assert env.agents == ["speaker_0", "listener_0"]
    _still(world.agents[1], goal.state.p_pos + np.array([0.0, 0.05]))
    _, rewards, terminations, truncations, infos = env.step(_noop_actions(env))  # step 25
    assert rewards["listener_0"] == pytest.approx(-0.05 + SUCCESS_BONUS)
    assert terminations == {"speaker_0": True, "listener_0": True}
    assert truncations == {"speaker_0": False, "listener_0": False}
    assert infos["listener_0"]["is_success"] is True
    assert env.agents == []


def test_success_on_the_last_step_through_the_adapter():
    env = MultiAgentEnv(make_parallel_env("reference"))
    env.reset(seed=8)
    world = env.parallel_env.world
    a0, a1 = world.agents
    _still(a0, [1.5, 1.5])
    _still(a1, [-1.5, -1.5])
    noop = np.concatenate([NOOP_MOVE, np.zeros(10), NOOP_MOVE, np.zeros(10)]).astype(np.float32)
    for _ in range(MAX_CYCLES - 1):
        _, _, terminated, truncated, info = env.step(noop)
        assert not terminated and not truncated and "is_success" not in info
    _still(a0, a1.goal_b.state.p_pos)  # each on its own goal
    _still(a1, a0.goal_b.state.p_pos)
    _, reward, terminated, truncated, info = env.step(noop)
    assert terminated and not truncated
    assert reward == pytest.approx(SUCCESS_BONUS)
    assert info["is_success"] is True


# ---------------------------------------------------------------------------------------------------------
# the protocol matters: scripted policies succeed, random ones don't
# ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("task", THESIS_TASKS)
def test_scripted_protocol_succeeds(task):
    rate = _success_rate(task, SCRIPTS[task])
    assert rate >= 0.9, f"{task}: scripted success {rate:.2f}"


@pytest.mark.parametrize("task", THESIS_TASKS)
def test_random_soft_actions_rarely_succeed(task):
    policy = _random_soft_policy(task, np.random.default_rng(0))
    rate = _success_rate(task, lambda: policy)
    assert rate <= 0.15, f"{task}: random success {rate:.2f}"


def test_listener_that_ignores_the_speaker_mostly_fails():
    """Going to a fixed landmark instead of the announced one succeeds only about 1/3 of the time."""

    def deaf(obs):
        listener = obs["listener_0"]
        return {"speaker_0": np.zeros(3, np.float32), "listener_0": _move(listener[2:4], listener[0:2])}

    rate = _success_rate("speaker_listener", lambda: deaf)
    assert 0.15 <= rate <= 0.55


# ---------------------------------------------------------------------------------------------------------
# PettingZoo API
# ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("task", THESIS_TASKS)
def test_parallel_api_test(task):
    env = make_parallel_env(task)
    assert isinstance(env, ParallelEnv)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parallel_api_test(env, num_cycles=200)
    api_warnings = [str(w.message) for w in caught if "agent" in str(w.message).lower()]
    assert api_warnings == []
    for agent in env.possible_agents:
        assert isinstance(env.action_space(agent), spaces.Box)
        assert np.all(env.action_space(agent).low == 0.0) and np.all(env.action_space(agent).high == 1.0)


@pytest.mark.parametrize(
    ("task", "names", "obs_dims", "splits"),
    [
        ("speaker_listener", ("speaker_0", "listener_0"), (3, 11), ((3,), (5,))),
        ("reference", ("agent_0", "agent_1"), (21, 21), ((5, 10), (5, 10))),
        ("spread", ("agent_0", "agent_1", "agent_2"), (27, 27, 27), ((5, 5), (5, 5), (5, 5))),
    ],
)
def test_agent_spec_of_thesis_tasks(task, names, obs_dims, splits):
    env = MultiAgentEnv(make_parallel_env(task))
    spec = env.agent_spec
    assert spec.names == names
    assert spec.obs_dims == obs_dims
    assert spec.action_splits == splits
    assert spec.action_kinds == (SIMPLEX,) * len(names)
    assert env.action_space.shape == (sum(sum(s) for s in splits),)
    for name, dim in zip(names, obs_dims):
        assert env.parallel_env.observation_space(name).shape == (dim,)


# ---------------------------------------------------------------------------------------------------------
# the adapter
# ---------------------------------------------------------------------------------------------------------
def test_adapter_spaces_follow_possible_agents_order():
    env = MultiAgentEnv(make_parallel_env("speaker_listener"))
    assert isinstance(env.observation_space, spaces.Dict)
    assert list(env.observation_space.spaces) == ["speaker_0", "listener_0"]  # not sorted
    assert env.observation_space["speaker_0"].shape == (3,)
    assert env.observation_space["listener_0"].shape == (11,)
    assert all(s.dtype == np.float32 for s in env.observation_space.spaces.values())
    assert isinstance(env.action_space, spaces.Box)
    assert env.action_space.dtype == np.float32 and env.action_space.shape == (8,)
    np.testing.assert_array_equal(env.action_space.low, np.zeros(8))
    np.testing.assert_array_equal(env.action_space.high, np.ones(8))
    obs, info = env.reset(seed=0)
    assert list(obs) == ["speaker_0", "listener_0"] and info == {}
    assert obs in env.observation_space
    assert get_agent_spec(env) is env.agent_spec


@pytest.mark.parametrize("task", THESIS_TASKS)
def test_adapter_reward_and_info_contract(task):
    env = MultiAgentEnv(make_parallel_env(task))
    rng = np.random.default_rng(1)
    for episode in range(3):
        obs, _ = env.reset(seed=20 + episode)
        per_step = []
        for _ in range(MAX_CYCLES):
            action = rng.random(env.action_space.shape, dtype=np.float32)
            obs, reward, terminated, truncated, info = env.step(action)
            assert obs in env.observation_space and list(obs) == list(env.agent_spec.names)
            assert isinstance(reward, float) and isinstance(terminated, bool) and isinstance(truncated, bool)
            agent_rewards = info["agent_rewards"]
            assert agent_rewards.shape == (env.agent_spec.n_agents,)
            assert reward == pytest.approx(float(np.mean(agent_rewards)))
            per_step.append(agent_rewards)
            if terminated or truncated:
                break
            assert "is_success" not in info and "agent_returns" not in info
        assert terminated != truncated
        assert info["is_success"] is terminated  # thesis tasks: terminated <=> success
        np.testing.assert_allclose(info["agent_returns"], np.sum(per_step, axis=0))
        # the underlying world's shared reward, hand-checked for the last step (bonus included)
        scenario, world = env.parallel_env.scenario, env.parallel_env.world
        expected = scenario.shared_reward(world) + (SUCCESS_BONUS if terminated else 0.0)
        np.testing.assert_allclose(agent_rewards, expected)


def test_adapter_terminated_vs_truncated():
    env = MultiAgentEnv(make_parallel_env("speaker_listener"))
    script = SpeakerListenerScript()
    obs, _ = env.reset(seed=11)
    steps = 0
    terminated = truncated = False
    while not (terminated or truncated):
        obs, reward, terminated, truncated, info = env.step(env.from_env_actions(script(obs)))
        steps += 1
    assert terminated and not truncated and info["is_success"] is True and steps < MAX_CYCLES
    assert reward > SUCCESS_BONUS - 0.1

    env.reset(seed=12)
    world = env.parallel_env.world
    _still(world.agents[1], world.agents[0].goal_b.state.p_pos + np.array([1.0, 1.0]))
    noop = np.concatenate([np.zeros(3), NOOP_MOVE]).astype(np.float32)
    steps = 0
    terminated = truncated = False
    while not (terminated or truncated):
        _, reward, terminated, truncated, info = env.step(noop)
        steps += 1
    assert steps == MAX_CYCLES and truncated and not terminated and info["is_success"] is False
    assert reward == pytest.approx(-np.sqrt(2.0))
    np.testing.assert_allclose(info["agent_returns"], [-np.sqrt(2.0) * MAX_CYCLES] * 2)


@pytest.mark.parametrize("task", THESIS_TASKS)
def test_joint_action_round_trip(task):
    env = MultiAgentEnv(make_parallel_env(task))
    spec = env.agent_spec
    joint = np.random.default_rng(2).random(spec.joint_action_dim).astype(np.float32)
    actions = env.to_env_actions(joint)
    assert list(actions) == list(spec.names)
    offset = 0
    for name, dim in zip(spec.names, spec.action_dims):
        assert actions[name].dtype == np.float32 and actions[name].shape == (dim,)
        np.testing.assert_array_equal(actions[name], joint[offset : offset + dim])
        assert actions[name] in env.parallel_env.action_space(name)
        offset += dim
    np.testing.assert_array_equal(env.from_env_actions(actions), joint)
    split = spec.split_joint_action(joint)
    np.testing.assert_array_equal(spec.join_actions(split), joint)
    with pytest.raises(ValueError, match="expected"):
        env.to_env_actions(joint[:-1])
    with pytest.raises(ValueError):
        env.from_env_actions({spec.names[0]: actions[spec.names[0]]})


@pytest.mark.parametrize("task", THESIS_TASKS)
def test_sb3_check_env(task):
    check_env(MultiAgentEnv(make_parallel_env(task)), warn=True)


def test_make_vec_env_monitor_and_heterogeneous_obs():
    vec = make_vec_env("speaker_listener", n_envs=3, seed=0, backend="mpe2")
    assert isinstance(vec, DummyVecEnv) and vec.num_envs == 3
    assert list(vec.observation_space.spaces) == ["speaker_0", "listener_0"]
    obs = vec.reset()
    assert obs["speaker_0"].shape == (3, 3) and obs["listener_0"].shape == (3, 11)
    assert obs["speaker_0"].dtype == np.float32 and obs["listener_0"].dtype == np.float32
    spec = get_agent_spec(vec)
    assert spec.obs_dims == (3, 11) and spec.action_splits == ((3,), (5,))
    rng = np.random.default_rng(3)
    returns = np.zeros(3)
    finished = []
    for _ in range(MAX_CYCLES):
        obs, rewards, dones, infos = vec.step(rng.random((3, 8), dtype=np.float32))
        returns += rewards
        for i in np.flatnonzero(dones):
            episode = infos[i]["episode"]
            assert episode["r"] == pytest.approx(returns[i], abs=1e-5)  # mean-agent return
            assert episode["r"] == pytest.approx(np.mean(infos[i]["agent_returns"]), abs=1e-5)
            assert "is_success" in episode and "is_success" in infos[i]
            assert ("terminal_observation" in infos[i]) and set(infos[i]["terminal_observation"]) == set(spec.names)
            returns[i] = 0.0
            finished.append(i)
    assert sorted(finished) == [0, 1, 2]  # random actions: everyone truncated at 25
    vec.close()


def _rollout(vec, steps: int, action_seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(action_seed)
    obs = vec.reset()
    frames = [np.concatenate([obs[k] for k in obs], axis=1)]
    for _ in range(steps):
        obs, rewards, _, _ = vec.step(rng.random((vec.num_envs, vec.action_space.shape[0]), dtype=np.float32))
        frames.append(np.concatenate([obs[k] for k in obs] + [rewards[:, None]], axis=1))
    return frames


@pytest.mark.parametrize("task", THESIS_TASKS)
def test_seeds_reproduce(task):
    first = _rollout(make_vec_env(task, n_envs=2, seed=3, backend="mpe2"), 50, action_seed=0)
    second = _rollout(make_vec_env(task, n_envs=2, seed=3, backend="mpe2"), 50, action_seed=0)
    for a, b in zip(first, second):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(first[0][0], first[0][1])  # the two copies are seeded differently
    other = _rollout(make_vec_env(task, n_envs=2, seed=4, backend="mpe2"), 50, action_seed=0)
    assert not np.array_equal(first[0], other[0])


# ---------------------------------------------------------------------------------------------------------
# bad inputs
# ---------------------------------------------------------------------------------------------------------
def test_unknown_task_lists_known_ones():
    with pytest.raises(ValueError) as excinfo:
        make_parallel_env("sprad")
    message = str(excinfo.value)
    assert "sprad" in message and "spread" in message and "speaker_listener" in message
    assert SPREAD in message
    with pytest.raises(ValueError, match="sprad"):
        make_vec_env("sprad")
    with pytest.raises(TypeError):
        make_parallel_env(3)
    assert set(THESIS_TASKS) == {"speaker_listener", "reference", "spread"}
    assert set(known_tasks()) == set(THESIS_TASKS) | set(MPE2_TASKS)


def test_an_mpe2_name_of_the_other_mpe2_version_names_the_installed_one():
    other = {"simple_spread_v3": "simple_spread_v4", "simple_spread_v4": "simple_spread_v3"}[SPREAD]
    assert other not in MPE2_TASKS and SPREAD in MPE2_TASKS
    with pytest.raises(ValueError) as excinfo:
        make_parallel_env(other)
    message = str(excinfo.value)
    assert f"not in the installed mpe2 {MPE2_VERSION}" in message and f"name for it is {SPREAD!r}" in message
    assert sorted(MPE2_TASKS) == sorted(name.split("/")[1] for name in mpe_environments)  # the installed names
    assert mpe2_task("simple_speaker_listener") == "simple_speaker_listener_v4"
    with pytest.raises(ValueError, match="no environment 'simple_sprad'"):
        mpe2_task("simple_sprad")


def test_unknown_kwarg_is_named():
    with pytest.raises(ValueError, match="colour_scheme"):
        make_parallel_env("spread", colour_scheme=1)
    with pytest.raises(ValueError, match="colour_scheme"):
        make_vec_env("reference", n_envs=2, colour_scheme=1)
    with pytest.raises(ValueError, match="bogus"):
        make_parallel_env(SPREAD, bogus=True)


@pytest.mark.parametrize("bad", [0, -3, 2.5, "25", True])
def test_bad_max_cycles(bad):
    with pytest.raises(ValueError, match="max_cycles"):
        make_parallel_env("speaker_listener", max_cycles=bad)


def test_bad_render_mode():
    with pytest.raises(ValueError, match="render_mode"):
        make_parallel_env("spread", render_mode="ascii")


@pytest.mark.parametrize("bad", [0, -1, 1.5, True])
def test_bad_n_envs(bad):
    with pytest.raises(ValueError, match="n_envs"):
        make_vec_env("spread", n_envs=bad)


def test_one_parallel_env_instance_cannot_be_copied():
    with pytest.raises(ValueError, match="n_envs"):
        make_vec_env(make_parallel_env("spread"), n_envs=2)
    vec = make_vec_env(make_parallel_env("spread"), n_envs=1)
    assert vec.reset()["agent_0"].shape == (1, 27)


def test_mpe2_discrete_actions_are_refused():
    with pytest.raises(ValueError, match="continuous_actions"):
        make_parallel_env(SPREAD, continuous_actions=False)
    assert make_parallel_env(SPREAD, continuous_actions=True).possible_agents == [
        "agent_0",
        "agent_1",
        "agent_2",
    ]


# ---------------------------------------------------------------------------------------------------------
# mpe2 originals
# ---------------------------------------------------------------------------------------------------------
def test_mpe2_originals_by_module_name():
    spread = make_parallel_env(SPREAD, N=4, max_cycles=7)
    assert spread.possible_agents == [f"agent_{i}" for i in range(4)]
    for agent in spread.possible_agents:
        space = spread.action_space(agent)
        assert isinstance(space, spaces.Box) and space.shape == (5,)
        assert np.all(space.low == 0.0) and np.all(space.high == 1.0)
    env = MultiAgentEnv(spread)
    assert env.agent_spec.action_splits == ((5,),) * 4 and env.agent_spec.action_kinds == (SIMPLEX,) * 4
    env.reset(seed=0)
    for step in range(1, 8):
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        assert truncated is (step == 7) and not terminated
    assert "agent_returns" in info

    adversary = make_parallel_env("simple_adversary_v3", N=3)
    assert adversary.possible_agents == ["adversary_0", "agent_0", "agent_1", "agent_2"]
    assert all(isinstance(adversary.action_space(a), spaces.Box) for a in adversary.possible_agents)

    for task in ("simple_speaker_listener_v4", "simple_reference_v3"):
        env = make_parallel_env(task)
        assert all(np.all(env.action_space(a).high == 1.0) for a in env.possible_agents)
    spec = MultiAgentEnv(make_parallel_env("simple_speaker_listener_v4")).agent_spec
    assert spec.action_splits == ((3,), (5,))
    reference = simple_adversary_v3.parallel_env(N=3, continuous_actions=True)  # mpe2 itself, unchanged
    for agent in reference.possible_agents:
        assert adversary.observation_space(agent) == reference.observation_space(agent)
        assert adversary.action_space(agent) == reference.action_space(agent)
    ours, _ = adversary.reset(seed=5)
    theirs, _ = reference.reset(seed=5)
    for agent in reference.possible_agents:
        np.testing.assert_array_equal(ours[agent], theirs[agent])
    vec = make_vec_env("simple_adversary_v3", n_envs=2, seed=0, N=3)
    assert vec.reset()["adversary_0"].shape == (2,) + reference.observation_space("adversary_0").shape


# ---------------------------------------------------------------------------------------------------------
# other PettingZoo envs: fakes
# ---------------------------------------------------------------------------------------------------------
class _DropAgentEnv(ParallelEnv):
    """Two agents; ``b`` leaves at step 2 (terminated, or, with ``vanish``, simply gone), ``a`` goes on to 5."""

    metadata = {"name": "drop_agent_v0"}

    def __init__(self, vanish: bool = False) -> None:
        self.possible_agents = ["a", "b"]
        self.agents: list[str] = []
        self.vanish = vanish
        self._obs_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self._act_space = spaces.Box(0.0, 1.0, (2,), dtype=np.float32)

    def observation_space(self, agent):
        return self._obs_space

    def action_space(self, agent):
        return self._act_space

    def reset(self, seed=None, options=None):
        self.agents = self.possible_agents[:]
        self.t = 0
        return {a: np.zeros(2, np.float32) for a in self.agents}, {a: {} for a in self.agents}

    def step(self, actions):
        self.t += 1
        live = self.agents[:]
        if self.t == 2 and self.vanish:
            live = self.agents = ["a"]
        obs = {a: np.full(2, 0.1 * self.t, np.float32) for a in live}
        rewards = {a: 1.0 for a in live}
        terminations = {a: (a == "b" and self.t == 2) for a in live}
        truncations = {a: self.t >= 5 for a in live}
        self.agents = [a for a in live if not (terminations[a] or truncations[a])]
        return obs, rewards, terminations, truncations, {a: {} for a in live}


@pytest.mark.parametrize("vanish", [False, True])
def test_agents_leaving_early_name_black_death(vanish):
    env = MultiAgentEnv(_DropAgentEnv(vanish=vanish))
    env.reset(seed=0)
    _, _, terminated, truncated, _ = env.step(env.action_space.sample())
    assert not terminated and not truncated
    with pytest.raises(ValueError, match=r"supersuit\.black_death_v3"):
        env.step(env.action_space.sample())


def test_black_death_makes_leaving_agents_work():
    env = MultiAgentEnv(supersuit.black_death_v3(_DropAgentEnv()))
    env.reset(seed=0)
    for step in range(1, 8):
        obs, _, terminated, truncated, info = env.step(env.action_space.sample())
        if step >= 3 and not (terminated or truncated):
            np.testing.assert_array_equal(obs["b"], np.zeros(2))  # b is dead: zero observation, zero reward
            np.testing.assert_array_equal(info["agent_rewards"], [1.0, 0.0])
        if terminated or truncated:
            break
    # SuperSuit's black_death ends the episode one step after the last agent finished (its own done rule).
    assert (terminated or truncated) and step <= 6
    np.testing.assert_array_equal(info["agent_returns"], [5.0, 2.0])


class _DiscreteEnv(ParallelEnv):
    """A Discrete(4) agent and a MultiDiscrete([2, 3]) agent; different rewards; 3 steps."""

    metadata = {"name": "discrete_v0"}

    def __init__(self) -> None:
        self.possible_agents = ["d", "m"]
        self.agents: list[str] = []
        self._obs = {a: spaces.Box(-np.inf, np.inf, (3,), dtype=np.float32) for a in self.possible_agents}
        self._act = {"d": spaces.Discrete(4), "m": spaces.MultiDiscrete([2, 3])}
        self.received: list[dict] = []

    def observation_space(self, agent):
        return self._obs[agent]

    def action_space(self, agent):
        return self._act[agent]

    def reset(self, seed=None, options=None):
        self.agents = self.possible_agents[:]
        self.t = 0
        return {a: np.zeros(3, np.float32) for a in self.agents}, {a: {} for a in self.agents}

    def step(self, actions):
        for agent, action in actions.items():
            assert self._act[agent].contains(action), (agent, action)
        self.received.append(actions)
        self.t += 1
        obs = {"d": np.full(3, float(actions["d"]), np.float32), "m": np.asarray([*actions["m"], 0], np.float32)}
        rewards = {"d": 1.0, "m": 3.0}
        done = self.t >= 3
        self.agents = [] if done else self.possible_agents[:]
        return (
            obs,
            rewards,
            {"d": False, "m": False},
            {"d": done, "m": done},
            {"d": {}, "m": {}},
        )


def test_discrete_agents_get_onehot_actions():
    env = MultiAgentEnv(_DiscreteEnv())
    spec = env.agent_spec
    assert spec.action_kinds == (ONEHOT, ONEHOT)
    assert spec.action_splits == ((4,), (2, 3))
    assert env.action_space.shape == (9,)
    joint = np.array([0.1, 0.6, 0.2, 0.1, 0.3, 0.7, 0.2, 0.1, 0.7], dtype=np.float32)
    actions = env.to_env_actions(joint)
    assert actions["d"] == 1 and isinstance(actions["d"], int)
    np.testing.assert_array_equal(actions["m"], [1, 2])
    np.testing.assert_array_equal(env.from_env_actions(actions), [0, 1, 0, 0, 0, 1, 0, 0, 1])
    np.testing.assert_array_equal(env.from_env_actions({"d": 3, "m": np.array([0, 1])}), [0, 0, 0, 1, 1, 0, 0, 1, 0])

    env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(joint)
    assert env.parallel_env.received[-1]["d"] == 1
    np.testing.assert_array_equal(obs["m"], [1, 2, 0])
    assert reward == pytest.approx(2.0)  # mean of 1 and 3
    np.testing.assert_array_equal(info["agent_rewards"], [1.0, 3.0])
    env.step(joint)
    _, _, terminated, truncated, info = env.step(joint)
    assert truncated and not terminated
    np.testing.assert_array_equal(info["agent_returns"], [3.0, 9.0])
    assert "is_success" not in info  # the env reports none
    check_env(MultiAgentEnv(_DiscreteEnv()), warn=True)


# ---------------------------------------------------------------------------------------------------------
# SuperSuit in front of the adapter
# ---------------------------------------------------------------------------------------------------------
def test_supersuit_frame_stack_composes():
    stacked = supersuit.frame_stack_v1(make_parallel_env("speaker_listener"), 3)
    env = MultiAgentEnv(stacked)
    spec = env.agent_spec
    assert spec.obs_dims == (9, 33)
    assert spec.action_splits == ((3,), (5,)) and spec.action_kinds == (SIMPLEX, SIMPLEX)
    task = stacked.unwrapped
    assert isinstance(task, ParticleTaskEnv)
    obs, _ = env.reset(seed=0)
    current = [task.scenario.observation(a, task.world) for a in task.world.agents]
    np.testing.assert_allclose(obs["listener_0"][22:33], current[1], atol=1e-6)
    np.testing.assert_array_equal(obs["listener_0"][:22], np.zeros(22))
    previous = obs["listener_0"][22:33].copy()
    obs, _, terminated, truncated, info = env.step(env.action_space.sample())
    current = [task.scenario.observation(a, task.world) for a in task.world.agents]
    np.testing.assert_allclose(obs["listener_0"][22:33], current[1], atol=1e-6)
    np.testing.assert_allclose(obs["listener_0"][11:22], previous, atol=1e-6)
    np.testing.assert_allclose(obs["speaker_0"][6:9], current[0], atol=1e-6)
    for _ in range(MAX_CYCLES):
        if terminated or truncated:
            break
        obs, _, terminated, truncated, info = env.step(env.action_space.sample())
    assert terminated or truncated
    assert "agent_returns" in info and "is_success" in info
    vec = make_vec_env(lambda: supersuit.frame_stack_v1(make_parallel_env("spread"), 3), n_envs=2, seed=0)
    assert vec.reset()["agent_0"].shape == (2, 81)
    vec.step(np.full((2, 30), 0.2, dtype=np.float32))


def test_adapter_is_a_gymnasium_env():
    env = MultiAgentEnv(make_parallel_env("spread"))
    assert isinstance(env, gym.Env)
    obs, _ = env.reset(seed=0)
    obs2, _ = env.reset(seed=0)
    for name in obs:
        np.testing.assert_array_equal(obs[name], obs2[name])


# ---------------------------------------------------------------------------------------------------------
# ParallelEnv wrappers (rl_zoo3's env_wrapper format)
# ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("task", ["spread", SPREAD])
def test_env_wrapper_equals_supersuit_applied_by_hand(task):
    spec = [{"supersuit.frame_stack_v1": {"stack_size": 3}}, {"supersuit.dtype_v0": {"dtype": "float32"}}]
    vec = make_vec_env(task, n_envs=1, seed=5, env_wrapper=spec)
    assert isinstance(vec, DummyVecEnv)  # the batched backend applies no wrappers
    by_hand = MultiAgentEnv(supersuit.dtype_v0(supersuit.frame_stack_v1(make_parallel_env(task), 3), np.float32))
    assert vec.observation_space == by_hand.observation_space
    plain = MultiAgentEnv(make_parallel_env(task))
    assert vec.observation_space["agent_0"].shape == (3 * plain.agent_spec.obs_dims[0],)
    obs, ref_obs = vec.reset(), by_hand.reset(seed=5)[0]
    rng = np.random.default_rng(0)
    for _ in range(30):  # across an episode end: the stack restarts with the new episode
        for name in by_hand.agent_spec.names:
            np.testing.assert_array_equal(obs[name][0], ref_obs[name])
        action = rng.random((1, vec.action_space.shape[0]), dtype=np.float32)
        obs, _, dones, _ = vec.step(action)
        ref_obs, _, term, trunc, _ = by_hand.step(action[0])
        assert dones[0] == (term or trunc)
        if term or trunc:
            ref_obs, _ = by_hand.reset()
    with pytest.raises(NotImplementedError, match="supersuit.*cannot save its state"):
        vec.envs[0].unwrapped.get_state()  # a frame stack is state the adapter cannot save: resume is not exact
    plain.reset(seed=0)
    plain.get_state()  # unwrapped, or under PettingZoo's own wrappers: it can


def test_env_wrapper_errors_name_the_entry():
    with pytest.raises(ValueError, match="env_wrapper 'supersuit.nope_v0' cannot be imported"):
        make_vec_env("spread", env_wrapper="supersuit.nope_v0")
    with pytest.raises(ValueError, match=r"env_wrapper 'supersuit.frame_stack_v1' with \{'stack_size': -1\}"):
        make_vec_env("spread", env_wrapper={"supersuit.frame_stack_v1": {"stack_size": -1}})
    with pytest.raises(TypeError, match="returned str, not a PettingZoo ParallelEnv"):
        make_vec_env("spread", env_wrapper="builtins.str")


def test_agent_specs_pickled_under_their_old_module_still_load():
    """Models and replay buffers saved before the agent spec moved to sb3_marl.envs name sb3_marl.common.agents."""
    import pickle

    spec = get_agent_spec(make_vec_env("spread", 1))
    saved_before_the_move = pickle.dumps(spec, protocol=0).replace(b"sb3_marl.envs.agents", b"sb3_marl.common.agents")
    assert b"sb3_marl.common.agents" in saved_before_the_move
    assert pickle.loads(saved_before_the_move) == spec
