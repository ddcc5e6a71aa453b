"""Many small networks as one: per-member weights stacked along a leading axis, evaluated with batched matmuls.

The agents' actors, critics, their targets and the agent models are each one :class:`StackedMLP`, so a forward
pass of all agents is one ``baddbmm`` per layer instead of a Python loop over agents. Members with different
input or output sizes are zero-padded to the largest; the padded weights see zero inputs or feed outputs that
no loss reads, so their gradients are exactly zero and Adam leaves them at zero: every member computes exactly
what its own unpadded MLP would.

:class:`SegmentedSimplex` does the same for the action distributions: the softmax, Gumbel-Softmax sample,
Gumbel-Softmax log density and categorical entropy of every sub-space of every member at once.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterator, Sequence

import torch as th
from torch import nn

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


#: output widths up to this many columns take :func:`affine`'s transposed product on the CPU, from this many rows
#: (torch's CPU ``bmm`` is slow for 1-11 output columns, fast again from 12: benchmarks.md)
NARROW_OUTPUT_MAX = 11
NARROW_ROWS_MIN = 64


def _transposed_bmm(a: th.Tensor, b: th.Tensor) -> th.Tensor:
    """``a @ b`` computed as ``(b^T a^T)^T``, contiguous."""
    return th.bmm(b.transpose(1, 2), a.transpose(1, 2)).transpose(1, 2).contiguous()


class _NarrowAffine(th.autograd.Function):
    """``bias + x @ weight`` where ``weight`` has few columns: the forward product and the weight's gradient as
    transposed products (the narrow side first), the input's gradient as it is."""

    @staticmethod
    def forward(ctx: th.autograd.function.FunctionCtx, x: th.Tensor, weight: th.Tensor, bias: th.Tensor) -> th.Tensor:
        ctx.save_for_backward(x, weight)
        return _transposed_bmm(x, weight).add_(bias.unsqueeze(1))

    @staticmethod
    def backward(ctx: th.autograd.function.FunctionCtx, grad: th.Tensor) -> tuple[th.Tensor | None, ...]:
        x, weight = ctx.saved_tensors
        grad_x = th.bmm(grad, weight.transpose(1, 2)) if ctx.needs_input_grad[0] else None
        grad_weight = _transposed_bmm(x.transpose(1, 2), grad) if ctx.needs_input_grad[1] else None
        grad_bias = grad.sum(1) if ctx.needs_input_grad[2] else None
        return grad_x, grad_weight, grad_bias


def affine(x: th.Tensor, weight: th.Tensor, bias: th.Tensor) -> th.Tensor:
    """``bias + x @ weight`` per member: ``x`` ``(G, N, in)``, ``weight`` ``(G, in, out)``, ``bias`` ``(G, out)`` ->
    ``(G, N, out)``, with gradient.

    The reference is ``th.baddbmm(bias.unsqueeze(1), x, weight)``. On the CPU a batched product with a narrow
    output (a critic's Q, an actor's logits) runs about twice as fast as the transposed product, so those layers
    take :class:`_NarrowAffine`; its numbers equal the reference's up to float rounding (docs/performance.md).
    """
    if x.device.type == "cpu" and weight.shape[-1] <= NARROW_OUTPUT_MAX and x.shape[1] >= NARROW_ROWS_MIN:
        return _NarrowAffine.apply(x, weight, bias)
    return th.baddbmm(bias.unsqueeze(1), x, weight)


