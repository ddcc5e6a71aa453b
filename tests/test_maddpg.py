"""MADDPG: SB3 conformity, the update math, the observation model and agent models."""

from __future__ import annotations

import copy
import glob
import math
import os
import warnings

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv
from toy_envs import FiveStepEnv

from sb3_marl import MADDPG, RecMADDPG
from sb3_marl.common.buffers import FreshNoiseDraws, MultiAgentReplayBuffer, NoiseDraws
from sb3_marl.common.distributions import (
    categorical_entropy_split,
    gumbel_softmax_split,
    relaxed_log_prob,
    relaxed_log_prob_split,
    softmax_split,
)
from sb3_marl.common.observation_model import ActionSimplices, OtherAgentsObservationModel, WholeActionSimplex
from sb3_marl.envs import MultiAgentEnv, make_parallel_env, make_vec_env, mpe2_task
from sb3_marl.maddpg import MlpPolicy

SMALL = dict(batch_size=32, learning_starts=100, buffer_size=5000, model_batch_size=16, model_gradient_steps=2)


def small_model(env="speaker_listener", **kwargs) -> MADDPG:
    # a task name as one env copy (by default it gets the zoo's 32): these tests count env steps one by one
    one_copy = {"n_envs": 1} if isinstance(env, str) else {}
    params = {**SMALL, **one_copy, "seed": 0, "device": "cpu", **kwargs}
    return MADDPG("MlpPolicy", env, **params)


def flat_params(module: th.nn.Module) -> th.Tensor:
    return th.cat([p.detach().flatten() for p in module.parameters()])


def agent_models(policy) -> dict:
    """``{"i_j": agent i's model of agent j}``."""
    return {f"{i}_{j}": policy.agent_model(i, j) for i, j in policy.model_pairs}


# -- construction ------------------------------------------------------------------------------------------
def test_policy_aliases_and_bad_policy():
    assert MADDPG.policy_aliases["MlpPolicy"] is MlpPolicy
    assert MADDPG.policy_aliases["Mlp"] is MlpPolicy
    assert isinstance(small_model().policy, MlpPolicy)
    with pytest.raises(ValueError, match="unknown policy 'CnnPolicy'.*MlpPolicy"):
        MADDPG("CnnPolicy", "speaker_listener")


@pytest.mark.parametrize("kind", ["name", "parallel", "adapter", "vec"])
def test_env_inputs_resolve_to_the_same_agents(kind):
    env = {
        "name": "speaker_listener",
        "parallel": make_parallel_env("speaker_listener"),
        "adapter": MultiAgentEnv(make_parallel_env("speaker_listener")),
        "vec": make_vec_env("speaker_listener", n_envs=2),
    }[kind]
    model = small_model(env)
    assert model.agent_spec.names == ("speaker_0", "listener_0")
    assert model.agent_spec.action_splits == ((3,), (5,))
    model.learn(200)
    assert model.num_timesteps == 200


def test_bad_env_and_arguments():
    with pytest.raises(ValueError, match="unknown task 'nope'"):
        MADDPG("MlpPolicy", "nope")
    with pytest.raises(ValueError, match="unsupported env"):
        MADDPG("MlpPolicy", 42)
    with pytest.raises(ValueError, match="other_obs_sigma must be a number >= 0, got -0.1"):
        small_model(other_obs_sigma=-0.1)
    with pytest.raises(ValueError, match="other_act_tau must be None .* > 0, got 0"):
        small_model(other_act_tau=0)
    with pytest.raises(ValueError, match="critic_inputs must be one of .*'joint'.*got 'all'"):
        small_model(critic_inputs="all")
    with pytest.raises(ValueError, match="train_freq must be an integer >= 1, got 0"):
        small_model(train_freq=0)
    with pytest.raises(ValueError, match="train_freq counts environment steps"):
        small_model(train_freq=(1, "episode"))


def test_default_hyperparameters_are_the_thesis_ones():
    model = MADDPG("MlpPolicy", "speaker_listener", buffer_size=1000, n_envs=1)
    assert (model.learning_rate, model.critic_learning_rate, model.gamma, model.tau) == (1e-3, 1e-2, 0.95, 0.01)
    assert (model.batch_size, model.train_freq.frequency, model.gradient_steps) == (1024, 100, 1)
    assert model.learning_starts == 1024 * 25  # openai/maddpg: batch x episode length
    assert (model.actor_logit_reg, model.max_grad_norm, model.gumbel_temperature) == (1e-3, 0.5, 1.0)
    assert model.policy.net_arch == [64, 64]
    assert MADDPG("MlpPolicy", "speaker_listener").buffer_size == 1_000_000


@pytest.mark.parametrize("task", ["speaker_listener", "reference", "spread", "simple_adversary_v3"])
def test_run(task):
    model = small_model(task, use_agent_models=True, other_obs_sigma=0.2, other_act_tau=2.0)
    model.learn(400)
    assert model._n_updates == 4  # boundaries 100, 200, 300, 400
    obs = model.env.reset()
    actions, state = model.predict(obs, deterministic=True)
    assert state is None
    assert actions.shape == (1, model.agent_spec.joint_action_dim)
    for sl, split in zip(model.agent_spec.action_slices(), model.agent_spec.action_splits):
        parts = np.split(actions[0, sl], np.cumsum(split)[:-1])
        for part in parts:
            assert part.sum() == pytest.approx(1.0, abs=1e-5)


def test_general_sum_critics_learn_from_their_own_reward():
    model = small_model("simple_adversary_v3")
    model.learn(300)
    rewards = model.replay_buffer.rewards[: model.replay_buffer.size()]
    # the adversary's reward is not the good agents' reward: per-agent rewards are stored, not the mean
    assert not np.allclose(rewards[:, 0], rewards[:, 1])


# -- math --------------------------------------------------------------------------------------------------
def test_softmax_split_by_hand():
    logits = th.tensor([[0.0, math.log(3.0), 1.0, 1.0, 1.0]])
    out = softmax_split(logits, (2, 3))
    np.testing.assert_allclose(out.numpy(), [[0.25, 0.75, 1 / 3, 1 / 3, 1 / 3]], rtol=1e-6)


