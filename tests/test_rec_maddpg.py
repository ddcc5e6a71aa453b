"""Rec-MADDPG: episodic storage, the recurrent critic, the batched/branched losses against plain loops."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from references import lstm_cell_reference, recurrent_states

from sb3_marl import MADDPG, RecMADDPG
from sb3_marl.common.buffers import MultiAgentReplayBuffer
from sb3_marl.common.observation_model import OtherAgentsObservationModel
from sb3_marl.envs import MultiAgentEnv, make_parallel_env, make_vec_env
from sb3_marl.rec_maddpg import MlpLstmPolicy, RecurrentCritic
from sb3_marl.rec_maddpg.lstm import lstm_cell

SMALL = dict(batch_size=8, learning_starts=100, buffer_size=200, model_batch_size=16, model_gradient_steps=2)


def small_rec(env="speaker_listener", **kwargs) -> RecMADDPG:
    # a task name as one env copy (by default it gets the zoo's 32): these tests count env steps one by one
    one_copy = {"n_envs": 1} if isinstance(env, str) else {}
    return RecMADDPG("MlpLstm", env, **{**SMALL, **one_copy, "seed": 0, "device": "cpu", **kwargs})


def flat_params(module: th.nn.Module) -> th.Tensor:
    return th.cat([p.detach().flatten() for p in module.parameters()])


# -- construction ------------------------------------------------------------------------------------------
def test_aliases_defaults_and_architecture():
    assert RecMADDPG.policy_aliases == {"MlpLstmPolicy": MlpLstmPolicy, "MlpLstm": MlpLstmPolicy}
    model = RecMADDPG("MlpLstm", "spread")
    assert (model.batch_size, model.buffer_size, model.use_agent_models) == (256, 50_000, True)
    assert model.learning_starts == 256 * 25
    assert (model.gamma, model.tau, model.learning_rate, model.critic_learning_rate) == (0.95, 0.01, 1e-3, 1e-2)
    critic = model.policy.critics[0]
    assert isinstance(critic, RecurrentCritic)
    assert critic.encoder[0].in_features == 81 + 30 and critic.encoder[0].out_features == 64
    assert critic.lstm.hidden_size == 64 and critic.head.out_features == 1
    assert model.replay_buffer.n_episodes == 50_000 and model.replay_buffer.max_episode_steps == 25
    assert model.policy.actors[0].in_features == 27  # actors stay feedforward
    with pytest.raises(ValueError, match="unknown policy 'MlpPolicy'.*MlpLstm"):
        RecMADDPG("MlpPolicy", "spread")


def test_learn_on_every_input_kind():
    for env in ("reference", make_parallel_env("reference"), make_vec_env("reference", n_envs=3)):
        model = small_rec(env, other_obs_sigma=0.2, other_act_tau=3.0)
        model.learn(300)
        assert model._n_updates == 3
    obs = model.env.reset()
    actions, state = model.predict(obs, state=None, episode_start=np.ones(3, bool), deterministic=True)
    assert actions.shape == (3, 30) and state is None


# -- episodic storage --------------------------------------------------------------------------------------
def _storage(n_episodes=4, n_envs=2, sigma=0.0, tau=None, task="speaker_listener"):
    spec = MultiAgentEnv(make_parallel_env(task)).agent_spec
    model = OtherAgentsObservationModel(spec, sigma, tau)
    return MultiAgentReplayBuffer(n_episodes, 5, spec, model, n_envs=n_envs, seed=0, recent_window=50), spec


def _step(buf, spec, value, done, truncated=None, n_envs=2):
    obs = {n: np.full((n_envs, d), value, np.float32) for n, d in zip(spec.names, spec.obs_dims)}
    nxt = {n: np.full((n_envs, d), value + 1.0, np.float32) for n, d in zip(spec.names, spec.obs_dims)}
    actions = np.full((n_envs, spec.joint_action_dim), 1 / 4, np.float32)
    truncated = truncated or [False] * n_envs
    infos = [{"agent_rewards": np.full(2, value), "TimeLimit.truncated": tr} for tr in truncated]
    buf.add(obs, nxt, actions, np.full(n_envs, value), np.array(done), infos)


def test_fifo_eviction_and_padding_with_early_episodes_from_several_envs():
    buf, spec = _storage(n_episodes=4, n_envs=2)
    # env 0 ends after 2 steps (success), env 1 runs on; env 0 then ends again after 1 step
    _step(buf, spec, 1.0, [False, False])
    _step(buf, spec, 2.0, [True, False])
    _step(buf, spec, 3.0, [True, False])
    assert buf.lengths.tolist() == [2, 3, 1, 0]
    np.testing.assert_array_equal(buf.observations[0, :3, 0], [1.0, 2.0, 3.0])  # o_1, o_2, final o_3
    np.testing.assert_array_equal(buf.terminated[0, :2], [0, 1])
    batch = buf.episodes(np.array([0, 1, 2]))
    assert batch.obs.shape == (2, 3, 3, spec.joint_obs_dim)  # padded to the longest episode (3)
    np.testing.assert_array_equal(batch.mask[..., 0].numpy(), [[1, 1, 0], [1, 1, 1], [1, 0, 0]])
    assert batch.obs[0, 2, 1:].abs().sum() == 0 and batch.rewards[2, 1:].abs().sum() == 0  # zero padding
    np.testing.assert_array_equal(batch.next_obs[0, 1, :, 0].numpy(), [2.0, 3.0, 4.0])  # next obs: o_{t+1}
    # two more finished episodes of env 0 wrap around; the running episode of env 1 (row 1) is never evicted
    _step(buf, spec, 4.0, [True, False])
    _step(buf, spec, 5.0, [True, True], truncated=[False, True])
    assert buf.lengths[1] == 5 and buf.terminated[1].sum() == 0  # the time limit does not terminate
    # rows 2 and 3 (the oldest finished episodes) were evicted for the envs' next episodes; row 0 holds the
    # episode that ended at step 5; the oldest row, 1, was kept while its episode was running
    assert buf.lengths.tolist() == [1, 5, 0, 0]
    assert buf.n_stored_episodes() == 2
    # transitions are sampled uniformly over stored steps
    rows, steps = buf._transition_coords(4000)
    assert (steps < buf.lengths[rows]).all()
    assert np.bincount(rows, minlength=4)[1] / 4000 == pytest.approx(5 / 6, abs=0.03)


def test_noise_of_a_step_is_the_same_as_observation_and_as_next_observation():
    buf, spec = _storage(n_episodes=4, n_envs=2, sigma=0.5)
    for k in range(3):
        _step(buf, spec, float(k), [False, False])
    batch = buf.episodes(np.array([0]))
    np.testing.assert_array_equal(batch.next_obs[:, :, :-1].numpy(), batch.obs[:, :, 1:].numpy())
    own = slice(0, 3)
    np.testing.assert_array_equal(batch.obs[0, 0, :, own].numpy(), buf.observations[0, :3, own])  # own: exact
    assert not np.allclose(batch.obs[0, 0, :, 3:].numpy(), buf.observations[0, :3, 3:])  # others: noisy


def test_memory_of_50k_spread_episodes_with_noise():
    spec = MultiAgentEnv(make_parallel_env("spread")).agent_spec
    buf = MultiAgentReplayBuffer(50_000, 25, spec, OtherAgentsObservationModel(spec, 0.5, 5.0))
    assert buf.nbytes() < 2 * 1024**3


# -- the recurrent critic --------------------------------------------------------------------------------
def test_states_and_step_equal_the_torch_lstm():
    th.manual_seed(0)
    critic = RecurrentCritic(7, 16)
    with th.no_grad():
        critic.h0.normal_()
        critic.c0.normal_()
    x = th.randn(3, 6, 7)
    q, h_seq = critic.sequence(x)
    h_all, c_all = recurrent_states(critic, x)
    cell = th.nn.LSTMCell(16, 16)
    cell.weight_ih.data, cell.weight_hh.data = critic.lstm.weight_ih_l0.data, critic.lstm.weight_hh_l0.data
    cell.bias_ih.data, cell.bias_hh.data = critic.lstm.bias_ih_l0.data, critic.lstm.bias_hh_l0.data
    h, c = critic.h0.expand(3, 16), critic.c0.expand(3, 16)
    for t in range(6):
        q_t, h_step, c_step = critic.step(x[:, t], h, c)
        h, c = cell(critic.encoder(x[:, t]), (h, c))
        np.testing.assert_allclose(h_step.detach().numpy(), h.detach().numpy(), atol=1e-6)
        np.testing.assert_allclose(h_all[:, t + 1].numpy(), h.detach().numpy(), atol=1e-6)
        np.testing.assert_allclose(c_all[:, t + 1].numpy(), c.detach().numpy(), atol=1e-6)
        np.testing.assert_allclose(q[:, t].detach().numpy(), critic.head(h).detach().numpy(), atol=1e-6)


def test_learned_initial_state_receives_gradient():
    model = small_rec(learning_starts=0)
    model.learn(150)
    batch = model._sample_batch(8)
    total, _, _ = model.critic_loss(batch)
    model.policy.critic_optimizer.zero_grad()
    total.backward()
    for critic in model.policy.critics:
        assert critic.h0.grad is not None and critic.h0.grad.abs().sum() > 0
        assert critic.c0.grad.abs().sum() > 0
    before = model.policy.critics[0].h0.detach().clone()
    model.train(1, 8)
    assert not th.equal(before, model.policy.critics[0].h0.detach())


def _episode_batch(model, n_episodes=6):
    model.learn(200)
    return model.replay_buffer.episodes(np.flatnonzero(model.replay_buffer.lengths > 0)[:n_episodes])


def _loop_target_actions(model, i, next_obs_view):
    """Agent i's joint next action, one agent at a time (the unbatched reference of ``_target_actions``)."""
    policy, parts = model.policy, []
    for j in range(model.agent_spec.n_agents):
        net = policy.agent_model(i, j) if (model.use_agent_models and j != i) else policy.actors_target[j]
        parts.append(policy.to_action(j, net(next_obs_view[..., policy.obs_slices[j]])))
    return th.cat(parts, dim=-1)


