"""The method's load-bearing properties (thesis §2.3-3.2), each against an independent computation.

Every check runs on trained networks (targets differ from the online nets) and under observation and action
noise (every agent's view differs), since fresh networks and exact views hide most of the ways an update can be
wrong: targets taken from the online nets, a critic fed another agent's view, a missing or reversed Polyak
update. The references are plain per-agent loops over :class:`~sb3_marl.common.stacked.StackedMember` (each
member's own matmuls), torch's own distributions and ``nn.LSTM`` stepped one step at a time.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch as th
from references import sample_model_batch
from torch.distributions import Categorical, RelaxedOneHotCategorical

from sb3_marl import MADDPG, RecMADDPG
from sb3_marl.common.buffers import MultiAgentReplayBuffer
from sb3_marl.common.observation_model import OtherAgentsObservationModel
from sb3_marl.envs import MultiAgentEnv, make_parallel_env

NOISE = dict(other_obs_sigma=0.3, other_act_tau=2.0)


def trained(algo: type, task: str, steps: int = 300, **kwargs):
    """A model after a few hundred updates (one per 2 env steps, Polyak tau 0.05), so that the targets differ
    from the online networks and every weight has moved."""
    small = dict(batch_size=8, buffer_size=200) if algo is RecMADDPG else dict(batch_size=32, buffer_size=5000)
    params = dict(
        n_envs=1,
        learning_starts=50,
        train_freq=2,
        tau=0.05,
        model_batch_size=16,
        model_gradient_steps=2,
        seed=0,
        device="cpu",
        policy_kwargs=dict(net_arch=[16, 16], **({"lstm_hidden_size": 16} if algo is RecMADDPG else {})),
    )
    model = algo("MlpLstm" if algo is RecMADDPG else "MlpPolicy", task, **{**small, **params, **kwargs})
    model.learn(steps)
    return model


def state(module: th.nn.Module) -> dict[str, th.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def grads(module: th.nn.Module) -> list[th.Tensor]:
    return [th.zeros_like(p) if p.grad is None else p.grad.clone() for p in module.parameters()]


def assert_close(got, want, atol=1e-5, rtol=1e-4):
    np.testing.assert_allclose(
        th.as_tensor(got).detach().numpy(), th.as_tensor(want).detach().numpy(), atol=atol, rtol=rtol
    )


# -- Polyak ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("algo", [MADDPG, RecMADDPG])
def test_polyak_update_of_every_target(algo):
    model = trained(algo, "speaker_listener", use_agent_models=True, **NOISE)
    policy = model.policy
    old = {name: state(getattr(policy, name)) for name in ("actors_target", "critics_target")}
    online = {"actors_target": policy.actors, "critics_target": policy.critics}
    for name in old:  # trained: the targets lag behind the online nets
        assert any(not th.allclose(old[name][k], v) for k, v in online[name].state_dict().items())
    model.train(1, model.batch_size)
    for name, net in online.items():
        new_target, new_online = getattr(policy, name).state_dict(), net.state_dict()
        for key, before in old[name].items():
            expected = (1 - model.tau) * before + model.tau * new_online[key]
            assert_close(new_target[key], expected, atol=1e-7, rtol=1e-6)
        assert any(not th.equal(old[name][k], v) for k, v in new_target.items()), f"{name} did not move"
    if algo is RecMADDPG:  # the learned initial states are targets like any weight
        for critic, target in zip(policy.critics, policy.critics_target):
            assert not th.equal(critic.h0, target.h0)
        key = "0.h0"
        assert_close(
            policy.critics_target.state_dict()[key],
            (1 - model.tau) * old["critics_target"][key] + model.tau * policy.critics.state_dict()[key],
            atol=1e-7,
            rtol=1e-6,
        )


# -- MADDPG: critic loss, actor loss (eq 2.24-2.26 / 2.28, 3.4-3.6) by plain loops over agents -------------
def loop_target_actions(model, i: int, next_obs_view: th.Tensor) -> th.Tensor:
    """Agent i's joint next action: its own target actor on its own o'_i; for every other agent j its model of j
    (with agent models) or j's target actor, on agent i's view of o'_j (softmax probabilities)."""
    policy, parts = model.policy, []
    for j in range(model.agent_spec.n_agents):
        net = policy.agent_model(i, j) if (model.use_agent_models and j != i) else policy.actors_target[j]
        logits = net(next_obs_view[..., policy.obs_slices[j]])
        parts.append(th.cat([th.softmax(p, -1) for p in th.split(logits, model.agent_spec.action_splits[j], -1)], -1))
    return th.cat(parts, dim=-1)


