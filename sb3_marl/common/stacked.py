"""Many small networks as one: per-member weights stacked along a leading axis, evaluated with batched matmuls.

The agents' actors, critics, their targets and the agent models are each one :class:`StackedMLP`, so a forward
pass of all agents is one ``baddbmm`` per layer instead of a Python loop over agents. Members with different
input or output sizes are zero-padded to the largest; the padded weights see zero inputs or feed outputs that
no loss reads, so their gradients are exactly zero and Adam leaves them at zero: every member computes exactly
what its own unpadded MLP would.

:class:`sb3_marl.common.simplex.SegmentedSimplex` does the same for the action distributions.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import torch as th
from torch import nn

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