def _loop_targets(model, batch, compat):
    """Eq 3.3 by a plain loop over episodes and steps with the critic's one-step function."""
    policy = model.policy
    n, (_, b_size, length, _) = model.agent_spec.n_agents, batch.obs.shape
    out = th.zeros(n, b_size, length, 1)
    with th.no_grad():
        for i in range(n):
            critic = policy.critics_target[i]
            for b in range(b_size):
                h, c = critic.h0[None], critic.c0[None]
                hc, cc = critic.h0[None], critic.c0[None]
                for t in range(length):
                    nxt = batch.next_obs[i, b, t][None]
                    a_next = _loop_target_actions(model, i, nxt)
                    x_next = critic_input(policy, i, nxt, a_next)
                    if compat:
                        q_next, hc, cc = critic.step(x_next, hc, cc)
                    else:
                        x = critic_input(policy, i, batch.obs[i, b, t][None], batch.actions[i, b, t][None])
                        _, h, c = critic.step(x, h, c)
                        q_next, _, _ = critic.step(x_next, h, c)
                    r = batch.rewards[b, t, i]
                    out[i, b, t, 0] = r + model.gamma * (1 - batch.terminated[b, t, 0]) * q_next[0, 0]
    return out


def critic_input(policy, i, joint_obs, joint_actions):
    """Q_i's input from agent i's view: all observations and actions, or only its own (``local``)."""
    if policy.critic_inputs == "local":
        return th.cat([joint_obs[..., policy.obs_slices[i]], joint_actions[..., policy.act_slices[i]]], dim=-1)
    return th.cat([joint_obs, joint_actions], dim=-1)


