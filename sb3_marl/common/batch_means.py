"""Per-agent means of a loss term over a batch ``(n, B, ..., k)`` (the agents on the first axis), with or without the
padded steps of episode batches: the three ways the thesis text and the thesis code average them (the semantics
objects choose, ``ThesisSemantics.loss_mean``)."""

from __future__ import annotations

import torch as th


def mean_over_all(x: th.Tensor) -> th.Tensor:
    """The mean over every entry of each agent's slice ``(n,)``: transitions, or episodes with their padding."""
    return x.reshape(x.shape[0], -1).mean(1)


def mean_over_valid(x: th.Tensor, mask: th.Tensor) -> th.Tensor:
    """The mean over the valid steps only (``mask`` 1; padded steps change nothing): the thesis text's eq 3.5-3.6."""
    n = x.shape[0]
    return (x * mask).reshape(n, -1).sum(1) / (mask.sum() * x.shape[-1]).clamp_min(1.0)


def mean_zeroed_padding(x: th.Tensor, mask: th.Tensor) -> th.Tensor:
    """Padded steps set to 0, then the mean over every step, padded ones included (the thesis code's actor Q)."""
    return (x * mask).reshape(x.shape[0], -1).mean(1)


__all__ = ["mean_over_all", "mean_over_valid", "mean_zeroed_padding"]