def loop_critic_losses(model, batch) -> list[th.Tensor]:
    """Eq 2.25: ``mean((Q_i(o^i, a^i) - y_i)^2)``, ``y_i = r_i + gamma (1 - d) Q'_i(o'^i, a'^i)`` (eq 2.26 / 2.28),
    every term in agent i's own view."""
    policy, losses = model.policy, []
    for i in range(model.agent_spec.n_agents):
        with th.no_grad():
            a_next = loop_target_actions(model, i, batch.next_obs[i])
            q_next = policy.critics_target[i](th.cat([batch.next_obs[i], a_next], -1))
            y = batch.rewards[:, i : i + 1] + model.gamma * (1 - batch.terminated) * q_next
        q = policy.critics[i](th.cat([batch.obs[i], batch.actions[i]], -1))
        losses.append(((q - y) ** 2).mean())
    return losses


def loop_actor_losses(model, batch) -> list[th.Tensor]:
    """Eq 2.24 as a loss: ``-Q_i(o^i, a^i_-i, mu_i(o_i)) + reg * mean(logits^2)``."""
    policy, spec, losses = model.policy, model.agent_spec, []
    for i in range(spec.n_agents):
        logits = policy.actors[i](batch.obs[i][:, policy.obs_slices[i]])
        own = th.cat([th.softmax(p, -1) for p in th.split(logits, spec.action_splits[i], -1)], -1)
        sl = policy.act_slices[i]
        actions = th.cat([batch.actions[i][:, : sl.start], own, batch.actions[i][:, sl.stop :]], -1)
        q = policy.critics[i](th.cat([batch.obs[i], actions], -1))
        losses.append(-q.mean() + model.actor_logit_reg * (logits**2).mean())
    return losses


@pytest.mark.parametrize("use_agent_models", [False, True])
def test_maddpg_critic_loss_and_gradient_by_hand(use_agent_models):
    model = trained(MADDPG, "spread", use_agent_models=use_agent_models, **NOISE)
    batch = model._sample_batch(64)
    views = batch.obs, batch.next_obs, batch.actions
    assert all(not th.equal(v[0], v[1]) and not th.equal(v[1], v[2]) for v in views)  # every view its own
    critics = model.policy.critics
    critics.zero_grad()
    total, losses, _ = model.critic_loss(batch)
    total.backward()
    got = grads(critics)
    critics.zero_grad()
    want = loop_critic_losses(model, batch)
    sum(want).backward()
    assert_close(losses, th.stack(want))
    for g, w in zip(got, grads(critics)):
        assert_close(g, w, atol=1e-6)


def test_maddpg_actor_loss_and_gradient_by_hand():
    model = trained(MADDPG, "spread", use_agent_models=True, **NOISE)
    batch = model._sample_batch(64)
    actors = model.policy.actors
    total, losses = model.actor_loss(batch)
    got = th.autograd.grad(total, list(actors.parameters()))
    want = loop_actor_losses(model, batch)
    assert_close(losses, th.stack(want))
    for g, w in zip(got, th.autograd.grad(sum(want), list(actors.parameters()))):
        assert_close(g, w, atol=1e-6)


