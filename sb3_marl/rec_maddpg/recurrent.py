"""Recurrent networks with a learned initial state (thesis §3.2.2): one net (:class:`RecurrentNet`), every agent's
critics and actors (:class:`RecurrentCritics`, :class:`RecurrentActors`) and their stacked passes along episodes
(:class:`StackedRecurrent`, all members in one batched product per step)."""

from __future__ import annotations

from collections.abc import Sequence

import torch as th
from torch import nn

from sb3_marl.common.stacked import affine
from sb3_marl.rec_maddpg.lstm import _float32_cudnn_rnn, cell_input_doubling, lstm_cell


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


__all__ = ["RecurrentActors", "RecurrentCritic", "RecurrentCritics", "RecurrentNet", "StackedRecurrent"]