def _loop_actor_losses(model, batch, compat):
    policy = model.policy
    n, (_, b_size, length, _) = model.agent_spec.n_agents, batch.obs.shape
    losses = []
    for i in range(n):
        critic = policy.critics[i]
        q_sum, reg_sum, count = 0.0, 0.0, 0.0
        for b in range(b_size):
            h, c = critic.h0[None].detach(), critic.c0[None].detach()
            for t in range(length):
                if batch.mask[b, t, 0] == 0:
                    continue
                obs = batch.obs[i, b, t][None]
                logits = policy.actors[i](obs[:, policy.obs_slices[i]])
                actions = batch.actions[i, b, t][None].clone()
                actions[:, policy.act_slices[i]] = policy.to_action(i, logits)
                q, h_branch, c_branch = critic.step(critic_input(policy, i, obs, actions), h, c)
                if compat:
                    h, c = h_branch.detach(), c_branch.detach()
                else:
                    with th.no_grad():
                        _, h, c = critic.step(critic_input(policy, i, obs, batch.actions[i, b, t][None]), h, c)
                q_sum = q_sum + q[0, 0]
                reg_sum = reg_sum + (logits**2).mean()
                count += 1
        losses.append(-q_sum / count + model.actor_logit_reg * reg_sum / count)
    return losses