# -- agent models (eq 2.27 / 3.7) --------------------------------------------------------------------------
def loop_model_losses(model, batch, temperature: float, subspace_mean: bool = False) -> list[th.Tensor]:
    """Agent i's model of agent j: ``-mean(log p_T(a_j^i | o_j^i)) - coef * H`` with torch's
    RelaxedOneHotCategorical and Categorical per action sub-space, inputs and targets from agent i's view;
    summed over sub-spaces (the thesis code: averaged)."""
    policy, spec, losses = model.policy, model.agent_spec, []
    for i, j in policy.model_pairs:
        logits = policy.agent_model(i, j)(batch.obs[i][:, policy.obs_slices[j]])
        target = batch.actions[i][:, policy.act_slices[j]]
        terms = []
        for lg, y in zip(th.split(logits, spec.action_splits[j], -1), th.split(target, spec.action_splits[j], -1)):
            log_p = RelaxedOneHotCategorical(th.tensor(temperature), logits=lg, validate_args=False).log_prob(y)
            terms.append(-log_p.mean() - model.model_entropy_coef * Categorical(logits=lg).entropy().mean())
        losses.append(sum(terms) / (len(terms) if subspace_mean else 1))
    return losses


@pytest.mark.parametrize("compat", [False, True])
@pytest.mark.parametrize("temperature", [1.0, 2.0])
def test_agent_model_losses_targets_and_gradients_under_noise(compat, temperature):
    model = trained(
        MADDPG, "reference", use_agent_models=True, thesis_code_compat=compat, gumbel_temperature=temperature, **NOISE
    )
    batch = sample_model_batch(model)
    policy = model.policy
    # under action noise agent i's observed a_j differs from a_j itself: the models must learn what i observes
    assert not th.allclose(batch.actions[0][:, policy.act_slices[1]], batch.actions[1][:, policy.act_slices[1]])
    assert batch.actions.min() > 1e-8  # torch's density has no clamp: keep to where both agree
    trained_pairs = th.tensor([1.0 if p in model._model_pairs() else 0.0 for p in policy.model_pairs])
    policy.agent_models.zero_grad()
    losses, _ = model._agent_model_grads(batch, trained_pairs)  # the production path (closed form)
    got = grads(policy.agent_models)
    density_temperature = 1.0 if compat else temperature  # the thesis code: always 1
    want = loop_model_losses(model, batch, density_temperature, subspace_mean=compat)
    assert_close(losses, th.stack(want), rtol=1e-4)
    policy.agent_models.zero_grad()
    sum(w * t for w, t in zip(want, trained_pairs)).backward()
    for g, w in zip(got, grads(policy.agent_models)):
        assert_close(g, w, atol=1e-6, rtol=1e-3)


# -- the observation model (§3.1) on the production path -------------------------------------------------
def test_action_noise_is_gumbel_max_of_the_log_probabilities():
    """GumbelSoftmax(log a, tau): its argmax is a Gumbel-max sample of a, so argmax frequencies equal a on every
    sub-space whatever tau (noise on the probabilities themselves would flatten them)."""
    spec = MultiAgentEnv(make_parallel_env("reference")).agent_spec
    n = 10_000
    observation_model = OtherAgentsObservationModel(spec, 0.0, 5.0)
    buf = MultiAgentReplayBuffer(2 * n, 25, spec, observation_model, n_envs=n, seed=0, recent_window=n)
    move = np.array([0.55, 0.25, 0.1, 0.07, 0.03])
    comm = np.r_[0.4, 0.3, np.full(8, 0.3 / 8)]
    action = np.tile(np.r_[move, comm, move, comm], (n, 1)).astype(np.float32)
    obs = {name: np.zeros((n, d), np.float32) for name, d in zip(spec.names, spec.obs_dims)}
    infos = [{"agent_rewards": np.zeros(2)} for _ in range(n)]
    buf.add(obs, obs, action, np.zeros(n), np.zeros(n, dtype=bool), infos)
    observed = buf.transitions(np.arange(n), np.zeros(n, dtype=int)).actions[1][:, :15].numpy()  # 1 sees 0
    for part, probs in ((observed[:, :5], move), (observed[:, 5:], comm)):
        np.testing.assert_allclose(part.sum(-1), 1.0, atol=2e-3)  # each sub-space its own simplex (float16)
        freq = np.bincount(part.argmax(-1), minlength=len(probs)) / n
        np.testing.assert_allclose(freq, probs, atol=5 * np.sqrt(0.25 / n))


