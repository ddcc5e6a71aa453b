"""The LSTM cell of the recurrent critics' and actors' stacked passes (thesis §3.2.2), one sigmoid for ``nn.LSTM``'s
three sigmoids and two tanhs, and the precision guard of the cuDNN LSTM (docs/performance.md)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch as th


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


__all__ = ["cell_input_doubling", "lstm_cell"]
