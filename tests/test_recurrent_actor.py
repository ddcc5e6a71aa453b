"""Rec-MADDPG with recurrent actors (``policy_kwargs=dict(recurrent_actor=True)``): acting on the history with
sb3-contrib's ``predict`` contract, the state carried and reset while collecting, evaluation, saving, the zoo.

The losses and gradients (backpropagation through whole episodes, target actors along them) are checked against a
step-by-step loop in ``tests/test_method.py::test_rec_maddpg_losses_and_gradients_equal_a_step_by_step_loop``.
References here step each actor's own ``nn.LSTM`` one step at a time.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
import yaml
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_marl import RecMADDPG
from sb3_marl.common.callbacks import evaluate_batch
from sb3_marl.envs import MultiAgentEnv, make_parallel_env, make_vec_env
from sb3_marl.rec_maddpg import RecurrentActors
from sb3_marl.zoo import cli, enjoy, sweep
from sb3_marl.zoo.config import algo_label, resolve_algo
from sb3_marl.zoo.qerror import collect_episodes

POLICY = dict(net_arch=[16, 16], lstm_hidden_size=16, recurrent_actor=True)


def trained(task: str = "speaker_listener", steps: int = 400, **kwargs) -> RecMADDPG:
    """A model after some hundred updates, so that its hidden states matter and the targets lag."""
    params = dict(
        n_envs=2,
        batch_size=8,
        buffer_size=200,
        learning_starts=100,
        train_freq=4,
        tau=0.05,
        model_gradient_steps=2,
        model_batch_size=16,
        seed=0,
        device="cpu",
        other_obs_sigma=0.3,
        policy_kwargs=POLICY,
    )
    model = RecMADDPG("MlpLstm", task, **{**params, **kwargs})
    model.learn(steps)
    return model


def lstm_step(net, x: th.Tensor, h: th.Tensor, c: th.Tensor):
    """One step of a recurrent net through its own ``nn.LSTM`` (a length-1 sequence)."""
    out, (h_new, c_new) = net.lstm(net.encoder(x)[:, None], (h[None].contiguous(), c[None].contiguous()))
    return net.head(out[:, 0]), h_new[0], c_new[0]


def own_obs_dict(model: RecMADDPG, obs_views: th.Tensor, t: int) -> dict[str, np.ndarray]:
    """Each agent's own (exact) observation at step t of a batch of episodes ``(n, B, L, joint_obs)``."""
    policy = model.policy
    return {name: obs_views[i, :, t, policy.obs_slices[i]].numpy() for i, name in enumerate(model.agent_spec.names)}


def test_policy_option_architecture_and_defaults():
    model = RecMADDPG("MlpLstm", "spread", n_envs=1, policy_kwargs=POLICY, device="cpu")
    actors = model.policy.actors
    assert isinstance(actors, RecurrentActors) and isinstance(model.policy.actors_target, RecurrentActors)
    assert [net.lstm.hidden_size for net in actors] == [16, 16, 16]
    assert [net.input_dim for net in actors] == list(model.agent_spec.obs_dims)
    assert [net.output_dim for net in actors] == list(model.agent_spec.action_dims)
    assert not RecMADDPG("MlpLstm", "spread", n_envs=1, device="cpu").policy.recurrent_actor  # the thesis: MLPs


def test_predict_step_by_step_equals_the_training_sequence_and_episode_start_resets():
    model = trained()
    policy = model.policy
    batch = model.replay_buffer.episodes(np.flatnonzero(model.replay_buffer.lengths == 25)[:4])
    with th.no_grad():
        want = policy.joint_actions(policy.actors.sequence(policy.own_obs(batch.obs)))  # (B, L, joint_action)
    state, length = None, batch.obs.shape[2]
    starts = np.ones(4, dtype=bool)
    for t in range(length):
        actions, state = model.predict(own_obs_dict(model, batch.obs, t), state, starts, deterministic=True)
        np.testing.assert_allclose(actions, want[:, t].numpy(), atol=1e-5)
        starts = np.zeros(4, dtype=bool)
        assert state[0].shape == (2, 4, 16) and state[1].shape == (2, 4, 16)
    # after a whole episode the state is far from the initial one; episode_start puts it back, env by env
    first = own_obs_dict(model, batch.obs, 0)
    fresh, _ = model.predict(first, None, deterministic=True)
    carried, _ = model.predict(first, state, np.zeros(4, dtype=bool), deterministic=True)
    reset, _ = model.predict(first, state, np.array([True, False, True, False]), deterministic=True)
    assert not np.allclose(carried, fresh, atol=1e-4)
    np.testing.assert_allclose(reset[[0, 2]], fresh[[0, 2]], atol=1e-6)
    np.testing.assert_allclose(reset[[1, 3]], carried[[1, 3]], atol=1e-6)