@pytest.mark.parametrize("temperature", [0.5, 2.0])
def test_exploration_temperature_reaches_the_samples(temperature):
    """``y = softmax((l + g) / T)``: ``E[log y_a - log y_b] = (l_a - l_b) / T`` for Gumbel noise g."""
    model = trained(MADDPG, "speaker_listener", steps=100, gumbel_temperature=temperature)
    policy, n = model.policy, 40_000
    with th.no_grad():
        policy.actors.biases[-1][0, :3] = th.tensor([2.0, 0.0, -1.0])  # the speaker's logits clearly apart
    obs = {"speaker_0": np.tile([[1.0, 0.0, 0.0]], (n, 1)), "listener_0": np.zeros((n, 11))}
    logits = policy.actors[0](th.tensor([[1.0, 0.0, 0.0]])).detach()[0]
    expected = ((logits[0] - logits[1]) / temperature).item(), ((logits[1] - logits[2]) / temperature).item()
    th.manual_seed(0)
    samples = {
        "explore": th.as_tensor(policy.explore(obs)),
        "predict": th.as_tensor(model.predict({k: v.astype(np.float32) for k, v in obs.items()})[0]),
    }
    for path, actions in samples.items():
        log_y = th.log(actions[:, :3].double())
        tol = 6 * math.sqrt(math.pi**2 / 3) / temperature / math.sqrt(n)
        assert (log_y[:, 0] - log_y[:, 1]).mean().item() == pytest.approx(expected[0], abs=tol), path
        assert (log_y[:, 1] - log_y[:, 2]).mean().item() == pytest.approx(expected[1], abs=tol), path


# -- Rec-MADDPG (eq 3.3-3.6): the batched branches against a step-by-step loop, values and gradients -------
def lstm_step(critic, x: th.Tensor, h: th.Tensor, c: th.Tensor):
    """One step of a :class:`RecurrentCritic` through its own ``nn.LSTM`` (a length-1 sequence)."""
    out, (h_new, c_new) = critic.lstm(critic.encoder(x)[:, None], (h[None].contiguous(), c[None].contiguous()))
    return critic.head(out[:, 0]), h_new[0], c_new[0]