@pytest.mark.parametrize("compat", [False, True])
def test_batched_target_and_actor_loss_equal_a_step_by_step_loop(compat):
    model = small_rec("reference", thesis_code_compat=compat, other_obs_sigma=0.3, learning_starts=0)
    # early successes make the episodes of different lengths (padding is exercised by the mask)
    batch = _episode_batch(model)
    batched = model.critic_targets(batch)
    looped = _loop_targets(model, batch, compat)
    valid = batch.mask[None].expand_as(batched).bool()
    np.testing.assert_allclose(batched[valid].numpy(), looped[valid].numpy(), atol=1e-6, rtol=1e-6)
    _, batched_losses = model.actor_loss(batch)
    for got, want in zip(batched_losses, _loop_actor_losses(model, batch, compat)):
        assert got.item() == pytest.approx(want.item(), abs=1e-6, rel=1e-6)


def test_padded_values_change_no_loss_and_no_gradient():
    model = small_rec("speaker_listener", learning_starts=0)
    model.learn(200)
    rows = np.flatnonzero(model.replay_buffer.lengths > 0)[:6]
    model.replay_buffer.lengths[rows[0]] = 3  # make sure at least one episode is padded
    batch = model.replay_buffer.episodes(rows)
    pad = batch.mask == 0
    assert pad.any()

    def losses_and_grads(b):
        critic_total, _, _ = model.critic_loss(b)
        actor_total, _ = model.actor_loss(b)
        model.policy.zero_grad()
        (critic_total + actor_total).backward()
        return critic_total.item(), actor_total.item(), flat_grads(model.policy)

    def flat_grads(policy):
        return th.cat([p.grad.flatten() for p in policy.parameters() if p.grad is not None])

    ref = losses_and_grads(batch)
    noisy = batch._replace(
        obs=th.where(pad[None], th.randn_like(batch.obs) * 100, batch.obs),
        next_obs=th.where(pad[None], th.randn_like(batch.next_obs) * 100, batch.next_obs),
        actions=th.where(pad[None], th.rand_like(batch.actions), batch.actions),
        rewards=th.where(pad, th.randn_like(batch.rewards) * 100, batch.rewards),
    )
    other = losses_and_grads(noisy)
    assert other[0] == pytest.approx(ref[0], rel=1e-6)
    assert other[1] == pytest.approx(ref[1], rel=1e-6)
    np.testing.assert_allclose(other[2].numpy(), ref[2].numpy(), rtol=1e-5, atol=1e-7)


# -- SB3 conformity ----------------------------------------------------------------------------------------
def test_save_load_with_the_episodic_buffer(tmp_path):
    model = small_rec("spread", other_act_tau=2.0)
    model.learn(300)
    model.save(tmp_path / "rec")
    model.save_replay_buffer(tmp_path / "buffer")
    obs = make_vec_env("spread", n_envs=2, seed=1).reset()
    loaded = RecMADDPG.load(tmp_path / "rec")
    assert isinstance(loaded.policy, MlpLstmPolicy)
    assert th.equal(flat_params(loaded.policy), flat_params(model.policy))
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    loaded = RecMADDPG.load(tmp_path / "rec", env="spread")
    loaded.load_replay_buffer(tmp_path / "buffer")
    np.testing.assert_array_equal(loaded.replay_buffer.lengths, model.replay_buffer.lengths)
    np.testing.assert_array_equal(loaded.replay_buffer.observed_actions[1], model.replay_buffer.observed_actions[1])
    loaded.learn(100, reset_num_timesteps=False)
    assert loaded._n_updates == model._n_updates + 1
    # one storage serves both algorithms, but only for the same agents
    MADDPG("MlpPolicy", "reference", buffer_size=1000, n_envs=1).save_replay_buffer(tmp_path / "other")
    with pytest.raises(ValueError, match="stored for other agents"):
        loaded.load_replay_buffer(tmp_path / "other")


def test_same_seed_gives_identical_runs():
    def run(seed):
        model = small_rec("reference", seed=seed, other_obs_sigma=0.2)
        model.learn(300)
        return flat_params(model.policy)

    assert th.equal(run(5), run(5))
    assert not th.equal(run(5), run(6))


@pytest.mark.parametrize("compat", [False, True])
def test_update_order(compat, monkeypatch):
    model = small_rec(thesis_code_compat=compat, learning_starts=0)
    model.learn(100)
    calls = []
    monkeypatch.setattr(
        model,
        "_critic_step",
        lambda b: calls.append("critic") or {"critic_loss": th.zeros(2), "q_mean": th.zeros(2)},
    )
    monkeypatch.setattr(model, "_actor_step", lambda b: calls.append("actor") or {"actor_loss": th.zeros(2)})
    model.train(1, 4)
    assert calls == (["actor", "critic"] if compat else ["critic", "actor"])