def test_one_observation_and_bad_states():
    model = trained(steps=150)
    obs = {
        name: np.zeros(dim, dtype=np.float32) for name, dim in zip(model.agent_spec.names, model.agent_spec.obs_dims)
    }
    action, state = model.predict(obs, deterministic=True)
    assert action.shape == (model.agent_spec.joint_action_dim,) and state[0].shape == (2, 1, 16)
    action2, _ = model.predict(obs, state, deterministic=True)
    assert not np.allclose(action, action2)  # the state changed the action
    with pytest.raises(ValueError, match=r"state must be \(h, c\), each of shape \(2, 1, 16\)"):
        model.predict(obs, (np.zeros((2, 3, 16)), np.zeros((2, 3, 16))))
    with pytest.raises(ValueError, match=r"state must be \(h, c\)"):
        model.predict(obs, np.zeros((2, 1, 16)))


def test_collection_carries_the_state_and_resets_it_at_episode_starts():
    """While collecting, the actors' state after step t of an episode is the state of running them from the
    learned initial state along that episode's observations o_1..o_t: carried from step to step, reset at every
    episode start (a stale state from the previous episode would differ)."""
    # 2 copies, 3 whole episodes of 25 steps each, then 7 steps into the 4th; no update (the collecting actors)
    model = trained(steps=2 * (3 * 25 + 7), learning_starts=10_000)
    buffer, policy = model.replay_buffer, model.policy
    assert model._n_updates == 0 and (buffer.lengths == 25).sum() == 6
    rows = buffer._env_rows  # each copy's running episode
    assert list(buffer.lengths[rows]) == [7, 7]
    running = buffer.episodes(rows)
    h, c = model._actor_state
    for k in range(len(rows)):
        for i, net in enumerate(policy.actors):
            hr, cr = net.h0[None], net.c0[None]
            with th.no_grad():
                for t in range(7):
                    _, hr, cr = lstm_step(net, running.obs[i, k, t, policy.obs_slices[i]][None], hr, cr)
            np.testing.assert_allclose(h[i, k], hr[0].numpy(), atol=1e-5)
            np.testing.assert_allclose(c[i, k], cr[0].numpy(), atol=1e-5)


def test_evaluation_carries_the_state_as_sb3s_evaluate_policy_does():
    model = trained()
    env = make_vec_env("speaker_listener", n_envs=4, seed=5)
    ours = evaluate_batch(model, env, seed=11)
    env.seed(11)
    returns, _ = evaluate_policy(model, env, n_eval_episodes=4, deterministic=True, return_episode_rewards=True)
    np.testing.assert_allclose(sorted(returns), sorted(ours["returns"]), rtol=1e-5)

    class Stateless:  # the same policy with its state dropped at every step
        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            return model.predict(obs, None, deterministic=deterministic)[0], None

    assert not np.allclose(evaluate_batch(Stateless(), env, seed=11)["returns"], ours["returns"])


def test_save_load_keeps_the_actors_and_the_collection_state(tmp_path):
    model = trained(steps=210)  # mid-episode: the collection state is not the initial one
    model.save(tmp_path / "m.zip")
    loaded = RecMADDPG.load(tmp_path / "m.zip", device="cpu")
    assert loaded.policy.recurrent_actor
    for a, b in zip(model._actor_state, loaded._actor_state):
        np.testing.assert_array_equal(a, b)
    obs = {name: np.ones((3, dim), np.float32) for name, dim in zip(model.agent_spec.names, model.agent_spec.obs_dims)}
    a1, s1 = model.predict(obs, deterministic=True)
    a2, s2 = loaded.predict(obs, deterministic=True)
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(s1[0], s2[0])


def test_agent_models_stay_feedforward_and_log_their_loss_only():
    model = trained(use_agent_models=True)
    assert not isinstance(model.policy.agent_models, RecurrentActors)
    stats = model._agent_model_stats()
    assert np.isfinite(stats["speaker_0/model_loss"]) and np.isfinite(stats["listener_0/model_loss"])
    assert not any(key.endswith(("kl", "argmax_agreement")) for key in stats)


def test_refuses_the_thesis_code_semantics_and_non_bool():
    with pytest.raises(ValueError, match="thesis code has no recurrent actors"):
        RecMADDPG("MlpLstm", "spread", n_envs=1, thesis_code_compat=True, policy_kwargs=dict(recurrent_actor=True))
    with pytest.raises(ValueError, match="recurrent_actor must be True or False, got 'yes'"):
        RecMADDPG("MlpLstm", "spread", n_envs=1, policy_kwargs=dict(recurrent_actor="yes"))