def rec_loop_losses(model, batch, compat: bool):
    """Per agent: the critic loss (eq 3.5) with y from eq 3.3 and the actor loss (eq 3.6), by episodes and steps.

    Default (the text): the target critic's state follows the real episode and one step is branched off it for
    (o_{t+1}, a'_{t+1}); the actor's step is branched off the critic's real-episode state h_{t-1}; means over valid
    steps. The thesis code: the target critic rerun from h0 over the next steps only; the critic rerun with
    a_i := mu_i(o_t) at every step, its states detached; the losses averaged over all steps of the padded batch
    (critic: padded steps included; actor: Q zeroed on padding, the logit regularizer over every step).
    """
    policy, spec = model.policy, model.agent_spec
    n, (_, b_size, length, _) = spec.n_agents, batch.obs.shape
    recurrent_actor = policy.recurrent_actor
    critic_losses, actor_losses = [], []

    def softmax(j, logits):
        return th.cat([th.softmax(p, -1) for p in th.split(logits, spec.action_splits[j], -1)], -1)

    for i in range(n):
        critic, target = policy.critics[i], policy.critics_target[i]
        sq_err, q_sum, reg_sum = [], [], []
        for b in range(b_size):
            h, c = critic.h0[None], critic.c0[None]  # the critic along the real episode (with gradient)
            ht, ct = target.h0[None], target.c0[None]  # the target along the real episode
            hn, cn = target.h0[None], target.c0[None]  # compat: the target along the next steps
            ha, ca = critic.h0[None].detach(), critic.c0[None].detach()  # compat: the actor-loss rerun
            # recurrent actors: actor i along its own observations (with gradient through the episode), and every
            # target actor j along agent i's view of o_j
            if recurrent_actor:
                actor = policy.actors[i]
                hm, cm = actor.h0[None], actor.c0[None]
                target_actor_states = [(net.h0[None], net.c0[None]) for net in policy.actors_target]
            for t in range(length):
                valid = batch.mask[b, t, 0].item()
                obs, act, nxt = batch.obs[i, b, t][None], batch.actions[i, b, t][None], batch.next_obs[i, b, t][None]
                x = th.cat([obs, act], -1)
                with th.no_grad():
                    if recurrent_actor:
                        parts = []
                        for j, net in enumerate(policy.actors_target):
                            o_j, next_o_j = obs[:, policy.obs_slices[j]], nxt[:, policy.obs_slices[j]]
                            _, hj, cj = lstm_step(net, o_j, *target_actor_states[j])
                            target_actor_states[j] = (hj, cj)
                            if model.use_agent_models and j != i:
                                parts.append(softmax(j, policy.agent_model(i, j)(next_o_j)))
                            else:
                                parts.append(softmax(j, lstm_step(net, next_o_j, hj, cj)[0]))
                        next_actions = th.cat(parts, -1)
                    else:
                        next_actions = loop_target_actions(model, i, nxt)
                    x_next = th.cat([nxt, next_actions], -1)
                    if compat:
                        q_next, hn, cn = lstm_step(target, x_next, hn, cn)
                    else:
                        _, ht, ct = lstm_step(target, x, ht, ct)
                        q_next, _, _ = lstm_step(target, x_next, ht, ct)
                    y = batch.rewards[b, t, i] + model.gamma * (1 - batch.terminated[b, t, 0]) * q_next
                h_prev = (h.detach(), c.detach())
                q, h, c = lstm_step(critic, x, h, c)
                if valid or compat:
                    sq_err.append(((q - y) ** 2)[0, 0])
                if recurrent_actor:
                    logits, hm, cm = lstm_step(actor, obs[:, policy.obs_slices[i]], hm, cm)
                else:
                    logits = policy.actors[i](obs[:, policy.obs_slices[i]])
                own = softmax(i, logits)
                sl = policy.act_slices[i]
                branch = th.cat([obs, act[:, : sl.start], own, act[:, sl.stop :]], -1)
                if compat:
                    q_a, ha, ca = lstm_step(critic, branch, ha, ca)
                    ha, ca = ha.detach(), ca.detach()
                else:
                    q_a, _, _ = lstm_step(critic, branch, *h_prev)
                if valid:
                    q_sum.append(q_a[0, 0])
                if valid or compat:
                    reg_sum.append((logits**2).mean())
        steps = b_size * length if compat else batch.mask.sum()
        critic_losses.append(sum(sq_err) / steps)
        actor_losses.append(-sum(q_sum) / steps + model.actor_logit_reg * sum(reg_sum) / steps)
    return critic_losses, actor_losses


@pytest.mark.parametrize(
    "compat,recurrent_actor,use_agent_models",
    [(False, False, True), (True, False, True), (False, True, True), (False, True, False)],
    ids=["text", "thesis_code", "recurrent_actor", "recurrent_actor_no_models"],
)
def test_rec_maddpg_losses_and_gradients_equal_a_step_by_step_loop(compat, recurrent_actor, use_agent_models):
    """Eq 3.3-3.6 batched against the loop of :func:`rec_loop_losses`; with recurrent actors also their
    backpropagation through the whole episode and the target actors run along it (every agent's view of o_j
    under noise, where the target actors replace the agent models)."""
    policy_kwargs = dict(net_arch=[16, 16], lstm_hidden_size=16, recurrent_actor=recurrent_actor)
    model = trained(
        RecMADDPG,
        "reference",
        steps=250,
        thesis_code_compat=compat,
        use_agent_models=use_agent_models,
        policy_kwargs=policy_kwargs,
        **NOISE,
    )
    buf = model.replay_buffer
    rows = np.flatnonzero(buf.lengths > 0)[:5]
    buf.lengths[rows[0]] = 3  # a short episode: the padding is exercised
    batch = model.replay_buffer.episodes(rows, buf.max_episode_steps if compat else None)
    assert batch.mask.sum() < batch.mask.numel()
    critics, actors = model.policy.critics, model.policy.actors
    critics.zero_grad()
    total, critic_losses, _ = model.critic_loss(batch)
    total.backward()
    critic_grads = grads(critics)
    total_actor, actor_losses = model.actor_loss(batch)
    actor_grads = th.autograd.grad(total_actor, list(actors.parameters()))
    critics.zero_grad()
    want_critic, want_actor = rec_loop_losses(model, batch, compat)
    assert_close(critic_losses, th.stack(want_critic))
    assert_close(actor_losses, th.stack(want_actor))
    sum(want_critic).backward()
    for g, w in zip(critic_grads, grads(critics)):  # h0 and c0 included
        assert_close(g, w, atol=1e-6, rtol=1e-3)
    for g, w in zip(actor_grads, th.autograd.grad(sum(want_actor), list(actors.parameters()))):
        assert_close(g, w, atol=1e-6, rtol=1e-3)


