"""Rec-MADDPG policies: recurrent critics with a learned initial state (thesis §3.2.2), feedforward actors (the
thesis) or recurrent ones (its future work, §5)."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import numpy as np
import torch as th
from stable_baselines3.common.type_aliases import PyTorchObs
from torch import nn

from sb3_marl.common.stacked import affine
from sb3_marl.maddpg.policies import MADDPGPolicy


def lstm_cell(gates: th.Tensor, c: th.Tensor, cell_input_doubled: bool = False) -> tuple[th.Tensor, th.Tensor]:
    """``nn.LSTM``'s cell from its pre-activations ``gates = W_ih x + b_ih + W_hh h + b_hh`` ``(..., 4H)`` (gate order
    i, f, g, o): ``c' = s(f) c + s(i) tanh(g)``, ``h' = s(o) tanh(c')``, computed with one sigmoid:
    ``tanh(x) = 2 sigmoid(2x) - 1`` (see docs/performance.md; ``tests/references.py`` has the plain twin, tested equal
    to it and to torch's ``LSTMCell``).

    :param cell_input_doubled: the ``g`` block of ``gates`` is already doubled (:func:`cell_input_doubling` applied
        to the weights once per pass, as the stacked passes do, instead of to the gates at every step)
    """
    if not cell_input_doubled:
        gates = gates * cell_input_doubling(gates.shape[-1] // 4, gates)
    i, f, g, o = th.sigmoid(gates).chunk(4, dim=-1)
    c_new = f * c + i * (2 * g - 1)
    return o * (2 * th.sigmoid(2 * c_new) - 1), c_new


def cell_input_doubling(hidden_dim: int, like: th.Tensor) -> th.Tensor:
    """``(4H,)`` factors that double the cell-input block ``g`` of LSTM pre-activations, as :func:`lstm_cell` takes
    them with ``cell_input_doubled=True``. Doubling is exact in floating point, so it may be applied to the weights
    instead (once per pass)."""
    scale = th.ones(4 * hidden_dim, dtype=like.dtype, device=like.device)
    scale[2 * hidden_dim : 3 * hidden_dim] = 2.0
    return scale


@contextmanager
def _float32_cudnn_rnn(on_cuda: bool) -> Iterator[None]:
    """cuDNN's LSTM in float32 (it takes TF32 on Ampere and newer by default), as the stacked paths (``bmm``, whose
    TF32 torch leaves off) compute: both sides of the batched-vs-``nn.LSTM`` equality in one precision."""
    if not on_cuda:
        yield
        return
    rnn = getattr(th.backends.cudnn, "rnn", None)  # torch >= 2.9: the precision of cuDNN's RNNs alone
    if rnn is not None and hasattr(rnn, "fp32_precision"):
        previous, rnn.fp32_precision = rnn.fp32_precision, "ieee"
        try:
            yield
        finally:
            rnn.fp32_precision = previous
    else:
        previous, th.backends.cudnn.allow_tf32 = th.backends.cudnn.allow_tf32, False
        try:
            yield
        finally:
            th.backends.cudnn.allow_tf32 = previous


class RecurrentNet(nn.Module):
    """Linear(H)-ReLU -> LSTM(H) -> Linear(out) with a learned initial state (h0, c0): the net of the recurrent
    critics (output ``Q``) and of the recurrent actors (output the action logits).

    :param input_dim: input size
    :param output_dim: output size
    :param hidden_dim: units of the input layer and of the LSTM (thesis: 64)
    """

    def __init__(self, input_dim: int, output_dim: int, hidden_dim: int = 64) -> None:
        super().__init__()
        self.input_dim, self.output_dim, self.hidden_dim = input_dim, output_dim, hidden_dim
        self.encoder = nn.Sequential(nn.Linear(input_dim, hidden_dim), nn.ReLU())
        self.lstm = nn.LSTM(hidden_dim, hidden_dim, batch_first=True)
        self.head = nn.Linear(hidden_dim, output_dim)
        # The thesis found zero initial states much worse than learned ones.
        self.h0 = nn.Parameter(th.zeros(hidden_dim))
        self.c0 = nn.Parameter(th.zeros(hidden_dim))

    def initial_state(self, batch_shape: tuple[int, ...]) -> tuple[th.Tensor, th.Tensor]:
        shape = (*batch_shape, self.hidden_dim)
        return self.h0.expand(shape), self.c0.expand(shape)

    def sequence(self, x: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Run over whole episodes ``x`` ``(B, L, in)`` from the learned initial state (``nn.LSTM``, with gradient).

        :return: the outputs ``(B, L, out)`` and the hidden outputs ``h_1..h_L`` ``(B, L, H)``
        """
        h0, c0 = self.initial_state((1, x.shape[0]))
        z = self.encoder(x)
        with _float32_cudnn_rnn(z.is_cuda):
            out, _ = self.lstm(z, (h0.contiguous(), c0.contiguous()))
        return self.head(out), out

    def step(self, x: th.Tensor, h: th.Tensor, c: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """One step from ``(h, c)`` for inputs ``x`` with any leading shape (e.g. every (b, t) at once).

        :return: the output ``(..., out)``, the new ``h`` and ``c``
        """
        z = self.encoder(x)
        gates = (
            z @ self.lstm.weight_ih_l0.T + self.lstm.bias_ih_l0 + h @ self.lstm.weight_hh_l0.T + self.lstm.bias_hh_l0
        )
        h_new, c_new = lstm_cell(gates, c)
        return self.head(h_new), h_new, c_new


class RecurrentCritic(RecurrentNet):
    """``Q_i(o_t, a_t, h_{t-1})`` (eq 3.1): Linear(64)-ReLU -> LSTM(64) -> Linear(1), learned initial (h0, c0).

    :param input_dim: size of the joint observation + joint action of the critic's view
    :param hidden_dim: units of the input layer and of the LSTM (thesis: 64)
    """

    def __init__(self, input_dim: int, hidden_dim: int = 64) -> None:
        super().__init__(input_dim, 1, hidden_dim)


class StackedRecurrent:
    """The weights of several :class:`RecurrentNet` stacked along a leading member axis (the agents), for the
    passes that need no fused ``nn.LSTM``: the states along the episodes (no gradient) and one-step branches
    (batched ``bmm`` over members). Built from the nets at call time, so it always holds their current parameters.
    Members with smaller inputs read the first ``input_dim`` entries of a zero-padded input; outputs are padded
    with zeros to the largest.

    :param nets: one net per member (same hidden size)
    """

    def __init__(self, nets: Sequence[RecurrentNet]) -> None:
        in_max, out_max = max(n.input_dim for n in nets), max(n.output_dim for n in nets)

        def stack(get) -> th.Tensor:
            return th.stack([get(n) for n in nets])

        def rows(w: th.Tensor, n: RecurrentNet) -> th.Tensor:  # (in, H) zero-padded to (in_max, H)
            return w if n.input_dim == in_max else nn.functional.pad(w, (0, 0, 0, in_max - n.input_dim))

        def cols(w: th.Tensor, n: RecurrentNet) -> th.Tensor:  # (..., out) zero-padded to (..., out_max)
            return w if n.output_dim == out_max else nn.functional.pad(w, (0, out_max - n.output_dim))

        self.enc_w = stack(lambda n: rows(n.encoder[0].weight.T, n))  # (A, in, H)
        self.enc_b = stack(lambda n: n.encoder[0].bias).unsqueeze(1)
        # the LSTM weights with the cell-input block doubled once here, instead of the gates at every step
        doubling = cell_input_doubling(nets[0].hidden_dim, self.enc_w)
        self.w_ih = stack(lambda n: n.lstm.weight_ih_l0.T) * doubling  # (A, H, 4H)
        self.w_hh = stack(lambda n: n.lstm.weight_hh_l0.T) * doubling
        self.b = (stack(lambda n: n.lstm.bias_ih_l0 + n.lstm.bias_hh_l0) * doubling).unsqueeze(1)
        self.head_w = stack(lambda n: cols(n.head.weight.T, n))  # (A, H, out)
        self.head_b = stack(lambda n: cols(n.head.bias, n))  # (A, out)
        self.h0 = stack(lambda n: n.h0)  # (A, H)
        self.c0 = stack(lambda n: n.c0)

    def _gates_input(self, x: th.Tensor) -> th.Tensor:
        """``W_ih relu(W_enc x)`` + both biases for ``x`` ``(A, N, in)`` -> ``(A, N, 4H)``."""
        z = th.relu(th.baddbmm(self.enc_b, x, self.enc_w))
        return th.baddbmm(self.b, z, self.w_ih)

    def states(self, x: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Every member's LSTM states along episodes ``x`` ``(A, ..., L, in)``: ``h``, ``c`` ``(A, ..., L + 1, H)``,
        index 0 the learned initial state (no gradient)."""
        a, lead, length = x.shape[0], x.shape[1:-2], x.shape[-2]
        x = x.reshape(a, -1, length, x.shape[-1])
        b = x.shape[1]
        with th.no_grad():
            x_proj = self._gates_input(x.reshape(a, b * length, -1)).reshape(a, b, length, -1)
            h = self.h0.unsqueeze(1).expand(a, b, -1)
            c = self.c0.unsqueeze(1).expand(a, b, -1)
            hs, cs = [h], [c]
            for t in range(length):
                h, c = lstm_cell(th.baddbmm(x_proj[:, :, t], h, self.w_hh), c, cell_input_doubled=True)
                hs.append(h)
                cs.append(c)
            shape = (a, *lead, length + 1, -1)
            return th.stack(hs, dim=2).reshape(shape), th.stack(cs, dim=2).reshape(shape)

    def advance(self, x: th.Tensor, h: th.Tensor, c: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """One step of every member from ``(h, c)`` for inputs ``x`` ``(A, ..., in)``: the outputs ``(A, ..., out)``
        and the new ``h``, ``c`` ``(A, ..., H)``."""
        a, lead = x.shape[0], x.shape[1:-1]
        # accumulated in place: baddbmm would first copy the (A, N, 4H) input projection into a new tensor
        gates = self._gates_input(x.reshape(a, -1, x.shape[-1])).baddbmm_(h.reshape(a, -1, h.shape[-1]), self.w_hh)
        h_new, c_new = lstm_cell(gates, c.reshape(a, -1, c.shape[-1]), cell_input_doubled=True)
        out = affine(h_new, self.head_w, self.head_b)
        return out.reshape(a, *lead, -1), h_new.reshape(a, *lead, -1), c_new.reshape(a, *lead, -1)

    def step(self, x: th.Tensor, h: th.Tensor, c: th.Tensor) -> th.Tensor:
        """The outputs of :meth:`advance` alone (e.g. ``Q`` ``(A, ..., 1)`` of branched critic steps)."""
        return self.advance(x, h, c)[0]

    def next_step_outputs(self, x: th.Tensor, next_x: th.Tensor) -> th.Tensor:
        """Along episodes ``x`` ``(A, ..., L, in)``, the outputs of one step with ``next_x[..., t, :]`` from the state
        after step t (inputs ``x[..., :t+1, :]``): what each member outputs at the next step (no gradient)."""
        h, c = self.states(x)
        with th.no_grad():
            return self.step(next_x, h[..., 1:, :], c[..., 1:, :])


class RecurrentCritics(nn.ModuleList):
    """Every agent's recurrent critic (:class:`RecurrentCritic`), with the passes the losses of Rec-MADDPG run along
    stored episodes; the semantics objects choose between them (``RecThesisSemantics``). Inputs are each critic's
    ``(n, B, L, in)``, outputs ``(n, B, L, 1)``."""

    def from_initial_state(self, inputs: th.Tensor) -> th.Tensor:
        """``Q_i`` along the episodes from each critic's learned initial state (one ``nn.LSTM`` pass each, with
        gradient): eq 3.4, and the thesis code's target (eq 3.3 rerun from h0 over the next steps)."""
        return th.stack([critic.sequence(x)[0] for critic, x in zip(self, inputs)])

    def branched_after(self, stored_inputs: th.Tensor, step_inputs: th.Tensor) -> th.Tensor:
        """For every step t, one step with ``step_inputs[..., t, :]`` from the state ``h_t`` after the stored steps
        ``1..t``, for all (b, t) and all critics at once: the thesis text's target (eq 3.3, ``Q'(o_{t+1}, a', h_t)``).
        The states carry no gradient."""
        stacked = StackedRecurrent(self)
        h, c = stacked.states(stored_inputs)
        return stacked.step(step_inputs, h[:, :, 1:], c[:, :, 1:])

    def branched_before(self, stored_inputs: th.Tensor, step_inputs: th.Tensor) -> th.Tensor:
        """For every step t, one step with ``step_inputs[..., t, :]`` from the state ``h_{t-1}`` before it along the
        stored episode: the thesis text's actor loss (eq 3.6), differentiable in ``step_inputs``."""
        stacked = StackedRecurrent(self)
        h, c = stacked.states(stored_inputs)
        return stacked.step(step_inputs, h[:, :, :-1], c[:, :, :-1])

    def rerun_detached(self, inputs: th.Tensor) -> th.Tensor:
        """Each critic rerun step by step along ``inputs`` from its initial state, its states detached between steps:
        the thesis code's actor loss (eq 3.6 with ``a_i := mu_i(o_s)`` at every step)."""
        q_all = []
        for critic, x in zip(self, inputs):
            h, c = critic.initial_state((x.shape[0],))
            steps = []
            for t in range(x.shape[1]):
                q_t, h, c = critic.step(x[:, t], h.detach(), c.detach())
                steps.append(q_t)
            q_all.append(th.stack(steps, dim=1))
        return th.stack(q_all)


class RecurrentActors(nn.ModuleList):
    """Every agent's recurrent actor ``mu_i(o_{i,1..t})`` (:class:`RecurrentNet` from its own observations to its
    action logits), with the stacked actors' conventions: inputs ``(n, ..., obs_max)`` (agent i reads its first
    ``obs_dims[i]`` entries), outputs ``(n, ..., act_max)`` (zero beyond agent i's ``action_dims[i]``).

    :param obs_dims: each agent's observation size
    :param action_dims: each agent's action size
    :param hidden_dim: units of the input layer and of the LSTM
    """

    def __init__(self, obs_dims: Sequence[int], action_dims: Sequence[int], hidden_dim: int = 64) -> None:
        super().__init__([RecurrentNet(o, a, hidden_dim) for o, a in zip(obs_dims, action_dims)])
        self.hidden_dim = hidden_dim
        self.in_max, self.out_max = max(obs_dims), max(action_dims)

    def sequence(self, obs: th.Tensor) -> th.Tensor:
        """Logits along whole episodes ``obs`` ``(n, B, L, obs_max)`` from the learned initial states, with gradient
        through the recurrence (each agent's ``nn.LSTM``) -> ``(n, B, L, act_max)``."""
        outputs = []
        for i, net in enumerate(self):
            logits = net.sequence(obs[i, ..., : net.input_dim])[0]
            outputs.append(nn.functional.pad(logits, (0, self.out_max - net.output_dim)))
        return th.stack(outputs)

    def next_step_logits(self, obs: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        """Logits at the next observations: along ``obs`` ``(n, ..., L, obs_max)``, one step with ``next_obs[..., t]``
        from the state after ``obs[..., :t+1]`` -> ``(n, ..., L, act_max)`` (no gradient; the target actors)."""
        return StackedRecurrent(list(self)).next_step_outputs(obs, next_obs)

    def initial_state(self, n_envs: int) -> tuple[th.Tensor, th.Tensor]:
        """The learned initial states ``h``, ``c`` ``(n, n_envs, H)``."""
        h0 = th.stack([net.h0 for net in self]).detach()
        c0 = th.stack([net.c0 for net in self]).detach()
        return h0.unsqueeze(1).expand(-1, n_envs, -1), c0.unsqueeze(1).expand(-1, n_envs, -1)

    def step(self, obs: th.Tensor, h: th.Tensor, c: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """One step of every actor from ``(h, c)`` ``(n, N, H)`` for ``obs`` ``(n, N, obs_max)``: logits and the new
        state."""
        return StackedRecurrent(list(self)).advance(obs, h, c)


class MlpLstmPolicy(MADDPGPolicy):
    """Per agent an actor and a recurrent centralized critic (:class:`RecurrentCritic`).

    The actors are MLPs ``mu_i(o_i)`` (the thesis), or with ``recurrent_actor=True`` LSTMs ``mu_i(o_{i,1..t})``
    (:class:`RecurrentActors`, the thesis's future work) that carry a hidden state through the episode:
    :meth:`predict` then follows sb3-contrib's recurrent contract (``state`` in, next ``state`` out, reset where
    ``episode_start``).

    :param lstm_hidden_size: width of the critics' (and recurrent actors') input layer and LSTM
    :param recurrent_actor: LSTM actors instead of MLP actors
    :param kwargs: :class:`~sb3_marl.maddpg.policies.MADDPGPolicy`'s (``net_arch`` gives the MLP actors' and the
        agent models' hidden layers)
    """

    def __init__(self, *args, lstm_hidden_size: int = 64, recurrent_actor: bool = False, **kwargs) -> None:
        if not isinstance(recurrent_actor, bool):
            raise ValueError(f"recurrent_actor must be True or False, got {recurrent_actor!r}")
        self.lstm_hidden_size = lstm_hidden_size
        self.recurrent_actor = recurrent_actor
        super().__init__(*args, **kwargs)

    def make_actors(self) -> nn.Module:
        if not self.recurrent_actor:
            return super().make_actors()
        spec = self.agent_spec
        return RecurrentActors(spec.obs_dims, spec.action_dims, self.lstm_hidden_size)

    def make_critics(self) -> nn.ModuleList:
        # critic_inputs_all pads the agents' inputs to the largest: each critic reads that width (zeros beyond
        # its own input in "local" mode, where the padding columns get no gradient).
        width = max(self.critic_input_dim(i) for i in range(self.agent_spec.n_agents))
        return RecurrentCritics(
            [RecurrentCritic(width, self.lstm_hidden_size) for _ in range(self.agent_spec.n_agents)]
        )

    def critic_values(self, critic_inputs: th.Tensor) -> th.Tensor:
        """Every agent's ``Q_i`` along whole episodes ``(n, B, L, in)`` from its learned initial state (eq 3.4: each
        critic one ``nn.LSTM`` pass, with gradient) -> ``(n, B, L, 1)``."""
        return self.critics.from_initial_state(critic_inputs)

    def _get_constructor_parameters(self) -> dict:
        data = super()._get_constructor_parameters()
        data["lstm_hidden_size"] = self.lstm_hidden_size
        data["recurrent_actor"] = self.recurrent_actor
        return data

    # -- recurrent actors: learning along the stored episodes -----------------------------------------------
    def actor_logits(self, obs_views: th.Tensor) -> th.Tensor:
        """Recurrent actors: ``mu_i(o_{i,1..t})`` along the stored episodes ``(n, B, L, joint_obs)`` from the learned
        initial state, with gradient through the whole episode (no stored, stale hidden state)."""
        if not self.recurrent_actor:
            return super().actor_logits(obs_views)
        return self.actors.sequence(self.own_obs(obs_views))

    def target_actor_logits(
        self, obs_views: th.Tensor, next_obs_views: th.Tensor, every_view: bool = False
    ) -> th.Tensor:
        """Recurrent target actors: the state after ``o_1..o_t`` of the stored episode, then one step on ``o'_t``, for
        every t (the next action of eq 3.3)."""
        if not self.recurrent_actor:
            return super().target_actor_logits(obs_views, next_obs_views, every_view)
        select = self.all_views_obs if every_view else self.own_obs
        return self.actors_target.next_step_logits(select(obs_views), select(next_obs_views))

    # -- recurrent actors: acting on the history -----------------------------------------------------------
    @property
    def actor_state_shape(self) -> tuple[int, int]:
        """``(n_agents, H)``: a state is ``(h, c)``, each ``(n_agents, n_envs, H)`` (sb3-contrib's ``(layers, n_envs,
        H)`` with one LSTM per agent)."""
        return self.agent_spec.n_agents, self.lstm_hidden_size

    def _actor_state(
        self, state: tuple[np.ndarray, np.ndarray] | None, episode_start: np.ndarray | None, n_envs: int
    ) -> tuple[th.Tensor, th.Tensor]:
        """The actors' state before this step: the learned initial state where there is none or an episode starts."""
        h0, c0 = self.actors.initial_state(n_envs)
        if state is None:
            return h0, c0
        n, hidden = self.actor_state_shape
        expected = (n, n_envs, hidden)
        if not (isinstance(state, (tuple, list)) and len(state) == 2) or any(np.shape(s) != expected for s in state):
            got = [np.shape(s) for s in state] if isinstance(state, (tuple, list)) else type(state).__name__
            raise ValueError(f"state must be (h, c), each of shape {expected} (agents, envs, hidden), got {got}")
        h, c = (th.as_tensor(np.asarray(s), dtype=th.float32, device=self.device) for s in state)
        if episode_start is not None:
            start = th.as_tensor(np.asarray(episode_start, dtype=bool).reshape(1, -1, 1), device=self.device)
            if start.shape[1] != n_envs:
                raise ValueError(f"episode_start must hold one flag per env ({n_envs}), got {np.shape(episode_start)}")
            h, c = th.where(start, h0, h), th.where(start, c0, c)
        return h, c

    def recurrent_step(
        self,
        observation: dict[str, np.ndarray],
        state: tuple[np.ndarray, np.ndarray] | None,
        episode_start: np.ndarray | None,
        explore: bool,
    ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray], bool]:
        """One step of the recurrent actors for numpy observations: the joint actions ``(n_envs, joint_action)``
        (Gumbel-Softmax samples when ``explore``, else softmax probabilities), the next state, and whether the
        observation was a batch."""
        obs_tensor, vectorized = self.obs_to_tensor(observation)
        joint = self.joint_obs_tensor(obs_tensor)
        h, c = self._actor_state(state, episode_start, joint.shape[0])
        with th.no_grad():
            stacked = self.own_obs(joint.unsqueeze(0).expand(self.agent_spec.n_agents, *joint.shape))
            logits, h, c = self.actors.step(stacked, h, c)
            actions = self.joint_actions(logits, explore=explore)
        return actions.cpu().numpy(), (h.cpu().numpy(), c.cpu().numpy()), vectorized

    def predict(
        self,
        observation: dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """SB3's ``predict``; with recurrent actors sb3-contrib's: ``state`` (``None``: the learned initial state)
        and ``episode_start`` (reset those envs to it) in, the actions and the next state out."""
        if not self.recurrent_actor:
            return super().predict(observation, state, episode_start, deterministic)
        self.set_training_mode(False)
        actions, next_state, vectorized = self.recurrent_step(observation, state, episode_start, not deterministic)
        space = self.action_space
        actions = np.clip(actions.reshape((-1, *space.shape)), space.low, space.high)
        return (actions if vectorized else actions.squeeze(axis=0)), next_state

    def explore(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        if not self.recurrent_actor:
            return super().explore(observation)
        # without a state: the first step of an episode (the algorithm's collection carries the state)
        return self.recurrent_step(observation, None, None, explore=True)[0]

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        if not self.recurrent_actor:
            return super()._predict(observation, deterministic)
        # without a state: the first step of an episode (predict() carries the state from step to step)
        joint = self.joint_obs_tensor(observation)
        h, c = self.actors.initial_state(joint.shape[0])
        stacked = self.own_obs(joint.unsqueeze(0).expand(self.agent_spec.n_agents, *joint.shape))
        return self.joint_actions(self.actors.step(stacked, h, c)[0], explore=not deterministic)


__all__ = [
    "MlpLstmPolicy",
    "RecurrentActors",
    "RecurrentCritic",
    "RecurrentNet",
    "StackedRecurrent",
    "lstm_cell",
]