def test_gumbel_softmax_samples_follow_the_softmax():
    th.manual_seed(0)
    logits = th.tensor([[0.0, 1.0, 2.0, 0.0, 0.0]]).repeat(20000, 1)
    sample = gumbel_softmax_split(logits, (3, 2), temperature=1.0)
    np.testing.assert_allclose(sample[:, :3].sum(-1).numpy(), 1.0, rtol=1e-5)
    np.testing.assert_allclose(sample[:, 3:].sum(-1).numpy(), 1.0, rtol=1e-5)
    # The argmax of a Gumbel-Softmax sample is distributed as the categorical softmax(logits).
    freq = th.bincount(sample[:, :3].argmax(-1), minlength=3).float() / 20000
    np.testing.assert_allclose(freq.numpy(), th.softmax(logits[0, :3], -1).numpy(), atol=0.015)


def test_relaxed_log_prob_equals_torch_distribution():
    th.manual_seed(1)
    logits = th.randn(6, 4)
    dist = th.distributions.RelaxedOneHotCategorical(th.tensor(0.7), logits=logits)
    value = dist.sample()
    np.testing.assert_allclose(relaxed_log_prob(logits, value, 0.7).numpy(), dist.log_prob(value).numpy(), rtol=1e-4)
    # summed over sub-spaces
    logits2 = th.randn(6, 3)
    dist2 = th.distributions.RelaxedOneHotCategorical(th.tensor(1.0), logits=logits2)
    value2 = dist2.sample()
    dist1 = th.distributions.RelaxedOneHotCategorical(th.tensor(1.0), logits=logits)
    value1 = dist1.sample()
    total = relaxed_log_prob_split(th.cat([logits, logits2], -1), th.cat([value1, value2], -1), (4, 3))
    np.testing.assert_allclose(total.numpy(), (dist1.log_prob(value1) + dist2.log_prob(value2)).numpy(), rtol=1e-4)


def _hand_batch(model: MADDPG, batch: int = 4):
    """Fill the buffer with a few transitions and return one sample of all of them (in order)."""
    buf = model.replay_buffer
    spec = model.agent_spec
    rng = np.random.default_rng(0)
    for k in range(batch):
        obs = {n: rng.normal(size=(1, d)).astype(np.float32) for n, d in zip(spec.names, spec.obs_dims)}
        nxt = {n: rng.normal(size=(1, d)).astype(np.float32) for n, d in zip(spec.names, spec.obs_dims)}
        action = np.concatenate(
            [rng.dirichlet(np.ones(s), size=1) for split in spec.action_splits for s in split], axis=1
        ).astype(np.float32)
        info = {"agent_rewards": np.array([k + 0.5, -k]), "TimeLimit.truncated": k == 2}
        buf.add(obs, nxt, action, np.array([0.0]), np.array([k >= 2]), [info])
    rows, steps = buf._recent[:batch].T  # the transitions in the order they were stored
    return buf.transitions(rows, steps)