# -- the thesis code's transition sampling (thesis_code_compat) -------------------------------------------
def coded_buffer(lengths: list[int], n_envs: int = 1) -> tuple[MultiAgentReplayBuffer, dict]:
    """A speaker_listener buffer whose episodes have the given lengths; the speaker's first observation entry of
    step t of the k-th episode is ``100 k + t``."""
    spec = MultiAgentEnv(make_parallel_env("speaker_listener")).agent_spec
    buf = MultiAgentReplayBuffer(
        len(lengths) + 2 * n_envs, 25, spec, OtherAgentsObservationModel(spec), n_envs=n_envs, seed=3
    )
    for k, length in enumerate(lengths):
        for t in range(length):
            obs, nxt = (
                {"speaker_0": np.full((1, 3), 100 * k + s, np.float32), "listener_0": np.zeros((1, 11))}
                for s in (t, t + 1)
            )
            done = t == length - 1
            info = {"agent_rewards": np.zeros(2), "TimeLimit.truncated": done and length == 25}
            buf.add(obs, nxt, np.full((1, 8), 0.2, np.float32), np.zeros(1), np.array([done]), [info])
    return buf


def thesis_code_probabilities(lengths: list[int]) -> np.ndarray:
    """The thesis code's ``episode ~ randint(len(memory))``, ``step = randint(25) % length``, enumerated exactly:
    ``p[k, t]`` of step t of episode k."""
    p = np.zeros((len(lengths), 25))
    for k, length in enumerate(lengths):
        for r in range(25):
            p[k, r % length] += 1 / 25 / len(lengths)
    return p


def frequencies(samples, n_episodes: int) -> np.ndarray:
    code = samples.obs[0][:, 0].numpy().astype(int)
    counts = np.zeros((n_episodes, 25))
    np.add.at(counts, (code // 100, code % 100), 1)
    return counts / len(code)


def test_compat_samples_transitions_as_the_thesis_code():
    lengths = [25, 4, 10, 7]
    model = MADDPG("MlpPolicy", "speaker_listener", thesis_code_compat=True, n_envs=1, seed=0, device="cpu")
    model.replay_buffer = coded_buffer(lengths)
    n = 200_000
    freq = frequencies(model._sample_batch(n), len(lengths))
    want = thesis_code_probabilities(lengths)
    np.testing.assert_allclose(freq, want, atol=5 * np.sqrt(want.max() / n))
    # the text (default): every stored transition equally likely
    model.semantics = MADDPG.make_semantics(False)
    freq = frequencies(model._sample_batch(n), len(lengths))
    uniform = np.zeros((len(lengths), 25))
    for k, length in enumerate(lengths):
        uniform[k, :length] = 1 / sum(lengths)
    np.testing.assert_allclose(freq, uniform, atol=5 * np.sqrt(uniform.max() / n))
    assert np.abs(want - uniform).max() > 0.02  # the two rules differ


def test_compat_agent_models_sample_recent_episodes_as_the_thesis_code():
    lengths = [25, 4, 10, 7, 5, 25]
    model = MADDPG(
        "MlpPolicy",
        "speaker_listener",
        use_agent_models=True,
        model_window=3,
        thesis_code_compat=True,
        n_envs=1,
        seed=0,
    )
    model.replay_buffer = coded_buffer(lengths)
    model.model_batch_size = 100_000
    freq = frequencies(sample_model_batch(model), len(lengths))
    # the last 3 episode rows allocated: episodes 4 and 5, and the running one (empty, never drawn)
    expected = np.zeros((len(lengths), 25))
    expected[4:] = thesis_code_probabilities([5, 25])
    np.testing.assert_allclose(freq, expected, atol=5 * np.sqrt(expected.max() / model.model_batch_size))