def test_one_sigmoid_lstm_cell_equals_its_reference_and_torch():
    """The fast cell and its plain reference take nn.LSTM's own pre-activations; both equal torch's LSTMCell,
    values and gradients (gates large enough to saturate some sigmoids)."""
    th.manual_seed(0)
    cell = th.nn.LSTMCell(7, 16)
    x, h, c = 3 * th.randn(50, 7), th.randn(50, 16), th.randn(50, 16, requires_grad=True)
    gates = x @ cell.weight_ih.T + cell.bias_ih + h @ cell.weight_hh.T + cell.bias_hh
    want_h, want_c = cell(x, (h, c))
    outputs = {}
    for name, fn in (("fast", lstm_cell), ("reference", lstm_cell_reference)):
        got_h, got_c = fn(gates, c)
        th.testing.assert_close(got_h, want_h, atol=1e-6, rtol=1e-5)
        th.testing.assert_close(got_c, want_c, atol=1e-6, rtol=1e-5)
        outputs[name] = th.autograd.grad((got_h.sum() + got_c.square().sum()), c)[0]
    want_grad = th.autograd.grad(want_h.sum() + want_c.square().sum(), c)[0]
    for grad in outputs.values():
        th.testing.assert_close(grad, want_grad, atol=1e-5, rtol=1e-5)


def test_cudnn_lstm_precision_is_float32_inside_the_critics_pass_and_restored_after():
    from sb3_marl.rec_maddpg.lstm import _float32_cudnn_rnn

    rnn = th.backends.cudnn.rnn
    before = rnn.fp32_precision
    with _float32_cudnn_rnn(True):
        assert rnn.fp32_precision == "ieee"  # no TF32 for cuDNN's LSTM (the stacked bmm paths use none)
    assert rnn.fp32_precision == before
    with _float32_cudnn_rnn(False):  # on the CPU nothing is touched
        assert rnn.fp32_precision == before


def test_views_masks_and_padding_built_on_the_device_equal_a_numpy_reference():
    """Each agent's view of a batch (built from the joint arrays where the model is) against numpy by index arrays:
    the others' observation columns plus the viewer's stored noise, the others' actions replaced by the viewer's
    observed ones, own entries exact, padded steps zero; for episodes (agents of unequal sizes) and transitions."""
    model = RecMADDPG("MlpLstm", "speaker_listener", n_envs=3, other_obs_sigma=0.5, other_act_tau=2.0, seed=1)
    model.learn(140)
    buf, om, n = model.replay_buffer, model.observation_model, model.agent_spec.n_agents
    rows = np.flatnonzero(buf.lengths > 0)[:4]
    buf.lengths[rows[1]] = 6  # a short episode: padding
    batch = buf.episodes(rows)
    length = int(buf.lengths[rows].max())
    mask = np.arange(length)[None, :] < buf.lengths[rows][:, None]
    obs = np.repeat(buf.observations[rows, : length + 1][None], n, axis=0)
    actions = np.repeat(buf.actions[rows, :length][None], n, axis=0)
    for i in range(n):
        obs[i][..., om.others_obs_idx[i]] += buf.obs_noise[i][rows, : length + 1].astype(np.float32)
        actions[i][..., om.others_act_idx[i]] = buf.observed_actions[i][rows, :length].astype(np.float32)
    pad = ~mask[None, :, :, None]
    np.testing.assert_array_equal(batch.obs.numpy(), np.where(pad, 0, obs[:, :, :length]))
    np.testing.assert_array_equal(batch.next_obs.numpy(), np.where(pad, 0, obs[:, :, 1:]))
    np.testing.assert_array_equal(batch.actions.numpy(), np.where(pad, 0, actions))
    np.testing.assert_array_equal(batch.rewards.numpy(), np.where(pad[0], 0, buf.rewards[rows, :length]))
    np.testing.assert_array_equal(batch.mask.numpy()[..., 0], mask.astype(np.float32))
    steps = np.array([0, 3, 5, 1])
    one = buf.transitions(rows, steps)
    for i in range(n):
        want = buf.observations[rows, steps + 1].copy()
        want[:, om.others_obs_idx[i]] += buf.obs_noise[i][rows, steps + 1].astype(np.float32)
        np.testing.assert_array_equal(one.next_obs[i].numpy(), want)
        want = buf.actions[rows, steps].copy()
        want[:, om.others_act_idx[i]] = buf.observed_actions[i][rows, steps].astype(np.float32)
        np.testing.assert_array_equal(one.actions[i].numpy(), want)
    assert batch.obs.is_contiguous() and one.rewards.is_contiguous()