def test_critic_target_on_a_hand_made_batch():
    model = small_model()
    batch = _hand_batch(model)
    policy = model.policy
    # terminated only on success: row 2 is a time-limit truncation, row 3 a real terminal step
    np.testing.assert_array_equal(batch.terminated[:, 0].numpy(), [0, 0, 0, 1])
    targets = model.critic_targets(batch)
    for i in range(2):
        nxt = batch.next_obs[i]
        a_speaker = th.softmax(policy.actors_target[0](nxt[:, :3]), -1)
        a_listener = th.softmax(policy.actors_target[1](nxt[:, 3:]), -1)
        q_next = policy.critics_target[i](th.cat([nxt, a_speaker, a_listener], -1))
        reward = batch.rewards[:, i : i + 1]
        expected = reward + 0.95 * q_next * th.tensor([[1.0], [1.0], [1.0], [0.0]])
        np.testing.assert_allclose(targets[i].numpy(), expected.detach().numpy(), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(targets[0, 3, 0].item(), 3.5, rtol=1e-6)  # r_0 = k + 0.5, no bootstrap
    np.testing.assert_allclose(targets[1, 3, 0].item(), -3.0, rtol=1e-6)


def test_critic_target_uses_agent_models_for_the_others():
    model = small_model(use_agent_models=True)
    batch = _hand_batch(model)
    policy = model.policy
    targets = model.critic_targets(batch)
    nxt = batch.next_obs[0]
    a_own = th.softmax(policy.actors_target[0](nxt[:, :3]), -1)
    a_model = th.softmax(policy.agent_model(0, 1)(nxt[:, 3:]), -1)  # eq 2.28: agent 0's model of agent 1
    q_next = policy.critics_target[0](th.cat([nxt, a_own, a_model], -1))
    expected = batch.rewards[:, :1] + 0.95 * (1 - batch.terminated) * q_next
    np.testing.assert_allclose(targets[0].numpy(), expected.detach().numpy(), rtol=1e-6, atol=1e-6)


def test_actor_loss_by_hand():
    model = small_model()
    batch = _hand_batch(model)
    policy = model.policy
    _, losses = model.actor_loss(batch)
    logits = policy.actors[1](batch.obs[1][:, 3:])
    actions = th.cat([batch.actions[1][:, :3], th.softmax(logits, -1)], -1)
    q = policy.critics[1](th.cat([batch.obs[1], actions], -1))
    expected = -q.mean() + 1e-3 * (logits**2).mean()
    assert losses[1].item() == pytest.approx(expected.item(), rel=1e-6)


def member_grads(member):
    """A stacked network member's slices of the stacked gradients (after a backward pass)."""
    for weight, bias in zip(member.stack.weights, member.stack.biases):
        yield weight.grad[member.g]
        yield bias.grad[member.g]


def test_gradient_clipping_per_agent():
    model = small_model(max_grad_norm=0.5)
    batch = _hand_batch(model)
    batch = batch._replace(rewards=batch.rewards * 1e4)  # huge TD errors
    total, _, _ = model.critic_loss(batch)
    model.policy.critic_optimizer.zero_grad()
    total.backward()
    norms_before = [th.norm(th.stack([g.norm() for g in member_grads(c)])).item() for c in model.policy.critics]
    assert min(norms_before) > 0.5
    model._clip(model.policy.critics)
    for critic in model.policy.critics:
        norm = th.norm(th.stack([g.norm() for g in member_grads(critic)])).item()
        assert norm == pytest.approx(0.5, rel=1e-4)


def test_agent_model_loss_by_hand():
    model = small_model(use_agent_models=True, model_entropy_coef=0.1)
    batch = _hand_batch(model)
    loss, logits = model._agent_model_loss(1, 0, batch.obs[1], batch.actions[1])
    expected_logits = model.policy.agent_model(1, 0)(batch.obs[1][:, :3])
    dist = th.distributions.RelaxedOneHotCategorical(th.tensor(1.0), logits=expected_logits)
    target = batch.actions[1][:, :3]
    entropy = th.distributions.Categorical(logits=expected_logits).entropy()
    expected = -dist.log_prob(target).mean() - 0.1 * entropy.mean()
    assert loss.item() == pytest.approx(expected.item(), rel=1e-4)
    np.testing.assert_allclose(
        categorical_entropy_split(expected_logits, (3,)).detach().numpy(), entropy.detach().numpy(), rtol=1e-5
    )


def test_all_agent_models_train_and_improve():
    model = small_model("spread", use_agent_models=True, model_gradient_steps=10, learning_starts=0)
    model.learn(200)
    before = {k: flat_params(m).clone() for k, m in agent_models(model.policy).items()}
    assert len(before) == 6  # 3 agents x 2 models each
    model._train_agent_models()
    first = model._agent_model_stats()  # of the last step, computed when the logs are written
    for _ in range(10):
        model._train_agent_models()
    last = model._agent_model_stats()
    for key, module in agent_models(model.policy).items():
        assert not th.equal(before[key], flat_params(module)), f"model {key} was not trained"
    for name in model.agent_spec.names:
        assert f"{name}/model_loss" in last and f"{name}/model_kl" in last
        assert 0.0 <= last[f"{name}/model_agent_{(int(name[-1]) + 1) % 3}/argmax_agreement"] <= 1.0
    assert np.mean([last[f"{n}/model_loss"] for n in model.agent_spec.names]) < np.mean(
        [first[f"{n}/model_loss"] for n in model.agent_spec.names]
    )


@pytest.mark.parametrize("algo, policy", [(MADDPG, "MlpPolicy"), (RecMADDPG, "MlpLstm")])
def test_the_semantics_object_is_chosen_once_and_survives_save_and_load(algo, policy, tmp_path):
    from sb3_marl.common.thesis_code_items import algorithm_items
    from sb3_marl.maddpg.semantics import ThesisSemantics
    from sb3_marl.rec_maddpg.semantics import RecThesisSemantics

    kind = ThesisSemantics if algo is MADDPG else RecThesisSemantics
    for compat, items in ((False, set()), (True, set(algorithm_items(algo is RecMADDPG)))):
        model = algo(policy, "spread", n_envs=1, thesis_code_compat=compat, seed=0)
        assert type(model.semantics) is kind and model.semantics.items == items
        assert model.get_env().thesis_code is compat  # the tasks follow the same object
        model.save(tmp_path / "m")
        loaded = algo.load(tmp_path / "m", env="spread")
        assert type(loaded.semantics) is kind and loaded.semantics.items == items
        assert loaded.get_env().thesis_code is compat
    with pytest.raises(ValueError, match="thesis_code_compat: unknown name 'yes'"):
        algo(policy, "spread", n_envs=1, thesis_code_compat="yes")


def test_thesis_code_compat_trains_only_the_first_model():
    model = small_model("spread", use_agent_models=True, thesis_code_compat=True, learning_starts=0)
    assert model._model_pairs() == [(0, 1), (1, 0), (2, 0)]
    model.learn(200)
    before = {k: flat_params(m).clone() for k, m in agent_models(model.policy).items()}
    model._train_agent_models()
    changed = {k for k, m in agent_models(model.policy).items() if not th.equal(before[k], flat_params(m))}
    assert changed == {"0_1", "1_0", "2_0"}


# -- observation model -------------------------------------------------------------------------------------
def _noisy_buffer(sigma=0.5, tau=None, redraw=False, n=2000, task="spread"):
    """n env copies store one step each: rows 0..n-1, step 0."""
    spec = MultiAgentEnv(make_parallel_env(task)).agent_spec
    simplices = WholeActionSimplex() if redraw else ActionSimplices()
    model = OtherAgentsObservationModel(spec, sigma, tau, simplices=simplices)
    draws = FreshNoiseDraws() if redraw else NoiseDraws()
    buf = MultiAgentReplayBuffer(2 * n, 25, spec, model, n_envs=n, seed=0, noise_draws=draws, recent_window=n)
    rng = np.random.default_rng(1)
    obs = {name: rng.normal(size=(n, d)).astype(np.float32) for name, d in zip(spec.names, spec.obs_dims)}
    nxt = {name: rng.normal(size=(n, d)).astype(np.float32) for name, d in zip(spec.names, spec.obs_dims)}
    actions = np.concatenate(
        [rng.dirichlet(np.ones(s), size=n) for split in spec.action_splits for s in split], axis=1
    ).astype(np.float32)
    infos = [{"agent_rewards": np.zeros(spec.n_agents)} for _ in range(n)]
    buf.add(obs, nxt, actions, np.zeros(n), np.zeros(n, dtype=bool), infos)
    return buf, model


def test_observation_noise_statistics_and_views():
    buf, model = _noisy_buffer(sigma=0.5)
    idx, step = np.arange(2000), np.zeros(2000, dtype=int)
    views = buf.transitions(idx, step)
    true_obs = th.as_tensor(buf.observations[idx, 0])
    for i in range(3):
        own = model.obs_slices[i]
        np.testing.assert_array_equal(views.obs[i][:, own].numpy(), true_obs[:, own].numpy())  # own data exact
        noise = (views.obs[i] - true_obs)[:, model.others_obs_idx[i]].numpy()
        assert abs(noise.mean()) < 0.01
        assert noise.std() == pytest.approx(0.5, rel=0.02)
        next_noise = (views.next_obs[i] - th.as_tensor(buf.observations[idx, 1]))[:, model.others_obs_idx[i]].numpy()
        assert next_noise.std() == pytest.approx(0.5, rel=0.02)  # next observations are noisy too
    # drawn once per stored step: sampling again gives the same view; viewers draw independently
    np.testing.assert_array_equal(buf.transitions(idx, step).obs.numpy(), views.obs.numpy())
    shared = model.obs_slices[2]  # agent 2's obs as seen by agents 0 and 1
    assert not np.allclose(views.obs[0][:, shared].numpy(), views.obs[1][:, shared].numpy())


@pytest.mark.parametrize(("task", "kwargs"), [("speaker_listener", {}), (mpe2_task("simple_spread"), {"N": 4})])
def test_observation_pickers_against_a_plain_loop(task, kwargs):
    # own_obs, all_views_obs and model_obs copy slices of the views; every view different (as under noise), the
    # agents' observation sizes different on speaker_listener (3 and 11), so that a wrong view, slice or padding shows
    model = MADDPG("MlpPolicy", make_vec_env(task, n_envs=1, **kwargs), use_agent_models=True, seed=0)
    policy, spec = model.policy, model.agent_spec
    n, obs_max = spec.n_agents, max(spec.obs_dims)
    views = th.randn(n, 5, spec.joint_obs_dim)
    slices = spec.obs_slices()

    def padded(x: th.Tensor) -> th.Tensor:
        out = th.zeros(*x.shape[:-1], obs_max)
        out[..., : x.shape[-1]] = x
        return out

    own = policy.own_obs(views)
    every = policy.all_views_obs(views)
    assert own.shape == (n, 5, obs_max) and every.shape == (n, n, 5, obs_max)
    for j in range(n):
        assert th.equal(own[j], padded(views[j][:, slices[j]]))
        for i in range(n):
            assert th.equal(every[j, i], padded(views[i][:, slices[j]]))  # agent j's observation in i's view
    pairs = policy.model_pairs
    assert len(pairs) == n * (n - 1)
    picked = policy.model_obs(views)
    for k, (i, j) in enumerate(pairs):
        assert th.equal(picked[k], padded(views[i][:, slices[j]]))


def test_thesis_code_compat_redraws_noise_and_keeps_next_obs_exact():
    buf, model = _noisy_buffer(sigma=0.5, tau=2.0, redraw=True)
    idx, step = np.arange(100), np.zeros(100, dtype=int)
    a, b = buf.transitions(idx, step), buf.transitions(idx, step)
    assert not np.allclose(a.obs.numpy(), b.obs.numpy())
    np.testing.assert_array_equal(a.next_obs[0].numpy(), buf.observations[idx, 1])
    assert buf.obs_noise is None and buf.observed_actions is None  # nothing but the exact data is stored
    # whole action vector of an agent resampled as one simplex (thesis code): sums to 1 over move + comm
    others = a.actions[0][:, model.others_act_idx[0]].numpy()
    np.testing.assert_allclose(others[:, :10].sum(-1), 1.0, rtol=1e-4)


def _mean_entropy(actions: np.ndarray, split) -> float:
    total, start = 0.0, 0
    for size in split:
        p = np.clip(actions[:, start : start + size], 1e-12, 1)
        total += float(-(p * np.log(p)).sum(-1).mean())
        start += size
    return total


def test_action_noise_stays_on_the_simplex_and_entropy_rises_with_tau():
    entropies = []
    for tau in (0.5, 2.0, 8.0):
        buf, model = _noisy_buffer(sigma=0.0, tau=tau)
        views = buf.transitions(np.arange(2000), np.zeros(2000, dtype=int))
        observed = views.actions[0][:, model.others_act_idx[0]].numpy()
        split = [5, 5, 5, 5]  # agents 1 and 2: move 5, comm 5
        start = 0
        for size in split:
            np.testing.assert_allclose(observed[:, start : start + size].sum(-1), 1.0, atol=2e-3)  # float16
            start += size
        np.testing.assert_array_equal(views.actions[0][:, :10].numpy(), buf.actions[:2000, 0, :10])  # own: exact
        entropies.append(_mean_entropy(observed, split))
    assert entropies[0] < entropies[1] < entropies[2]
    assert entropies[2] > 0.95 * 4 * math.log(5)  # tau = 8: nearly uniform


def test_buffer_memory_for_one_million_spread_transitions_with_both_noises():
    spec = MultiAgentEnv(make_parallel_env("spread")).agent_spec
    model = OtherAgentsObservationModel(spec, 0.5, 5.0)
    rows = 1_000_000 // 25
    buf = MultiAgentReplayBuffer(rows, 25, spec, model)  # np.zeros: pages are only touched when written
    assert buf.nbytes() < 2 * 1024**3
    exact = rows * (26 * 81 * 4 + 25 * (30 + 3 + 1) * 4 + 8) + 5000 * 2 * 8
    noise = rows * 3 * (26 * 54 + 25 * 20) * 2
    assert buf.nbytes() == exact + noise


def test_recent_sampling_window():
    buf, _ = _noisy_buffer(sigma=0.0, n=2000)
    rows, steps = buf.recent_coords(5000, window=100)
    assert rows.min() >= 1900 and rows.max() <= 1999 and (steps == 0).all()


def test_bootstrap_is_cut_only_on_termination():
    model = small_model(learning_starts=0)
    model.learn(100)
    buf = model.replay_buffer
    # 100 steps of speaker_listener from an untrained policy: the 25-step episodes end by truncation
    assert buf.terminated.sum() <= 1
    assert buf.size() == 100 and buf.n_stored_episodes() == 4


# -- frequencies -------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n_envs", [1, 3, 16])
def test_update_to_data_ratio_does_not_depend_on_n_envs(n_envs):
    env = make_vec_env("speaker_listener", n_envs=n_envs, seed=0)
    model = small_model(env, learning_starts=500, train_freq=100, gradient_steps=2)
    model.learn(3000)
    assert 3000 <= model.num_timesteps < 3000 + n_envs
    # boundaries 500, 600, ..., 3000 -> 26 rounds of 2 updates
    assert model._n_updates == 52


# -- SB3 conformity ----------------------------------------------------------------------------------------
def test_save_load_predict_and_continue(tmp_path):
    model = small_model("reference", use_agent_models=True, other_obs_sigma=0.3)
    model.learn(300)
    model.save(tmp_path / "model")
    model.save_replay_buffer(tmp_path / "buffer")
    obs = make_vec_env("reference", n_envs=4, seed=3).reset()
    expected, _ = model.predict(obs, deterministic=True)

    loaded = MADDPG.load(tmp_path / "model")  # no env: the agent spec travels with the model
    assert th.equal(flat_params(loaded.policy), flat_params(model.policy))
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], expected)
    single = {k: v[0] for k, v in obs.items()}
    # a single observation (batch of 1 vs 4 can differ in the last float bit of the matmuls)
    np.testing.assert_allclose(loaded.predict(single, deterministic=True)[0], expected[0], rtol=1e-6, atol=1e-7)
    for name in ("actor_optimizer", "critic_optimizer", "model_optimizer"):
        assert getattr(loaded.policy, name).state_dict()["state"], name

    loaded = MADDPG.load(tmp_path / "model", env="reference")
    loaded.load_replay_buffer(tmp_path / "buffer")
    np.testing.assert_array_equal(loaded.replay_buffer.observations, model.replay_buffer.observations)
    np.testing.assert_array_equal(loaded.replay_buffer.obs_noise[0], model.replay_buffer.obs_noise[0])
    loaded.learn(200, reset_num_timesteps=False)
    assert loaded.num_timesteps == 500 and loaded._n_updates == model._n_updates + 2
    with pytest.raises(ValueError, match="differ from the model"):
        loaded.set_env("spread")


