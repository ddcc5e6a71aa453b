"""``thesis_code=True``: the thesis tasks as the thesis code's env fork has them (docs/deviations.md, "Tasks").

Held to a plain transcription of the fork (``fork_transcription.py``) step by step, on both backends, to hand-computed
rewards of a placed state, and end to end: the fork's per-agent rewards reach each agent's row of the replay storage.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from fork_transcription import ForkTask
from test_batched import _random_policy, _run_parity, _world
from test_envs import SCRIPTS

from sb3_marl import MADDPG, RecMADDPG
from sb3_marl.envs import THESIS_TASKS, make_parallel_env, make_vec_env, mpe2_task
from sb3_marl.envs.adapter import MultiAgentEnv
from sb3_marl.envs.batched import BatchedParticleVecEnv
from sb3_marl.envs.particle_tasks import FORK_MOVE_ORDER, SUCCESS_BONUS

TOL = 1e-5


def _fork_moves(script_factory):
    """A scripted policy written for mpe2's movement sign, translated to the fork's."""

    def factory():
        script = script_factory()

        def policy(obs):
            out = {}
            for name, action in script(obs).items():
                action = np.array(action, dtype=np.float32)
                if name != "speaker_0":  # every agent but the speaker moves
                    action[:5] = action[:5][FORK_MOVE_ORDER]
                out[name] = action
            return out

        return policy

    return factory


def _batched_state(vec: BatchedParticleVecEnv, k: int):
    return vec.pos[k].copy(), vec.vel[k].copy(), vec.comm[k].copy(), vec.goals[k].copy()


def _world_state(world):
    entities = world.agents + world.landmarks
    pos = np.array([e.state.p_pos for e in entities])
    vel = np.array([e.state.p_vel for e in entities])
    comm = np.array([a.state.c for a in world.agents])
    # mpe2's speaker_listener keeps its goals in _goal_b (its goal_b property asserts); the others in goal_b
    goal_of = [a._goal_b if hasattr(a, "_goal_b") else getattr(a, "goal_b", None) for a in world.agents]
    goals = [next(i for i, lm in enumerate(world.landmarks) if lm is g) for g in goal_of if g is not None]
    return pos, vel, comm, np.array(goals)


def _compare(fork: ForkTask, obs, agent_rewards, success, names, k=None):
    f_obs, f_rewards, f_dones = fork.last
    for i, name in enumerate(names):
        ours = obs[name] if k is None else obs[name][k]
        np.testing.assert_allclose(ours, f_obs[i], atol=TOL, err_msg=f"{fork.task}: {name}'s observation")
    np.testing.assert_allclose(agent_rewards, f_rewards, atol=TOL, err_msg=f"{fork.task}: per-agent rewards")
    assert success == all(f_dones)


@pytest.mark.parametrize("task", THESIS_TASKS)
@pytest.mark.parametrize("policy", ["random", "scripted"])
def test_batched_thesis_code_tasks_follow_the_fork_step_by_step(task, policy):
    """Each step from the batched copy's state: the fork's next observations, per-agent rewards and done."""
    n = 4
    vec = BatchedParticleVecEnv(task, n_envs=n, seed=3, thesis_code=True)
    spec = vec.agent_spec
    rng = np.random.default_rng(7)
    obs = vec.reset()
    factory = _fork_moves(SCRIPTS[task]) if policy == "scripted" else (lambda: _random_policy(spec, rng))
    policies = [factory() for _ in range(n)]
    successes = checked = collisions = 0
    for _ in range(3 * 25):
        per_copy = [policies[k]({name: obs[name][k] for name in spec.names}) for k in range(n)]
        joint = np.stack([np.concatenate([a[name] for name in spec.names]) for a in per_copy])
        forks = []
        for k in range(n):
            fork = ForkTask(task)
            fork.load(*_batched_state(vec, k))
            fork.last = fork.step([per_copy[k][name] for name in spec.names])
            forks.append(fork)
        obs, _, dones, infos = vec.step(joint)
        for k, fork in enumerate(forks):
            success = bool(infos[k].get("is_success", False))
            shown = infos[k]["terminal_observation"] if dones[k] else obs
            _compare(fork, shown, infos[k]["agent_rewards"], success, spec.names, None if dones[k] else k)
            successes += success
            checked += 1
            collisions += len(set(np.round(fork.last[1], 6))) > 1
            if dones[k]:
                policies[k] = factory()
    assert checked == 3 * 25 * n
    if policy == "scripted":
        assert successes >= n, f"{task}: the scripted protocol should reach the goal ({successes} successes)"
    if task == "spread" and policy == "random":
        assert collisions > 0, "per-agent rewards should differ on some step (collisions)"


@pytest.mark.parametrize("task", THESIS_TASKS)
def test_mpe2_path_thesis_code_tasks_follow_the_fork_step_by_step(task):
    env = MultiAgentEnv(make_parallel_env(task, thesis_code=True))
    spec, rng = env.agent_spec, np.random.default_rng(11)
    policy = _random_policy(spec, rng)
    obs, _ = env.reset(seed=5)
    for _ in range(60):
        actions = policy(obs)
        fork = ForkTask(task)
        fork.load(*_world_state(env.parallel_env.world))
        fork.last = fork.step([actions[name] for name in spec.names])
        obs, _, terminated, truncated, info = env.step(env.from_env_actions(actions))
        _compare(fork, obs, info["agent_rewards"], bool(info.get("is_success", False)), spec.names)
        if terminated or truncated:
            obs, _ = env.reset()


@pytest.mark.parametrize("task", THESIS_TASKS)
def test_thesis_code_batched_equals_the_mpe2_path_over_whole_episodes(task):
    spec = MultiAgentEnv(make_parallel_env(task, thesis_code=True)).agent_spec
    rng = np.random.default_rng(2)
    assert _run_parity(task, lambda: _random_policy(spec, rng), thesis_code=True) >= 3 * 3 * 25 - 3
    _run_parity(task, _fork_moves(SCRIPTS[task]), episodes=3, thesis_code=True)


def _spread_world_with(agent_pos, landmark_pos):
    env = make_parallel_env("spread", thesis_code=True)
    env.reset(seed=0)
    world = env.world
    for agent, p in zip(world.agents, agent_pos):
        agent.state.p_pos, agent.state.p_vel = np.array(p, dtype=float), np.zeros(2)
    for lm, p in zip(world.landmarks, landmark_pos):
        lm.state.p_pos = np.array(p, dtype=float)
    return env


@pytest.mark.parametrize("backend", ["mpe2", "batched"])
def test_spread_rewards_of_a_placed_state_by_hand(backend):
    """Agents 0 and 1 overlap (0.25 apart < 0.3) and push towards each other as hard as the contact pushes them
    apart, agent 2 is alone: after the step 0 and 1 still overlap (the hand formula takes the positions after it).

    The fork: each agent -sum_l min_a d(a, l), minus 1 for every agent within 0.3 of it, itself included:
    agents 0 and 1 pay 2, agent 2 pays 1. The text: one shared reward with one colliding pair."""
    agents = [(-0.125, 0.0), (0.125, 0.0), (0.8, 0.8)]
    landmarks = [(-0.5, 0.5), (0.5, -0.5), (0.8, 0.9)]
    silent = np.zeros(5, np.float32)
    plus_x, minus_x = np.float32([0, 1, 0, 0, 0]), np.float32([0, 0, 1, 0, 0])  # the fork's sign
    actions = [np.r_[plus_x, silent], np.r_[minus_x, silent], np.r_[np.float32([1, 0, 0, 0, 0]), silent]]
    rewards = {}
    for thesis_code in (False, True):
        env = _spread_world_with(agents, landmarks)
        if backend == "batched":
            vec = BatchedParticleVecEnv("spread", n_envs=1, seed=0, thesis_code=thesis_code)
            vec.reset()
            vec.load_world(0, env.world)
            _, _, _, infos = vec.step(np.concatenate(actions)[None])
            step_rewards, pos = infos[0]["agent_rewards"], vec.pos[0]
        else:
            env.thesis_code = thesis_code
            _, r, _, _, _ = env.step(dict(zip(env.possible_agents, actions)))
            step_rewards = np.array([r[name] for name in env.possible_agents])
            pos = np.array([e.state.p_pos for e in env.world.agents + env.world.landmarks])
        covering = sum(min(np.linalg.norm(pos[a] - pos[3 + j]) for a in range(3)) for j in range(3))
        assert np.linalg.norm(pos[0] - pos[1]) < 0.3 < min(np.linalg.norm(pos[2] - pos[a]) for a in (0, 1))
        rewards[thesis_code] = (step_rewards, covering)
    fork, covering = rewards[True]
    np.testing.assert_allclose(fork, [-covering - 2, -covering - 2, -covering - 1], atol=1e-9)
    text, covering = rewards[False]
    np.testing.assert_allclose(text, [-covering - 1] * 3, atol=1e-9)


@pytest.mark.parametrize("backend", ["mpe2", "batched"])
def test_spread_success_bonus_reaches_every_agent_under_the_fork(backend):
    """Every landmark under an agent, agents 0.5 apart: each agent's reward is its own covering term, -1 for itself
    and the +10 bonus; the episode terminates as a success."""
    agents = [(-0.5, 0.0), (0.0, 0.0), (0.5, 0.0)]
    landmarks = [(-0.5, 0.05), (0.0, 0.05), (0.5, 0.05)]
    noop = np.r_[np.float32([1, 0, 0, 0, 0]), np.zeros(5, np.float32)]
    env = _spread_world_with(agents, landmarks)
    if backend == "batched":
        vec = BatchedParticleVecEnv("spread", n_envs=1, seed=0, thesis_code=True)
        vec.reset()
        vec.load_world(0, env.world)
        _, _, dones, infos = vec.step(np.tile(noop, 3)[None])
        r, success, done = infos[0]["agent_rewards"], infos[0]["is_success"], dones[0]
    else:
        _, rew, term, _, info = env.step({name: noop for name in env.possible_agents})
        r, success, done = [rew[n] for n in env.possible_agents], info["agent_0"]["is_success"], term["agent_0"]
    np.testing.assert_allclose(r, [-3 * 0.05 - 1 + SUCCESS_BONUS] * 3, atol=1e-9)
    assert success and done


def test_fork_physics_moves_on_the_first_step_and_mpe2_one_step_later():
    """The fork integrates the velocity first: an action moves the agent on the same step. mpe2 moves the
    position with the previous velocity (zero after a reset): the agent moves one step later. The fork's
    movement sign is the original MPE's: entry 1 pushes towards +x."""
    push = np.r_[np.float32([0, 1, 0, 0, 0])]
    x = {}
    for thesis_code in (False, True):
        env = make_parallel_env("speaker_listener", thesis_code=thesis_code)
        env.reset(seed=0)
        start = env.world.agents[1].state.p_pos.copy()
        env.step({"speaker_0": np.zeros(3, np.float32), "listener_0": push})
        x[thesis_code] = env.world.agents[1].state.p_pos - start
    np.testing.assert_allclose(x[False], [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(x[True], [5.0 * 0.1 * 0.1, 0.0], atol=1e-9)  # u = +5 (sensitivity), v = u dt, dx = v dt


def test_fork_per_agent_rewards_reach_each_agents_replay_row():
    """End to end (env -> collection -> replay storage): each agent's stored reward is the fork's reward of that
    agent, recomputed here from the stored next observations (landmark offsets give every agent's position)."""
    model = MADDPG("MlpPolicy", "spread", thesis_code_compat=True, n_envs=8, learning_starts=10**6, seed=0)
    model.learn(800)
    buf = model.replay_buffer
    rows = np.flatnonzero(buf.lengths > 0)
    differing = checked = 0
    for row in rows:
        for t in range(int(buf.lengths[row])):
            nxt = buf.observations[row, t + 1].astype(np.float64).reshape(3, 27)
            rel = nxt[:, 2:8].reshape(3, 3, 2)  # rel[i, l] = landmark l minus agent i
            covering = np.linalg.norm(rel, axis=2).min(axis=0).sum()
            agent_dist = np.linalg.norm(rel[:, None, 0] - rel[None, :, 0], axis=2)  # p_j - p_i = rel[i] - rel[j]
            if np.any(np.abs(agent_dist - 0.3) < 1e-4) or np.any(np.abs(np.linalg.norm(rel, axis=2) - 0.2) < 1e-4):
                continue  # float32 storage cannot decide these edges
            success = bool(np.all(np.linalg.norm(rel, axis=2).min(axis=0) < 0.2))
            expected = -covering - (agent_dist < 0.3).sum(axis=1) + (SUCCESS_BONUS if success else 0.0)
            np.testing.assert_allclose(buf.rewards[row, t], expected, atol=1e-4)
            differing += len(set(np.round(expected, 4))) > 1
            checked += 1
    assert checked > 700 and differing > 0


def test_thesis_code_compat_builds_the_code_tasks_from_a_task_name_and_warns_otherwise():
    for algo in (MADDPG, RecMADDPG):
        policy = "MlpPolicy" if algo is MADDPG else "MlpLstm"
        assert algo(policy, "spread", thesis_code_compat=True, n_envs=2).get_env().thesis_code is True
        assert algo(policy, "spread", n_envs=2).get_env().thesis_code is False
    with pytest.warns(
        UserWarning, match="semantics build its tasks with {'thesis_code': True}, the env given was built"
    ):
        MADDPG("MlpPolicy", make_vec_env("spread", 2), thesis_code_compat=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        MADDPG("MlpPolicy", make_vec_env("spread", 2, thesis_code=True), thesis_code_compat=True)
        MADDPG("MlpPolicy", mpe2_task("simple_spread"), thesis_code_compat=True, n_envs=2)  # no thesis task


def test_loading_a_thesis_code_model_onto_a_task_name_builds_the_code_tasks(tmp_path):
    MADDPG("MlpPolicy", "reference", thesis_code_compat=True, n_envs=2).save(tmp_path / "m")
    assert MADDPG.load(tmp_path / "m", env="reference").get_env().thesis_code is True


def test_thesis_code_must_be_a_bool():
    with pytest.raises(ValueError, match="thesis_code must be True or False, got 'yes'"):
        make_parallel_env("spread", thesis_code="yes")
    with pytest.raises(ValueError, match="unknown argument"):
        make_parallel_env("simple_speaker_listener_v4", thesis_code=True)


def test_world_state_helper_reads_the_mpe2_world():
    env = make_parallel_env("reference", thesis_code=True)
    env.reset(seed=1)
    pos, vel, comm, goals = _world_state(_world(env))
    assert pos.shape == (5, 2) and comm.shape == (2, 10) and goals.shape == (2,)


def test_zoo_records_the_code_tasks_in_run_yml_and_config_yml(tmp_path):
    import yaml

    from sb3_marl.zoo import cli

    logs = str(tmp_path / "logs")
    common = ["--task", "spread", "--algo", "maddpg", "-n", "300", "--eval-freq", "300", "--eval-episodes", "2"]
    common += ["--n-envs", "4", "-f", logs, "-v", "0", "--save-freq", "300"]
    assert cli.main([*common, "-params", "thesis_code_compat:True"]) == 0  # the algorithm and its tasks
    assert cli.main([*common, "--env-kwargs", "thesis_code:True"]) == 0  # the tasks only
    assert cli.main(common) == 0
    recorded = []
    for n in (1, 2, 3):
        run = yaml.safe_load(open(f"{logs}/maddpg/spread_{n}/run.yml"))
        config = yaml.safe_load(open(f"{logs}/maddpg/spread_{n}/spread/config.yml"))
        recorded.append((run["env_kwargs"].get("thesis_code", False), config["thesis_code_compat"]))
    assert recorded == [(True, True), (True, False), (False, False)]
    run = yaml.safe_load(open(f"{logs}/maddpg/spread_1/run.yml"))
    assert run["finished"]
