"""Plain reference computations that only the tests use: each is the readable twin of a fast path of the library,
which the tests hold to it."""

from __future__ import annotations

from collections.abc import Sequence

import torch as th
from torch import nn

from sb3_marl.common.simplex import SegmentedSimplex
from sb3_marl.common.stacked import StackedMLP
from sb3_marl.rec_maddpg.recurrent import RecurrentNet, StackedRecurrent


def lstm_cell_reference(gates: th.Tensor, c: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """``nn.LSTM``'s cell from its pre-activations ``gates = W_ih x + b_ih + W_hh h + b_hh`` ``(..., 4H)`` (gate order
    i, f, g, o): ``c' = s(f) c + s(i) tanh(g)``, ``h' = s(o) tanh(c')``. The plain reference of ``lstm_cell``."""
    i, f, g, o = gates.chunk(4, dim=-1)
    c_new = th.sigmoid(f) * c + th.sigmoid(i) * th.tanh(g)
    return th.sigmoid(o) * th.tanh(c_new), c_new


def pad_inputs(stack: StackedMLP, parts: Sequence[th.Tensor]) -> th.Tensor:
    """One input per member ``(..., in_dims[g])`` stacked into ``(G, ..., in_max)`` with zero padding."""
    return th.stack([nn.functional.pad(p, (0, stack.in_max - p.shape[-1])) for p in parts])


def segment_log_prob_and_entropy(
    layout: SegmentedSimplex, logits: th.Tensor, values: th.Tensor, temperature: float = 1.0
) -> tuple[th.Tensor, th.Tensor]:
    """The Gumbel-Softmax log density and the categorical entropy per sub-space ``(..., S)`` of
    ``SegmentedSimplex.density_terms``."""
    log_prob, entropy, _, _ = layout.density_terms(logits, values, temperature)
    return log_prob, entropy


def recurrent_states(net: RecurrentNet, x: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """All LSTM states of one recurrent net along episodes ``x`` ``(B, L, in)``: ``h``, ``c`` ``(B, L + 1, H)``,
    index 0 the initial state and index t the state after step t."""
    h, c = StackedRecurrent([net]).states(x.unsqueeze(0))
    return h[0], c[0]


def sample_model_batch(model) -> object:
    """One agent-model batch of ``model`` as its semantics draw it (Algorithm 4)."""
    return model.semantics.sample_model_round(model.replay_buffer, 1, model.model_batch_size, model.model_window)