def test_same_seed_gives_identical_runs():
    def run():
        model = small_model("spread", seed=3, use_agent_models=True, other_obs_sigma=0.2, other_act_tau=2.0)
        model.learn(400)
        return model

    a, b = run(), run()
    assert th.equal(flat_params(a.policy), flat_params(b.policy))
    np.testing.assert_array_equal(a.replay_buffer.actions, b.replay_buffer.actions)
    c = small_model("spread", seed=4)
    c.learn(400)
    assert not th.equal(flat_params(a.policy.actors), flat_params(c.policy.actors))


def test_callbacks_evaluate_policy_and_progress_bar(tmp_path):
    model = small_model()
    eval_env = make_vec_env("speaker_listener", n_envs=5, seed=1)
    eval_cb = EvalCallback(eval_env, n_eval_episodes=5, eval_freq=100, log_path=str(tmp_path), verbose=0)
    ckpt_cb = CheckpointCallback(save_freq=150, save_path=str(tmp_path / "ckpt"))
    model.learn(300, callback=[eval_cb, ckpt_cb], progress_bar=True)
    data = np.load(tmp_path / "evaluations.npz")
    assert data["timesteps"].tolist() == [100, 200, 300]
    assert data["successes"].shape == (3, 5)
    assert len(glob.glob(str(tmp_path / "ckpt" / "*.zip"))) == 2
    mean, std = evaluate_policy(model, eval_env, n_eval_episodes=5)
    assert np.isfinite(mean) and std >= 0


