"""The thesis's future work as options (issue 56): no observed actions, combined noise, recurrent agent models,
mixed and competitive tasks."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from sb3_marl import MADDPG, RecMADDPG


def small(algo: type, task: str = "reference", **kwargs):
    """A model after some updates (weights away from their initial values, targets apart from the online nets)."""
    rec = algo is RecMADDPG
    params = dict(
        n_envs=2,
        learning_starts=50,
        train_freq=10,
        tau=0.05,
        batch_size=8 if rec else 32,
        buffer_size=200 if rec else 5000,
        use_agent_models=False,
        seed=0,
        device="cpu",
        policy_kwargs=dict(net_arch=[16, 16], **({"lstm_hidden_size": 16} if rec else {})),
    )
    params.update(kwargs)
    if "policy_kwargs" in kwargs:
        params["policy_kwargs"] = {**dict(net_arch=[16, 16], lstm_hidden_size=16), **kwargs["policy_kwargs"]}
    model = algo("MlpLstm" if rec else "MlpPolicy", task, **params)
    model.learn(300)
    return model


def others_replaced(model, batch):
    """The batch with every agent's view of the OTHER agents' actions replaced by random simplex points."""
    policy, spec = model.policy, model.agent_spec
    actions = batch.actions.clone()
    g = th.Generator().manual_seed(9)
    for i in range(spec.n_agents):
        for j in range(spec.n_agents):
            if i != j:
                sl = policy.act_slices[j]
                actions[i][..., sl] = th.softmax(th.randn(actions[i][..., sl].shape, generator=g), -1)
    return batch._replace(actions=actions)


# -- no observed actions ------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "algo, extra",
    [(MADDPG, {}), (RecMADDPG, {}), (RecMADDPG, {"policy_kwargs": {"recurrent_actor": True}})],
    ids=["maddpg", "rec_maddpg", "rec_maddpg_lstm_actor"],
)
def test_no_observed_actions_leaves_the_others_actions_out_of_every_input(algo, extra):
    model = small(algo, critic_inputs="observations", other_obs_sigma=0.3, **extra)
    policy, spec = model.policy, model.agent_spec
    batch = model._sample_batch(model.batch_size)
    # each critic reads every agent's observation (its own noisy view) and its own action, nothing else
    inputs = policy.critic_inputs_all(batch.obs, batch.actions)
    for i in range(spec.n_agents):
        own = batch.actions[i][..., policy.act_slices[i]]
        want = th.cat([batch.obs[i], own], dim=-1)
        th.testing.assert_close(inputs[i][..., : want.shape[-1]], want, rtol=0, atol=0)
        assert inputs[i][..., want.shape[-1] :].abs().sum() == 0  # padding to the widest agent
        assert policy.critic_input_dim(i) == spec.joint_obs_dim + spec.action_dims[i]
    # changing what the others did changes no input, no target and no loss
    other = others_replaced(model, batch)
    assert not th.equal(other.actions, batch.actions)
    th.testing.assert_close(policy.critic_inputs_all(other.obs, other.actions), inputs, rtol=0, atol=0)
    th.testing.assert_close(model.critic_targets(other), model.critic_targets(batch), rtol=0, atol=0)
    for loss in (model.critic_loss, model.actor_loss):
        th.testing.assert_close(loss(other)[0], loss(batch)[0], rtol=0, atol=0)
    # whereas the joint critic of MADDPG reads them
    joint = small(algo, other_obs_sigma=0.3, **extra)
    jb = joint._sample_batch(joint.batch_size)
    assert not th.equal(joint.critic_loss(others_replaced(joint, jb))[0], joint.critic_loss(jb)[0])


def test_no_observed_actions_refuses_agent_models_and_action_noise_with_the_reason():
    with pytest.raises(ValueError, match="nothing for the agent models to learn from"):
        MADDPG("MlpPolicy", "reference", n_envs=1, critic_inputs="observations", use_agent_models=True)
    with pytest.raises(ValueError, match="other_act_tau=5.0 puts noise on the other agents' observed actions"):
        MADDPG("MlpPolicy", "reference", n_envs=1, critic_inputs="observations", other_act_tau=5.0)
    with pytest.raises(ValueError, match="critic_inputs must be one of \\('joint', 'observations', 'local'\\)"):
        MADDPG("MlpPolicy", "reference", n_envs=1, critic_inputs="none")


def test_no_observed_actions_saves_loads_and_runs_in_the_zoo(tmp_path, capsys):
    from sb3_marl.zoo.cli import main

    model = small(MADDPG, critic_inputs="observations")
    model.save(tmp_path / "m")
    loaded = MADDPG.load(tmp_path / "m", env="reference")
    batch = loaded._sample_batch(8) if loaded.replay_buffer.size() else None
    assert loaded.critic_inputs == "observations" and batch is None
    obs = loaded.get_env().reset()
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    argv = ["--task", "reference", "--algo", "rec_maddpg", "-n", "200", "--n-envs", "2", "--eval-freq", "100"]
    argv += ["--eval-episodes", "2", "-f", str(tmp_path / "logs"), "-v", "0"]
    capsys.readouterr()
    assert main([*argv, "-params", "critic_inputs:observations"]) == 2  # the YAML's agent models
    assert "nothing for the agent models to learn from" in capsys.readouterr().err
    assert main([*argv, "-params", "critic_inputs:observations", "use_agent_models:False"]) == 0


# -- mixed and competitive tasks ---------------------------------------------------------------------------------
def test_teams_of_mixed_tasks_and_one_team_in_the_cooperative_ones():
    from sb3_marl.envs import MultiAgentEnv, make_parallel_env
    from sb3_marl.envs.agents import AgentSpec

    spec = MultiAgentEnv(make_parallel_env("simple_adversary_v3")).agent_spec
    assert spec.teams == {"adversary": (0,), "agent": (1, 2)}
    assert MultiAgentEnv(make_parallel_env("speaker_listener")).agent_spec.teams == {"all": (0, 1)}
    assert AgentSpec.from_dict(spec.to_dict()).teams == spec.teams  # saved with the model
    old = {k: v for k, v in spec.to_dict().items() if k != "team_of"}
    assert AgentSpec.from_dict(old) == spec  # a spec saved before teams is the same agents


@pytest.mark.parametrize("algo", [MADDPG, RecMADDPG])
def test_each_agent_s_own_reward_reaches_its_own_critic_in_a_general_sum_task(algo):
    model = small(algo, "simple_tag_v4", other_obs_sigma=0.2, other_act_tau=5.0)
    batch = model._sample_batch(model.batch_size)
    rewards = batch.rewards  # (B, n) or (B, L, n): each agent its own
    assert not th.allclose(rewards[..., 0], rewards[..., 3])  # adversaries and the good agent are paid apart
    targets = model.critic_targets(batch)
    policy = model.policy
    with th.no_grad():
        inputs = policy.critic_inputs_all(batch.next_obs, model._target_actions(batch))
        if algo is RecMADDPG:
            stored = policy.critic_inputs_all(batch.obs, batch.actions)
            q_next = model.semantics.target_q_next(policy.critics_target, stored, inputs)
        else:
            q_next = policy.critics_target(inputs)
    own = targets - model.gamma * (1.0 - batch.terminated) * q_next  # what each critic's target takes as reward
    for i in range(model.agent_spec.n_agents):
        th.testing.assert_close(own[i][..., 0], rewards[..., i], rtol=1e-5, atol=1e-5)
    assert not th.allclose(own[0][..., 0], rewards.mean(-1))  # not the mean reward


@pytest.mark.parametrize("algo", ["maddpg", "rec_maddpg"])
def test_a_mixed_task_reports_each_teams_return_in_evaluations_tensorboard_and_the_report(tmp_path, algo):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from sb3_marl.zoo import report
    from sb3_marl.zoo import sweep as sweep_module

    argv = [
        "--tasks",
        "simple_adversary_v3",
        "--algos",
        algo,
        "--seeds",
        "0",
        "--other-act-tau",
        "5",
        "--other-obs-sigma",
        "0.4",  # both noises, a cell each
        "--skip-no-noise",
    ]
    argv += ["-f", str(tmp_path), "--workers", "1", "-n", "600", "--n-envs", "4", "--eval-freq", "300"]
    argv += ["--eval-episodes", "4", "-params", "learning_starts:200", "batch_size:16", "buffer_size:2000"]
    assert sweep_module.main(argv) == 0
    run_dir = tmp_path / algo / "simple_adversary_v3_act5_s0"
    with np.load(run_dir / "evaluations.npz") as data:
        assert data["agent_results"].shape == (2, 4, 3) and list(data["agent_teams"]) == ["adversary", "agent", "agent"]
        results, agent_results = data["results"], data["agent_results"]
    np.testing.assert_allclose(results, agent_results.mean(-1), rtol=1e-5)  # results: the mean over the agents
    import yaml

    tb = yaml.safe_load(open(run_dir / "run.yml"))["tensorboard_dir"]
    tags = EventAccumulator(str(tb)).Reload().Tags()["scalars"]
    for tag in ("eval/team_adversary/mean_reward", "eval/team_agent/mean_reward", "rollout/team_agent/ep_rew_mean"):
        assert tag in tags, tag
    assert (tmp_path / algo / "simple_adversary_v3_obs0.4_s0" / "evaluations.npz").exists()
    rows = [r for r in report.summarize(report.load_runs(str(tmp_path))) if r["noise_kind"] == "act"]
    assert rows[0]["final_return_team_adversary"] == pytest.approx(float(agent_results[-1][:, 0].mean()), rel=1e-5)
    assert rows[0]["final_return_team_agent"] == pytest.approx(float(agent_results[-1][:, 1:].mean()), rel=1e-5)
    assert report.main([str(tmp_path), "-o", str(tmp_path / "out")]) == 0
    text = (tmp_path / "out" / "report.md").read_text()
    assert "Each team's final return on simple_adversary_v3" in text and "| adversary | agent |" in text


# -- combined partial observability ------------------------------------------------------------------------------
def test_both_noises_at_once_through_the_sweep_grid_zoo_records_and_report(tmp_path):
    import argparse

    import yaml

    from sb3_marl.zoo import report
    from sb3_marl.zoo import sweep as sweep_module

    parser = sweep_module.build_parser()
    grid_file = tmp_path / "grid.yml"
    grid_file.write_text(
        "tasks: [speaker_listener]\nalgos: [maddpg]\nseeds: [0]\nother_obs_sigma: [0.3, 0.6]\nother_act_tau: [5]\n"
        "combine_noise: true\nskip_no_noise: true\n"
    )
    spec = sweep_module.grid_from_file(str(grid_file), parser)
    defaults = {k: parser.get_default(k) for k in sweep_module.GRID_KEYS}
    cells = sweep_module.cells_of(argparse.Namespace(**{**defaults, **spec}), parser)
    assert [c.name for c in cells] == ["speaker_listener_obs0.3+act5_s0", "speaker_listener_obs0.6+act5_s0"]
    assert cells[0].zoo_args()[-4:] == ["--other-obs-sigma", "0.3", "--other-act-tau", "5"]
    with pytest.raises(SystemExit):  # pairs need both axes
        sweep_module.cells_of(argparse.Namespace(**{**defaults, **spec, "other_act_tau": ""}), parser)
    argv = ["--grid", str(grid_file), "-f", str(tmp_path / "s"), "--workers", "1", "-n", "300", "--n-envs", "4"]
    argv += ["--eval-freq", "150", "--eval-episodes", "4", "-params", "learning_starts:100", "batch_size:16"]
    assert sweep_module.main(argv) == 0
    run = tmp_path / "s" / "maddpg" / "speaker_listener_obs0.6+act5_s0"
    recorded = yaml.safe_load((run / "run.yml").read_text())["hyperparams"]
    config = yaml.safe_load((run / "speaker_listener" / "config.yml").read_text())
    for record in (recorded, config):
        assert record["other_obs_sigma"] == 0.6 and record["other_act_tau"] == 5.0
    from sb3_marl import MADDPG

    model = MADDPG.load(run / "speaker_listener.zip")
    assert model.observation_model.sigma == 0.6 and model.observation_model.tau == 5.0  # both reach the model
    rows = report.summarize(report.load_runs(str(tmp_path / "s")))
    assert [(r["noise_kind"], r["noise_level"]) for r in rows] == [("obs+act5", 0.3), ("obs+act5", 0.6)]
    assert report.main([str(tmp_path / "s"), "-o", str(tmp_path / "out")]) == 0
    assert (tmp_path / "out" / "final_success_speaker_listener_obs+act5.png").exists()  # success vs sigma at tau 5
    assert "| obs+act5 | 0.6 | maddpg |" in (tmp_path / "out" / "report.md").read_text()


def test_both_noises_at_once_draw_both_in_every_view():
    model = small(MADDPG, "reference", other_obs_sigma=0.5, other_act_tau=5.0)
    batch = model._sample_batch(64)
    policy = model.policy
    sl_obs, sl_act = policy.obs_slices[1], policy.act_slices[1]
    # agent 0's view of agent 1: noisy observation and resampled action; agent 1's own: exact
    assert not th.allclose(batch.obs[0][:, sl_obs], batch.obs[1][:, sl_obs])
    assert not th.allclose(batch.actions[0][:, sl_act], batch.actions[1][:, sl_act])


# -- recurrent agent models --------------------------------------------------------------------------------------
def recurrent_models(**kwargs):
    policy_kwargs = {"recurrent_agent_models": True, **kwargs.pop("policy_kwargs", {})}
    return small(
        RecMADDPG,
        "reference",
        use_agent_models=True,
        model_batch_size=4,
        model_gradient_steps=2,
        other_act_tau=5.0,
        policy_kwargs=policy_kwargs,
        **kwargs,
    )


def plain_loop(net, x: th.Tensor) -> list[tuple[th.Tensor, th.Tensor, th.Tensor]]:
    """A recurrent net stepped along ``x`` ``(B, L, in)`` from its initial state, one ``nn.LSTMCell`` step at a
    time: the output and the state after each step (torch's own cell, not ours)."""
    cell = th.nn.LSTMCell(net.lstm.input_size, net.lstm.hidden_size)
    with th.no_grad():
        cell.weight_ih.copy_(net.lstm.weight_ih_l0), cell.weight_hh.copy_(net.lstm.weight_hh_l0)
        cell.bias_ih.copy_(net.lstm.bias_ih_l0), cell.bias_hh.copy_(net.lstm.bias_hh_l0)
    h, c = (s.expand(x.shape[0], -1) for s in (net.h0, net.c0))
    out = []
    for t in range(x.shape[1]):
        h, c = cell(net.encoder(x[:, t]), (h, c))
        out.append((net.head(h), h, c))
    return out


def test_recurrent_agent_models_read_the_history_step_by_step_and_feed_the_targets():
    from torch.distributions import Categorical, RelaxedOneHotCategorical

    model = recurrent_models()
    policy, spec = model.policy, model.agent_spec
    assert type(policy.agent_models).__name__ == "RecurrentActors"
    batch = model._sample_batch(4)
    model_obs, next_obs = policy.model_obs(batch.obs), policy.model_obs(batch.next_obs)
    with th.no_grad():
        along = policy.agent_models.sequence(model_obs)
        nxt = policy.model_next_logits(batch.obs, batch.next_obs)
    for k, (_, j) in enumerate(policy.model_pairs):
        net = policy.agent_models[k]
        x = model_obs[k, ..., : net.input_dim]
        with th.no_grad():
            steps = plain_loop(net, x)
            want_along = th.stack([o for o, _, _ in steps], dim=1)
            # the next step from the state after o_1..o_t, on o'_t
            _, h, c = zip(*steps)
            cell_out = [net.step(next_obs[k, :, t, : net.input_dim], h[t], c[t])[0] for t in range(x.shape[1])]
        th.testing.assert_close(along[k, ..., : spec.action_dims[j]], want_along, rtol=1e-4, atol=1e-5)
        th.testing.assert_close(nxt[k, ..., : spec.action_dims[j]], th.stack(cell_out, dim=1), rtol=1e-4, atol=1e-5)
    # the critic targets take them: agent i's view of a'_j is the softmax of i's recurrent model of j
    with th.no_grad():
        targets = model._target_actions(batch)
    for k, (i, j) in enumerate(policy.model_pairs):
        probs = th.cat(
            [
                th.softmax(part, -1)
                for part in th.split(nxt[k, ..., : spec.action_dims[j]], list(spec.action_splits[j]), -1)
            ],
            -1,
        )
        th.testing.assert_close(targets[i][..., policy.act_slices[j]], probs, rtol=1e-5, atol=1e-6)
    # eq 2.27 at every valid step, against torch's distributions
    losses, _ = model._recurrent_agent_model_losses(batch)
    valid = batch.mask[..., 0].bool()
    for k, (i, j) in enumerate(policy.model_pairs):
        z, a = along[k, ..., : spec.action_dims[j]][valid], batch.actions[i][..., policy.act_slices[j]][valid]
        log_p, entropy, start = 0.0, 0.0, 0
        for size in spec.action_splits[j]:
            part = slice(start, start + size)
            # float16 storage: the observed actions sum to 1 only to about 1e-3, off torch's simplex check
            dist = RelaxedOneHotCategorical(th.tensor(1.0), logits=z[:, part], validate_args=False)
            log_p = log_p + dist.log_prob(a[:, part].clamp_min(1e-8))
            entropy = entropy + Categorical(logits=z[:, part]).entropy()
            start += size
        want = -(log_p + model.model_entropy_coef * entropy).mean()
        assert losses[k].item() == pytest.approx(want.item(), rel=1e-4)


def test_recurrent_agent_models_train_save_load_and_are_refused_where_they_cannot_run(tmp_path):
    model = recurrent_models()
    before = [p.clone() for p in model.policy.agent_models.parameters()]
    model._train_agent_models()
    assert any(not th.equal(a, b) for a, b in zip(before, model.policy.agent_models.parameters()))
    model.save(tmp_path / "m")
    loaded = RecMADDPG.load(tmp_path / "m", env="reference")
    assert loaded.policy.recurrent_agent_models and type(loaded.policy.agent_models).__name__ == "RecurrentActors"
    for a, b in zip(model.policy.agent_models.parameters(), loaded.policy.agent_models.parameters()):
        assert th.equal(a, b)
    batch = model._sample_batch(4)
    with th.no_grad():
        th.testing.assert_close(
            loaded.policy.model_next_logits(batch.obs, batch.next_obs),
            model.policy.model_next_logits(batch.obs, batch.next_obs),
        )
    with pytest.raises(ValueError, match="the thesis code has no recurrent agent models"):
        RecMADDPG(
            "MlpLstm", "reference", n_envs=1, thesis_code_compat=True, policy_kwargs={"recurrent_agent_models": True}
        )
    with_models = recurrent_models(policy_kwargs={"recurrent_actor": True})  # with recurrent actors too
    assert with_models.policy.recurrent_actor and with_models._n_updates > 0