class StackedMLP(nn.Module):
    """``G`` MLPs with the same hidden layers. Member ``g`` maps ``in_dims[g]`` inputs to ``out_dims[g]`` outputs.

    :param in_dims: input size of each member
    :param out_dims: output size of each member
    :param net_arch: hidden layer widths (shared by all members)
    :param activation_fn: activation after every hidden layer
    """

    def __init__(
        self,
        in_dims: Sequence[int],
        out_dims: Sequence[int],
        net_arch: Sequence[int],
        activation_fn: type[nn.Module] = nn.ReLU,
    ) -> None:
        super().__init__()
        if len(in_dims) != len(out_dims) or len(in_dims) == 0:
            raise ValueError(f"in_dims and out_dims need one entry per member, got {in_dims} and {out_dims}")
        self.in_dims, self.out_dims = tuple(int(d) for d in in_dims), tuple(int(d) for d in out_dims)
        self.n_members = len(self.in_dims)
        self.in_max, self.out_max = max(self.in_dims), max(self.out_dims)
        sizes = [self.in_max, *[int(w) for w in net_arch], self.out_max]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for layer in range(len(sizes) - 1):
            weight = th.zeros(self.n_members, sizes[layer], sizes[layer + 1])
            bias = th.zeros(self.n_members, sizes[layer + 1])
            for g in range(self.n_members):
                fan_in = self.in_dims[g] if layer == 0 else sizes[layer]
                fan_out = self.out_dims[g] if layer == len(sizes) - 2 else sizes[layer + 1]
                linear = nn.Linear(fan_in, fan_out)  # torch's default initialization of each member
                weight[g, :fan_in, :fan_out] = linear.weight.detach().T
                bias[g, :fan_out] = linear.bias.detach()
            self.weights.append(nn.Parameter(weight))
            self.biases.append(nn.Parameter(bias))
        self.activation = activation_fn()

    def forward(self, x: th.Tensor) -> th.Tensor:
        """All members at once: ``x`` ``(G, ..., in_max)`` (member g reads its first ``in_dims[g]`` inputs; the
        padding must be zero) -> ``(G, ..., out_max)`` (member g's output in its first ``out_dims[g]`` entries)."""
        lead = x.shape[1:-1]
        h = x.reshape(self.n_members, -1, x.shape[-1])
        last = len(self.weights) - 1
        for layer, (weight, bias) in enumerate(zip(self.weights, self.biases)):
            h = affine(h, weight, bias)
            if layer < last:
                h = self.activation(h)
        return h.reshape(self.n_members, *lead, self.out_max)

    def forward_keeping_inputs(self, x: th.Tensor) -> tuple[th.Tensor, list[th.Tensor]]:
        """:meth:`forward` without autograd, also returning every layer's input ``(G, N, width)`` for
        :meth:`relu_grads`."""
        lead = x.shape[1:-1]
        h = x.reshape(self.n_members, -1, x.shape[-1])
        inputs = []
        last = len(self.weights) - 1
        with th.no_grad():
            for layer, (weight, bias) in enumerate(zip(self.weights, self.biases)):
                inputs.append(h)
                h = th.baddbmm(bias.unsqueeze(1), h, weight)
                if layer < last:
                    h = h.relu_()
        return h.reshape(self.n_members, *lead, self.out_max), inputs

    def relu_grads(self, inputs: list[th.Tensor], grad_output: th.Tensor) -> list[tuple[th.Tensor, th.Tensor]]:
        """Backpropagate ``grad_output`` ``(G, ..., out_max)`` through the layers by hand: the weights' and biases'
        gradients per layer. ReLU networks only: a hidden layer's input is its ReLU output, positive exactly where
        the ReLU passed the gradient. For many small steps (the agent models) this costs a fraction of autograd's
        per-operation overhead.

        :param inputs: from :meth:`forward_keeping_inputs`
        :param grad_output: gradient of the loss with respect to the output
        """
        grads: list[tuple[th.Tensor, th.Tensor]] = [None] * len(self.weights)  # type: ignore[list-item]
        with th.no_grad():
            grad = grad_output.reshape(self.n_members, -1, self.out_max)
            for layer in range(len(self.weights) - 1, -1, -1):
                inp = inputs[layer]
                grads[layer] = (th.bmm(inp.transpose(1, 2), grad), grad.sum(1))
                if layer > 0:
                    # inp >= 0 (a ReLU output): its sign is the ReLU's derivative (faster than a bool mask)
                    grad = th.bmm(grad, self.weights[layer].transpose(1, 2)).mul_(inp.sign())
        return grads

    def set_grads(self, grads: list[tuple[th.Tensor, th.Tensor]]) -> None:
        """Store :meth:`relu_grads` in the weights' and biases' ``.grad`` (replacing what was there)."""
        for weight, bias, (grad_weight, grad_bias) in zip(self.weights, self.biases, grads):
            weight.grad, bias.grad = grad_weight, grad_bias

    def pad_inputs(self, parts: Sequence[th.Tensor]) -> th.Tensor:
        """Stack one input per member ``(..., in_dims[g])`` into ``(G, ..., in_max)`` with zero padding."""
        if all(p.shape[-1] == self.in_max for p in parts):
            return th.stack(list(parts))
        return th.stack([nn.functional.pad(p, (0, self.in_max - p.shape[-1])) for p in parts])

    def __getitem__(self, g: int) -> StackedMember:
        if not -self.n_members <= g < self.n_members:
            raise IndexError(f"member {g} of {self.n_members}")
        return StackedMember(self, g % self.n_members)

    def __len__(self) -> int:
        return self.n_members

    def __iter__(self) -> Iterator[StackedMember]:
        return (StackedMember(self, g) for g in range(self.n_members))

    def clip_grad_norm_(self, max_norm: float) -> th.Tensor:
        """``clip_grad_norm_`` of every member separately (each agent is its own learner), vectorized.

        :return: the members' gradient norms before clipping ``(G,)``
        """
        params = [p for p in self.parameters() if p.grad is not None]
        if not params:
            return th.zeros(self.n_members, device=self.weights[0].device)
        sq = sum(p.grad.reshape(self.n_members, -1).pow(2).sum(1) for p in params)
        norms = sq.sqrt()
        coef = (max_norm / (norms + 1e-6)).clamp(max=1.0)
        for p in params:
            p.grad.mul_(coef.view(-1, *([1] * (p.dim() - 1))))
        return norms