def test_tensorboard_tags(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    model = small_model(tensorboard_log=str(tmp_path), use_agent_models=True, verbose=0)
    model.learn(500, log_interval=1)
    (run_dir,) = glob.glob(str(tmp_path / "MADDPG_*"))
    tags = set(EventAccumulator(run_dir).Reload().Tags()["scalars"])
    expected = {"rollout/ep_rew_mean", "rollout/success_rate", "time/fps"}
    for name in ("speaker_0", "listener_0"):
        expected |= {f"rollout/{name}/ep_rew_mean"}
        expected |= {f"train/{name}/{k}" for k in ("critic_loss", "actor_loss", "q_mean", "model_loss", "model_kl")}
    expected |= {"train/speaker_0/model_listener_0/argmax_agreement"}
    assert expected <= tags, expected - tags


def test_local_critics_are_independent_ddpg():
    model = small_model(critic_inputs="local")
    assert model.policy.critics[0].in_features == 3 + 3
    assert model.policy.critics[1].in_features == 11 + 5
    model.learn(200)


# -- other PettingZoo action spaces ------------------------------------------------------------------------
class MixedSpacesEnv(FiveStepEnv):
    """Two agents: a bounded Box action and a Discrete one; the reward is -|box - 1| for both."""

    metadata = {"name": "mixed_v0"}
    possible_agents = ["pusher", "picker"]

    def __init__(self, obs_space=None):
        self._obs = obs_space or spaces.Box(-1, 1, (2,), np.float32)
        self._act = {"pusher": spaces.Box(-2.0, 2.0, (1,), np.float32), "picker": spaces.Discrete(3)}
        self.t = 0

    def observation_space(self, agent):
        return self._obs

    def action_space(self, agent):
        return self._act[agent]

    def reward(self, actions):
        assert self._act["pusher"].contains(actions["pusher"]), actions["pusher"]
        assert self._act["picker"].contains(actions["picker"]), actions["picker"]
        return -abs(float(actions["pusher"][0]) - 1.0)


def test_box_and_discrete_agents():
    env = DummyVecEnv([lambda: MultiAgentEnv(MixedSpacesEnv())])
    model = small_model(env, use_agent_models=True)
    assert model.agent_spec.action_kinds == ("box", "onehot")
    model.learn(300)
    actions, _ = model.predict(model.env.reset(), deterministic=False)
    assert -2.0 <= actions[0, 0] <= 2.0
    np.testing.assert_allclose(actions[0, 1:].sum(), 1.0, rtol=1e-5)


def test_unsupported_observation_space_is_a_clear_error():
    bad = MixedSpacesEnv(obs_space=spaces.Dict({"x": spaces.Box(-1, 1, (2,))}))
    with pytest.raises(ValueError, match="only Box observations are supported"):
        MADDPG("MlpPolicy", bad)


def test_relative_paths_are_not_left_behind(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    model = small_model()
    model.learn(100)
    assert os.listdir(tmp_path) == []


def test_agents_update_simultaneously_from_the_pre_update_parameters():
    """Agent 0's update of a round reads only its own networks, the others' target networks and the stored
    data: changing agent 1's current actor before the round leaves agent 0's new parameters unchanged."""
    model = small_model("reference", learning_starts=0).learn(200)
    other = small_model("reference", learning_starts=0).learn(200)  # (torch's RNG is global: one after the other)
    assert th.equal(flat_params(model.policy), flat_params(other.policy))  # the same seed: the same state
    batch = model._sample_batch(32)
    with th.no_grad():
        for p in other.policy.actors[1].parameters():
            p.add_(th.randn_like(p))
    th.manual_seed(0)
    model._critic_step(batch), model._actor_step(batch)
    th.manual_seed(0)
    other._critic_step(batch), other._actor_step(batch)
    for net in ("actors", "critics"):
        assert th.equal(flat_params(getattr(model.policy, net)[0]), flat_params(getattr(other.policy, net)[0]))
    assert not th.equal(flat_params(model.policy.actors[1]), flat_params(other.policy.actors[1]))


# -- the default VecEnv of a task name (the zoo's) ------------------------------------------------------------
@pytest.mark.parametrize("algo", [MADDPG, RecMADDPG])
def test_a_task_name_gets_the_zoos_vec_env(algo):
    from sb3_marl.envs.batched import BatchedParticleVecEnv
    from sb3_marl.zoo.config import default_config_file, load_config_file

    name = "maddpg" if algo is MADDPG else "rec_maddpg"
    zoo = load_config_file(default_config_file(name))
    assert {entry["n_envs"] for entry in zoo.values()} == {algo.default_n_envs} == {32}
    policy = "MlpPolicy" if algo is MADDPG else "MlpLstm"
    model = algo(policy, "spread", seed=3, device="cpu")
    env = model.get_env()
    assert isinstance(env, BatchedParticleVecEnv) and env.num_envs == model.n_envs == 32
    # the same episodes as the zoo's make_vec_env(task, n_envs, seed)
    zoo_obs = make_vec_env("spread", n_envs=32, seed=3).reset()
    for key, value in env.reset().items():
        np.testing.assert_array_equal(value, zoo_obs[key])
    assert algo(policy, "spread", n_envs=8, device="cpu").n_envs == 8
    assert algo(policy, make_parallel_env("spread"), device="cpu").n_envs == 1  # an instance: one copy
    for bad in (0, -2, 2.5, True, "8"):
        with pytest.raises(ValueError, match=f"n_envs must be a positive integer or None .*got {bad!r}"):
            algo(policy, "spread", n_envs=bad)
    with pytest.raises(ValueError, match="a ParallelEnv instance is one env copy"):
        algo(policy, make_parallel_env("spread"), n_envs=4)
    with pytest.raises(ValueError, match="n_envs=4 applies to a task name; the env given has 2 copies"):
        algo(policy, make_vec_env("spread", n_envs=2), n_envs=4)


def test_the_default_vec_env_trains_evaluates_saves_and_reloads(tmp_path):
    model = MADDPG("MlpPolicy", "speaker_listener", learning_starts=640, batch_size=64, seed=0, device="cpu")
    eval_env = make_vec_env("speaker_listener", n_envs=4, seed=1)
    # SB3's eval_freq counts vector steps: 10 x 32 copies = every 320 env steps
    eval_cb = EvalCallback(eval_env, n_eval_episodes=4, eval_freq=10, log_path=str(tmp_path), verbose=0)
    model.learn(1280, callback=eval_cb)
    assert model.num_timesteps == 1280 and model._n_updates == 6  # rounds at 700, 800, ..., 1200 env steps
    assert np.load(tmp_path / "evaluations.npz")["timesteps"].tolist() == [320, 640, 960, 1280]
    mean, _ = evaluate_policy(model, model.get_env(), n_eval_episodes=8)
    assert np.isfinite(mean)
    model.save(tmp_path / "model")
    loaded = MADDPG.load(tmp_path / "model", env="speaker_listener")  # as many copies as it was saved with
    assert loaded.get_env().num_envs == 32
    assert MADDPG.load(tmp_path / "model", env=make_vec_env("speaker_listener", n_envs=3)).get_env().num_envs == 3
    loaded.set_env("speaker_listener")  # a task name: the model's own number of copies
    assert loaded.get_env().num_envs == 32
    loaded.learn(320, reset_num_timesteps=False)
    assert loaded.num_timesteps == 1600 and loaded._n_updates == 10


def test_predict_errors_name_the_expected_observations():
    model = small_model()
    expected = r"\{'speaker_0': \(\.\.\., 3\), 'listener_0': \(\.\.\., 11\)\}"
    with pytest.raises(ValueError, match=expected + r", got a ndarray of shape \(14,\)"):
        model.predict(np.zeros(14, np.float32))
    with pytest.raises(ValueError, match=expected + r": missing \['listener_0'\]"):
        model.predict({"speaker_0": np.zeros(3, np.float32)})
    with pytest.raises(ValueError, match=r"unknown keys \['x'\]; 'listener_0' has shape \(4, 10\)"):
        model.predict({"speaker_0": np.zeros((4, 3)), "listener_0": np.zeros((4, 10)), "x": 1})
    actions, _ = model.predict({"speaker_0": np.zeros((4, 3)), "listener_0": np.zeros((4, 11))})
    assert actions.shape == (4, 8)


def test_at_most_one_log_table_per_vector_step(capsys):
    # 8 copies end their episodes in the same vector step: SB3 would dump once per finished episode
    model = MADDPG("MlpPolicy", "speaker_listener", n_envs=8, learning_starts=100, batch_size=32, seed=0, verbose=1)
    model.learn(400, log_interval=1)
    tables = [line for line in capsys.readouterr().out.splitlines() if line.startswith("|    total_timesteps")]
    steps = [int(line.split("|")[2]) for line in tables]
    # the time limit ends all 8 episodes at 200 and 400 env steps (early successes add their own vector steps)
    assert {200, 400} <= set(steps) and len(steps) == len(set(steps))


# -- the compiled agent-model step (issue 20) ---------------------------------------------------------------
@pytest.mark.parametrize("fused", [True, False])
def test_the_written_out_adam_step_equals_torch_adam(fused):
    """``adam_step_`` (the compiled agent-model round's optimizer step) against ``torch.optim.Adam`` itself over
    several steps of changing gradients, from the state Adam creates (``_adam_state``) and from a later one."""
    from sb3_marl.maddpg.agent_model_steps import adam_step_

    gen = th.Generator().manual_seed(0)
    params = [th.randn(3, 4, generator=gen), th.randn(5, generator=gen)]
    theirs = [p.clone().requires_grad_(True) for p in params]
    optimizer = th.optim.Adam(theirs, lr=3e-3, betas=(0.8, 0.99), eps=1e-6, fused=fused)
    states = [(th.zeros_like(p), th.zeros_like(p), th.zeros(())) for p in params]
    for _ in range(6):
        grads = [th.randn(p.shape, generator=gen) * 10 ** th.randint(-3, 2, (), generator=gen) for p in params]
        for q, g in zip(theirs, grads):
            q.grad = g.clone()
        optimizer.step()
        adam_step_(params, grads, states, 3e-3, 0.8, 0.99, 1e-6)
    for p, q, (exp_avg, exp_avg_sq, step) in zip(params, theirs, states):
        state = optimizer.state[q]
        th.testing.assert_close(p, q.detach(), atol=1e-7, rtol=1e-6)
        th.testing.assert_close(exp_avg, state["exp_avg"], atol=1e-7, rtol=1e-6)
        th.testing.assert_close(exp_avg_sq, state["exp_avg_sq"], atol=1e-9, rtol=1e-6)
        assert step.item() == state["step"].item() == 6
        assert not th.allclose(p, q.detach() + 1e-3)  # the steps moved the weights further than the tolerance


def model_state(model: MADDPG) -> tuple:
    """What an agent-model round changes: the models' weights, their optimizer state, the replay buffer's draws."""
    policy = model.policy
    trained = (policy.agent_models.state_dict(), policy.model_optimizer.state_dict())
    return copy.deepcopy((trained, model.replay_buffer.rng.bit_generator.state))


def set_model_state(model: MADDPG, state: tuple) -> None:
    (weights, optimizer), rng = copy.deepcopy(state)  # load_state_dict keeps the tensors it is given: copies
    model.policy.agent_models.load_state_dict(weights)
    model.policy.model_optimizer.load_state_dict(optimizer)
    model.replay_buffer.rng.bit_generator.state = rng


@pytest.mark.parametrize("thesis_code_compat", [False, True])
def test_compiled_agent_model_rounds_equal_the_eager_rounds(thesis_code_compat):
    """The compiled round (graphs of MODEL_STEPS_PER_GRAPH steps with Adam written out; 7 steps: a graph of 5 and
    one of 2) against the eager loop of closed-form steps and ``optimizer.step()``, from the same trained weights,
    Adam state and draws under observation and action noise: the weights, Adam's state and the last step's batch,
    losses and logits, over two rounds."""
    from sb3_marl.maddpg.agent_model_steps import MODEL_STEPS_PER_GRAPH

    kwargs = dict(use_agent_models=True, learning_starts=0, model_gradient_steps=7, other_act_tau=2.0)
    model = small_model("spread", other_obs_sigma=0.5, thesis_code_compat=thesis_code_compat, **kwargs).learn(300)
    assert 7 % MODEL_STEPS_PER_GRAPH != 0  # a shorter last graph too
    start = model_state(model)
    results = {}
    for compiled in (False, True):
        set_model_state(model, start)
        model.compile_agent_models = compiled
        for _ in range(2):
            model._train_agent_models()
        assert model._compile_fallback is None
        results[compiled] = (model_state(model)[0], model._last_model_step)
    (weights, optimizer), last = results[False]
    (weights_c, optimizer_c), last_c = results[True]
    for key in weights:
        th.testing.assert_close(weights_c[key], weights[key], atol=1e-6, rtol=1e-5)
        assert not th.allclose(weights[key], start[0][0][key])  # the rounds trained every layer
    for k, state in optimizer["state"].items():
        for name in ("exp_avg", "exp_avg_sq", "step"):
            th.testing.assert_close(optimizer_c["state"][k][name], state[name], atol=1e-8, rtol=1e-4)
    assert th.equal(last_c[0].obs, last[0].obs) and th.equal(last_c[0].actions, last[0].actions)
    th.testing.assert_close(last_c[1], last[1], atol=1e-6, rtol=1e-5)
    th.testing.assert_close(last_c[2], last[2], atol=1e-5, rtol=1e-5)


@pytest.mark.slow
def test_a_compiled_run_trains_as_the_eager_run():
    # 7 steps a round: the graphs of the test above (compiled once per process)
    kwargs = dict(use_agent_models=True, learning_starts=0, model_gradient_steps=7, other_act_tau=2.0)
    eager = small_model("spread", **kwargs).learn(300)
    compiled = small_model("spread", compile_agent_models=True, **kwargs).learn(300)
    assert compiled._compile_fallback is None
    for p, q in zip(eager.policy.parameters(), compiled.policy.parameters()):
        th.testing.assert_close(q, p, atol=1e-5, rtol=1e-4)  # many rounds of float rounding apart, not more


def test_a_failed_compilation_is_announced_and_the_step_runs_eagerly(monkeypatch):
    import sb3_marl.maddpg.agent_model_steps as agent_models_module

    def no_compiler(*args, **kwargs):
        raise RuntimeError("InvalidCxxCompiler: No working C++ compiler found")

    monkeypatch.setattr(agent_models_module, "compiled_model_steps", lambda: no_compiler)
    kwargs = dict(use_agent_models=True, learning_starts=0, model_gradient_steps=2)
    with pytest.warns(UserWarning, match=r"torch.compile failed \(RuntimeError: InvalidCxxCompiler.*run eagerly"):
        fallback = small_model("spread", compile_agent_models=True, **kwargs).learn(200)
    assert fallback._compile_fallback.startswith("torch.compile failed")
    eager = small_model("spread", **kwargs).learn(200)
    assert th.equal(flat_params(fallback.policy), flat_params(eager.policy))  # exactly the eager step
    with pytest.warns(UserWarning, match="only the closed-form step"):
        small_model("spread", compile_agent_models=True, policy_kwargs={"activation_fn": th.nn.Tanh}, **kwargs)
    for option, match in (({"weight_decay": 0.1}, "weight_decay=0.1"), ({"amsgrad": True}, "amsgrad=True")):
        with pytest.warns(UserWarning, match=f"the agent-model optimizer's {match} \\(the compiled step"):
            small_model("spread", compile_agent_models=True, policy_kwargs={"optimizer_kwargs": option}, **kwargs)
    with pytest.raises(ValueError, match="compile_agent_models must be True or False"):
        small_model("spread", compile_agent_models="yes")


def test_a_graph_failing_mid_round_hands_the_rest_of_the_round_to_the_eager_steps(monkeypatch):
    """The first graph of a round runs, the second fails to compile: its steps and the later rounds run eagerly,
    continuing from the first graph's weights and Adam state (so the run stays within rounding of the eager run)."""
    import sb3_marl.maddpg.agent_model_steps as agent_models_module

    calls = []

    def second_call_fails(*args):
        calls.append(len(args[2]))
        if len(calls) == 2:
            raise RuntimeError("inductor: lowering failed")
        return agent_models_module.closed_form_model_steps(*args)

    monkeypatch.setattr(agent_models_module, "compiled_model_steps", lambda: second_call_fails)
    kwargs = dict(use_agent_models=True, learning_starts=0, model_gradient_steps=8)
    with pytest.warns(UserWarning, match="inductor: lowering failed"):
        mixed = small_model("spread", compile_agent_models=True, **kwargs).learn(300)
    assert calls == [5, 3]  # then no more graphs
    eager = small_model("spread", **kwargs).learn(300)
    th.testing.assert_close(flat_params(mixed.policy), flat_params(eager.policy), atol=1e-5, rtol=1e-4)
    assert (
        mixed.policy.model_optimizer.state_dict()["state"][0]["step"]
        == eager.policy.model_optimizer.state_dict()["state"][0]["step"]
    )


def test_a_round_of_agent_model_batches_drawn_at_once_equals_one_draw_per_step():
    """The agent models' batches of a round come from one gather (one host-to-device copy on a GPU): the same
    transitions, in the same order, as drawing one batch before each step."""
    import copy

    model = small_model("spread", use_agent_models=True, learning_starts=0, other_obs_sigma=0.4, other_act_tau=2.0)
    model.learn(300)
    buffer = model.replay_buffer
    twin = copy.deepcopy(buffer)
    at_once = buffer.sample_recent_batches(5, 16, 200)
    one_by_one = [twin.sample_recent(16, 200) for _ in range(5)]
    for a, b in zip(at_once, one_by_one):
        for name in ("obs", "actions", "next_obs", "rewards", "terminated"):
            assert th.equal(getattr(a, name), getattr(b, name)), name
            assert getattr(a, name).is_contiguous()
    assert not th.equal(at_once[0].obs, at_once[1].obs)  # five different batches
    assert buffer.rng.integers(1 << 30) == twin.rng.integers(1 << 30)  # and the same draws consumed


def test_predict_env_actions_gives_what_parallel_env_step_takes():
    """One call from a ParallelEnv's observation dict to its action dict: the Box agent's value and the Discrete
    agent's index of the joint action predict gives (deterministic: the index of the largest probability)."""
    parallel_env = MixedSpacesEnv()
    model = small_model(DummyVecEnv([lambda: MultiAgentEnv(MixedSpacesEnv())]), use_agent_models=False)
    model.learn(300)
    obs, _ = parallel_env.reset()
    for _ in range(5):
        actions, state = model.predict_env_actions(obs, parallel_env, deterministic=True)
        joint, _ = model.predict({name: np.asarray(o)[None] for name, o in obs.items()}, deterministic=True)
        assert state is None and set(actions) == {"pusher", "picker"}
        assert isinstance(actions["picker"], int) and actions["picker"] == int(np.argmax(joint[0, 1:]))
        np.testing.assert_allclose(actions["pusher"], np.clip(joint[0, :1], -2.0, 2.0))
        obs, *_ = parallel_env.step(actions)  # the env's own checks accept them
        if not parallel_env.agents:
            break
    sampled = {model.predict_env_actions(obs or parallel_env.reset()[0], parallel_env)[0]["picker"] for _ in range(40)}
    assert sampled <= {0, 1, 2} and len(sampled) > 1  # sampled actions vary


def test_predict_env_actions_carries_the_recurrent_state():
    from sb3_marl import RecMADDPG
    from sb3_marl.envs import make_parallel_env

    parallel_env = make_parallel_env("speaker_listener")
    model = RecMADDPG("MlpLstm", "speaker_listener", n_envs=2, policy_kwargs=dict(recurrent_actor=True))
    obs, _ = parallel_env.reset(seed=0)
    actions, state = model.predict_env_actions(obs, parallel_env, episode_start=np.array([True]), deterministic=True)
    assert state is not None and actions["listener_0"].shape == (5,) and actions["speaker_0"].shape == (3,)
    obs2, *_ = parallel_env.step(actions)
    again, state2 = model.predict_env_actions(obs2, parallel_env, state, np.array([False]), deterministic=True)
    fresh, _ = model.predict_env_actions(obs2, parallel_env, None, np.array([True]), deterministic=True)
    assert not np.allclose(again["listener_0"], fresh["listener_0"])  # the state it carried changes the action


def test_logged_episode_count_is_every_finished_episode():
    """32 copies finish their episodes together: the log counts all of them, not the log_interval-th at which SB3's
    loop over the finished envs dumps (4 of 32)."""
    from stable_baselines3.common.logger import KVWriter, Logger

    model = MADDPG("MlpPolicy", "speaker_listener", n_envs=32, learning_starts=10**6, seed=0)

    class Capture(KVWriter):
        rows: list = []

        def write(self, key_values, key_excluded, step=0):
            self.rows.append((key_values.get("time/episodes"), model._episode_num))

    capture = Capture()
    model.set_logger(Logger(folder=None, output_formats=[capture]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model.learn(800, log_interval=4)
    assert capture.rows and all(logged == counted for logged, counted in capture.rows)
    assert max(logged for logged, _ in capture.rows) >= 32
