"""The sub-spaces (simplices) of many members' action vectors as one padded tensor: the softmax, the Gumbel-Softmax
sample and the Gumbel-Softmax density terms of every sub-space of every member at once (the stacked networks'
counterpart for the action distributions, :mod:`sb3_marl.common.stacked`). The per-agent functions of
:mod:`sb3_marl.common.distributions` are the readable reference (tested equal).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence

import torch as th

#: the logit of padding entries: its softmax weight is (almost) 0, and unlike -inf it keeps every product and
#: gradient finite (0 * -inf would be NaN)
PAD_LOGIT = -1e9


#: the smallest argument :func:`_exp` passes to exp(): exp(-80) = 1.8e-35 is still a normal float32
EXP_FLOOR = -80.0


def _exp(z: th.Tensor) -> th.Tensor:
    """``exp(z)`` with ``z`` clamped at :data:`EXP_FLOOR`, for arguments at most 0 (shifted by their max).

    torch's CPU exp takes a slow path when the result underflows, as on the padding (PAD_LOGIT; docs/performance.md).
    An entry below the floor
    counts as 1.8e-35 instead of about 0 next to a maximum of 1, which no float32 sum can tell apart.
    """
    return z.clamp_min(EXP_FLOOR).exp()


def _softmax(z: th.Tensor) -> th.Tensor:
    """Softmax over a short last axis (a few entries per sub-space), where these elementwise ops beat torch's kernel
    (docs/performance.md); padding entries get (almost) 0. Reference: ``th.softmax`` (tested equal)."""
    e = _exp(z - z.amax(-1, keepdim=True))
    return e / e.sum(-1, keepdim=True)


def _log_softmax(z: th.Tensor) -> th.Tensor:
    z = z - z.amax(-1, keepdim=True)
    return z - _exp(z).sum(-1, keepdim=True).log()


class SegmentedSimplex:
    """The sub-spaces (simplices) of ``G`` members' action vectors, laid out as one padded ``(..., S, K)`` tensor.

    Member ``g``'s action has sub-spaces ``splits[g]``; ``S`` is the number of sub-spaces of all members and ``K``
    the largest. :meth:`gather` takes stacked logits ``(G, ..., D_max)`` into ``(..., S, K)`` (padding
    :data:`PAD_LOGIT`), :meth:`scatter` takes ``(..., S, K)`` back to the members' concatenated vectors
    ``(..., sum D_g)``.

    :param splits: per member, the sizes of its sub-spaces
    :param width: ``D_max``, the padded width of a member's action in the stacked tensor
    """

    def __init__(self, splits: Sequence[Sequence[int]], width: int) -> None:
        self.splits = tuple(tuple(int(k) for k in split) for split in splits)
        self.n_members, self.width = len(self.splits), int(width)
        self.k_max = max(k for split in self.splits for k in split)
        pad = self.n_members * self.width  # index of the padding column appended to the flattened logits
        source, sizes, out_index, member_of = [], [], [], []
        for g, split in enumerate(self.splits):
            offset = 0
            for k in split:
                segment = len(sizes)
                source.append([g * self.width + offset + r for r in range(k)] + [pad] * (self.k_max - k))
                out_index += [segment * self.k_max + r for r in range(k)]
                sizes.append(k)
                member_of.append(g)
                offset += k
        self.n_segments = len(sizes)
        self.source = th.tensor(source, dtype=th.long).reshape(-1)
        self.out_index = th.tensor(out_index, dtype=th.long)
        self.sizes = th.tensor(sizes, dtype=th.float32)
        self.member_of = th.tensor(member_of, dtype=th.long)
        self.valid = (th.arange(self.k_max).unsqueeze(0) < self.sizes.unsqueeze(1)).float()  # (S, K)
        # where each padded segment entry takes its value from a concatenated vector (the last index: a 1)
        total = sum(sizes)
        value_index = th.full((self.n_segments * self.k_max,), total, dtype=th.long)
        value_index[self.out_index] = th.arange(total)
        self.value_index = value_index
        # per member, its entries in the concatenated vector (to put values back into a padded stack)
        self.member_dims = tuple(sum(split) for split in self.splits)
        # Every sub-space the same size and every member's action the full width (spread, reference): the
        # layout is a reshape, with no padding.
        self.uniform = len(set(sizes)) == 1 and all(d == self.width for d in self.member_dims)
        self._on: dict[th.device, SegmentedSimplex] = {}

    def to(self, device: th.device | str) -> SegmentedSimplex:
        """This layout with its index tensors on ``device`` (cached)."""
        device = th.device(device)
        if device.type == "cpu":
            return self
        if device not in self._on:
            moved = copy.copy(self)
            for name in ("source", "out_index", "sizes", "member_of", "valid", "value_index"):
                setattr(moved, name, getattr(self, name).to(device))
            moved._on = {}
            self._on[device] = moved
        return self._on[device]

    def gather(self, stacked: th.Tensor) -> th.Tensor:
        """``(G, ..., D_max)`` -> ``(..., S, K)`` with :data:`PAD_LOGIT` in the padding."""
        if self.uniform:
            return stacked.movedim(0, -2).reshape(*stacked.shape[1:-1], self.n_segments, self.k_max)
        flat = stacked.movedim(0, -2).reshape(*stacked.shape[1:-1], self.n_members * self.width)
        flat = th.cat([flat, flat.new_full((*flat.shape[:-1], 1), PAD_LOGIT)], dim=-1)
        return flat.index_select(-1, self.source).reshape(*flat.shape[:-1], self.n_segments, self.k_max)

    def gather_values(self, values: th.Tensor) -> th.Tensor:
        """Concatenated member vectors ``(..., sum D_g)`` -> ``(..., S, K)`` (padding 1, a neutral value)."""
        if self.uniform:
            return values.reshape(*values.shape[:-1], self.n_segments, self.k_max)
        flat = th.cat([values, values.new_ones((*values.shape[:-1], 1))], dim=-1)
        index = self.value_index if self.value_index.device == values.device else self.value_index.to(values.device)
        return flat.index_select(-1, index).reshape(*values.shape[:-1], self.n_segments, self.k_max)

    def scatter(self, segments: th.Tensor) -> th.Tensor:
        """``(..., S, K)`` -> the members' concatenated vectors ``(..., sum D_g)``."""
        if self.uniform:
            return segments.reshape(*segments.shape[:-2], -1)
        return segments.reshape(*segments.shape[:-2], -1).index_select(-1, self.out_index)

    def softmax(self, logits: th.Tensor) -> th.Tensor:
        """Softmax per sub-space of stacked logits ``(G, ..., D_max)`` -> concatenated actions."""
        return self.scatter(_softmax(self.gather(logits)))

    def gumbel_softmax(self, logits: th.Tensor, temperature: float) -> th.Tensor:
        """A Gumbel-Softmax sample ``softmax((logits + g) / T)`` per sub-space -> concatenated actions."""
        z = self.gather(logits)
        # -log(-log(u + eps) + eps), the same operations in place (one small tensor instead of six)
        gumbel = th.rand(z.shape, device=z.device).add_(1e-20).log_().neg_().add_(1e-20).log_().neg_()
        return self.scatter(_softmax(gumbel.add_(z).div_(temperature)))

    def ungather(self, segments: th.Tensor) -> th.Tensor:
        """The adjoint of :meth:`gather`: ``(..., S, K)`` -> stacked ``(G, ..., D_max)``, the padding dropped and the
        entries no sub-space reads set to 0 (takes a gradient with respect to the gathered logits back to the
        stacked ones)."""
        lead = segments.shape[:-2]
        if self.uniform:
            return segments.reshape(*lead, self.n_members, self.width).movedim(-2, 0)
        flat = segments.new_zeros((*lead, self.n_members * self.width + 1))
        flat.index_add_(-1, self.source, segments.reshape(*lead, -1))
        return flat[..., :-1].reshape(*lead, self.n_members, self.width).movedim(-2, 0)

    def density_terms(
        self, logits: th.Tensor, values: th.Tensor, temperature: float = 1.0, eps: float = 1e-8
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """Per sub-space of stacked ``logits`` ``(G, ..., D_max)`` and the concatenated ``values`` ``(..., sum D_g)``:
        the Gumbel-Softmax log density of the values (:func:`sb3_marl.common.distributions.relaxed_log_prob`)
        ``(..., S)``, the categorical entropy of softmax(logits) ``(..., S)``, ``log pi`` and
        ``w = softmax(log pi - T log y)`` ``(..., S, K)``, all from one log-softmax."""
        valid, k = self.valid, self.sizes
        log_pi = _log_softmax(self.gather(logits))
        log_y = th.log(self.gather_values(values).clamp_min(eps))  # 0 in the padding
        body = ((log_pi - (temperature + 1.0) * log_y) * valid).sum(-1)
        const = th.lgamma(k) + (k - 1) * math.log(temperature)
        shifted = log_pi - temperature * log_y
        top = shifted.amax(-1, keepdim=True)
        e = _exp(shifted - top)
        total = e.sum(-1, keepdim=True)
        log_prob = const + body - k * (total.log() + top).squeeze(-1)
        entropy = -(_exp(log_pi) * log_pi * valid).sum(-1)
        return log_prob, entropy, log_pi, e / total

    def per_member(self, per_segment: th.Tensor) -> th.Tensor:
        """Sum a per-segment quantity ``(..., S)`` over each member's sub-spaces -> ``(G, ...)``."""
        out = per_segment.new_zeros((*per_segment.shape[:-1], self.n_members))
        out = out.index_add(-1, self.member_of, per_segment)
        return out.movedim(-1, 0)