class StackedMember:
    """Member ``g`` of a :class:`StackedMLP`, used like its own MLP: ``member(x)`` for ``x`` ``(..., in_dims[g])``.

    Its :meth:`parameters` are views of the stacked tensors (reading them, or changing them in place under
    ``no_grad``, reads or changes the member).
    """

    def __init__(self, stack: StackedMLP, g: int) -> None:
        self.stack, self.g = stack, g
        self.in_features, self.out_features = stack.in_dims[g], stack.out_dims[g]

    def __call__(self, x: th.Tensor) -> th.Tensor:
        stack, g = self.stack, self.g
        last = len(stack.weights) - 1
        h = x
        for layer, (weight, bias) in enumerate(zip(stack.weights, stack.biases)):
            w, b = weight[g], bias[g]
            if layer == 0:
                w = w[: self.in_features]
            if layer == last:
                w, b = w[:, : self.out_features], b[: self.out_features]
            h = h @ w + b
            if layer < last:
                h = stack.activation(h)
        return h

    def parameters(self) -> Iterator[th.Tensor]:
        for weight, bias in zip(self.stack.weights, self.stack.biases):
            yield weight[self.g]
            yield bias[self.g]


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

    def log_prob_and_entropy(
        self, logits: th.Tensor, values: th.Tensor, temperature: float = 1.0, eps: float = 1e-8
    ) -> tuple[th.Tensor, th.Tensor]:
        """The log density and the entropy of :meth:`density_terms`, per sub-space ``(..., S)``."""
        log_prob, entropy, _, _ = self.density_terms(logits, values, temperature, eps)
        return log_prob, entropy

    def entropy(self, logits: th.Tensor) -> th.Tensor:
        """Categorical entropy of softmax(logits) per sub-space ``(..., S)``."""
        log_p = _log_softmax(self.gather(logits))
        return -(_exp(log_p) * log_p * self.valid).sum(-1)

    def per_member(self, per_segment: th.Tensor) -> th.Tensor:
        """Sum a per-segment quantity ``(..., S)`` over each member's sub-spaces -> ``(G, ...)``."""
        out = per_segment.new_zeros((*per_segment.shape[:-1], self.n_members))
        out = out.index_add(-1, self.member_of, per_segment)
        return out.movedim(-1, 0)