def test_zoo_variant_label_folder_and_sweep_cells(tmp_path, capsys):
    assert resolve_algo("rec_maddpg_lstm_actor") == ("rec_maddpg", {"policy_kwargs": {"recurrent_actor": True}})
    assert algo_label("rec_maddpg", {"policy_kwargs": {"recurrent_actor": True, "net_arch": [8]}}) == (
        "rec_maddpg_lstm_actor"
    )
    assert algo_label("rec_maddpg", {"policy_kwargs": {"recurrent_actor": False}}) == "rec_maddpg"
    logs = tmp_path / "logs"
    common = ["--task", "speaker_listener", "-n", "600", "--n-envs", "4", "--eval-freq", "300", "--eval-episodes"]
    common += ["2", "--seed", "1", "-v", "0", "-f", str(logs)]
    fast = ["-params", "learning_starts:200", "batch_size:4"]
    # the variant, and the same run spelled with policy_kwargs: both under the variant's name
    assert cli.main([*common, "--algo", "rec_maddpg_lstm_actor", *fast]) == 0
    assert cli.main([*common, "--algo", "rec_maddpg", *fast, "policy_kwargs:dict(recurrent_actor=True)"]) == 0
    runs = sorted(p.name for p in (logs / "rec_maddpg_lstm_actor").iterdir())
    assert runs == ["speaker_listener_1", "speaker_listener_2"]
    run = yaml.safe_load((logs / "rec_maddpg_lstm_actor" / "speaker_listener_1" / "run.yml").read_text())
    assert run["algo"] == "rec_maddpg" and run["label"] == "rec_maddpg_lstm_actor"
    assert run["hyperparams"]["policy_kwargs"]["recurrent_actor"] is True
    assert run["hyperparams"]["policy_kwargs"]["net_arch"] == [64, 64]  # the file's policy_kwargs kept
    assert (logs / "tensorboard" / "speaker_listener" / "RecMADDPG_lstm_actor_1").is_dir()
    assert "RecMADDPG (rec_maddpg_lstm_actor) on speaker_listener" in capsys.readouterr().out
    model = RecMADDPG.load(logs / "rec_maddpg_lstm_actor" / "speaker_listener_1" / "speaker_listener.zip")
    assert model.policy.recurrent_actor
    # enjoy finds the variant's runs and carries the state through its episodes: the return of a plain loop
    gif = tmp_path / "ep.gif"
    assert (
        enjoy.main(
            ["--algo", "rec_maddpg_lstm_actor", "--task", "speaker_listener", "-f", str(logs), "-n", "1"]
            + ["--exp-id", "1", "--gif", str(gif)]
        )
        == 0
    )
    printed = float(capsys.readouterr().out.split("episode 1: return ")[1].split()[0])
    env = MultiAgentEnv(make_parallel_env("speaker_listener"))
    obs, _ = env.reset(seed=0)
    total, done, state = 0.0, False, None
    while not done:
        action, state = model.predict(obs, state=state, deterministic=True)
        obs, reward, terminated, truncated, _ = env.step(action)
        total, done = total + reward, terminated or truncated
    assert printed == pytest.approx(total, abs=0.006) and gif.stat().st_size > 0
    # maddpg has no recurrent policy: one message, exit 2, nothing written
    assert cli.main([*common, "--algo", "maddpg", *fast, "policy_kwargs:dict(recurrent_actor=True)"]) == 2
    assert "recurrent_actor belong to rec_maddpg" in capsys.readouterr().err
    assert not (logs / "maddpg").exists()
    # sweeps take the variant as an algorithm of its own
    parser = sweep.build_parser()
    spec = parser.parse_args(["--tasks", "spread", "--algos", "rec_maddpg,rec_maddpg_lstm_actor", "--seeds", "0"])
    cells = sweep.cells_of(spec, parser)
    assert [c.algo for c in cells] == ["rec_maddpg", "rec_maddpg_lstm_actor"]
    assert cells[1].run_dir("L").endswith("L/rec_maddpg_lstm_actor/spread_none_s0")
    assert cells[1].zoo_args()[:4] == ["--task", "spread", "--algo", "rec_maddpg_lstm_actor"]


def test_qerror_episodes_are_played_with_the_state_carried():
    model = trained()
    episodes = collect_episodes(model, make_vec_env("speaker_listener", n_envs=3, seed=4))
    env = make_vec_env("speaker_listener", n_envs=3, seed=4)
    obs, state, start = env.reset(), None, np.ones(3, dtype=bool)
    for t in range(len(episodes[0]["actions"])):
        actions, state = model.predict(obs, state=state, episode_start=start, deterministic=True)
        np.testing.assert_array_equal(episodes[0]["actions"][t], actions[0])
        obs, _, start, _ = env.step(actions)
