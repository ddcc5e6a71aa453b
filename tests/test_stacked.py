"""The batched (stacked) networks and distributions (issue 7) equal the one-agent-at-a-time computations."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from references import pad_inputs, sample_model_batch, segment_log_prob_and_entropy
from torch import nn

from sb3_marl import MADDPG
from sb3_marl.common.distributions import (
    categorical_entropy_split,
    relaxed_log_prob_split,
    softmax_split,
)
from sb3_marl.common.simplex import SegmentedSimplex
from sb3_marl.common.stacked import NARROW_OUTPUT_MAX, NARROW_ROWS_MIN, StackedMLP, affine

IN_DIMS, OUT_DIMS, ARCH = (3, 11, 7), (3, 5, 8), (16, 16)


def _plain_mlp(stack: StackedMLP, g: int) -> nn.Sequential:
    """Member g as an ordinary nn.Sequential MLP with the same weights."""
    sizes = [stack.in_dims[g], *ARCH, stack.out_dims[g]]
    layers: list[nn.Module] = []
    for k in range(len(sizes) - 1):
        linear = nn.Linear(sizes[k], sizes[k + 1])
        with th.no_grad():
            linear.weight.copy_(stack.weights[k][g, : sizes[k], : sizes[k + 1]].T)
            linear.bias.copy_(stack.biases[k][g, : sizes[k + 1]])
        layers += [linear, nn.ReLU()] if k < len(sizes) - 2 else [linear]
    return nn.Sequential(*layers)


def test_stacked_mlp_members_equal_plain_mlps():
    th.manual_seed(0)
    stack = StackedMLP(IN_DIMS, OUT_DIMS, ARCH)
    inputs = [th.randn(4, 6, d) for d in IN_DIMS]
    out = stack(pad_inputs(stack, inputs))
    assert out.shape == (3, 4, 6, 8)
    for g, x in enumerate(inputs):
        expected = _plain_mlp(stack, g)(x)
        th.testing.assert_close(out[g, ..., : OUT_DIMS[g]], expected, rtol=1e-5, atol=1e-6)
        th.testing.assert_close(stack[g](x), expected, rtol=1e-5, atol=1e-6)
        assert th.all(out[g, ..., OUT_DIMS[g] :] == 0)  # the padded outputs stay exactly zero
    assert stack[1].in_features == 11 and stack[1].out_features == 5
    with pytest.raises(IndexError):
        stack[3]


@pytest.mark.parametrize(
    ("rows", "width"),
    [
        (NARROW_ROWS_MIN, 1),
        (1024, 5),
        (300, NARROW_OUTPUT_MAX),
        (1024, NARROW_OUTPUT_MAX + 1),
        (NARROW_ROWS_MIN - 1, 1),
    ],
)
@pytest.mark.parametrize("input_grad", [True, False])
def test_affine_equals_baddbmm_in_values_and_gradients(rows, width, input_grad):
    """The narrow layers' transposed products (forward, weight gradient) and the plain path against
    ``th.baddbmm`` and autograd, in float64, with and without a gradient for the input."""
    th.manual_seed(rows + width)
    x = th.randn(3, rows, 64, dtype=th.float64, requires_grad=input_grad)
    weight = th.randn(3, 64, width, dtype=th.float64, requires_grad=True)
    bias = th.randn(3, width, dtype=th.float64, requires_grad=True)
    grad_out = th.randn(3, rows, width, dtype=th.float64)
    out = affine(x, weight, bias)
    narrow = width <= NARROW_OUTPUT_MAX and rows >= NARROW_ROWS_MIN
    assert (type(out.grad_fn).__name__ == "_NarrowAffineBackward") == narrow
    assert out.is_contiguous()
    grads = th.autograd.grad(out, [x, weight, bias] if input_grad else [weight, bias], grad_out)

    x_ref, weight_ref, bias_ref = (t.detach().clone().requires_grad_() for t in (x, weight, bias))
    expected = th.baddbmm(bias_ref.unsqueeze(1), x_ref, weight_ref)
    expected_grads = th.autograd.grad(expected, [x_ref, weight_ref, bias_ref], grad_out)
    th.testing.assert_close(out, expected, rtol=1e-12, atol=1e-12)
    for got, want in zip(grads, expected_grads if input_grad else expected_grads[1:]):
        assert got.shape == want.shape
        th.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)


def test_stacked_mlp_members_equal_plain_mlps_through_the_narrow_output_layer():
    """With enough rows the last layer (outputs of 3, 5 and 8) takes the transposed product: members still equal
    their plain MLPs, in values and in every weight's gradient, and the padded outputs stay zero."""
    th.manual_seed(2)
    stack = StackedMLP(IN_DIMS, OUT_DIMS, ARCH)
    inputs = [th.randn(2 * NARROW_ROWS_MIN, d) for d in IN_DIMS]
    out = stack(pad_inputs(stack, inputs))
    assert type(out.grad_fn).__name__ != "BaddbmmBackward0"
    weights = th.randn(out.shape)
    for g in range(len(IN_DIMS)):
        weights[g, :, OUT_DIMS[g] :] = 0  # no loss reads the padded outputs
    (out * weights).sum().backward()
    for g, x in enumerate(inputs):
        plain = _plain_mlp(stack, g)
        expected = plain(x)
        th.testing.assert_close(out[g, :, : OUT_DIMS[g]], expected, rtol=1e-5, atol=1e-6)
        assert th.all(out[g, :, OUT_DIMS[g] :] == 0)
        (expected * weights[g, :, : OUT_DIMS[g]]).sum().backward()
        linears = [m for m in plain if isinstance(m, nn.Linear)]
        for k, linear in enumerate(linears):
            th.testing.assert_close(
                stack.weights[k].grad[g, : linear.in_features, : linear.out_features],
                linear.weight.grad.T,
                rtol=1e-4,
                atol=1e-5,
            )
            th.testing.assert_close(
                stack.biases[k].grad[g, : linear.out_features], linear.bias.grad, rtol=1e-4, atol=1e-5
            )
        assert th.all(stack.weights[-1].grad[g, :, OUT_DIMS[g] :] == 0)  # no gradient into the padding


def test_padding_gets_no_gradient_and_adam_keeps_it_zero():
    th.manual_seed(1)
    stack = StackedMLP(IN_DIMS, OUT_DIMS, ARCH)
    opt = th.optim.Adam(stack.parameters(), lr=0.1, foreach=True)
    for _ in range(5):
        inputs = [th.randn(32, d) for d in IN_DIMS]
        out = stack(pad_inputs(stack, inputs))
        loss = sum((out[g, :, : OUT_DIMS[g]] ** 2).sum() for g in range(3))
        opt.zero_grad()
        loss.backward()
        opt.step()
    first, last = stack.weights[0], stack.weights[-1]
    for g in range(3):
        assert th.all(first[g, IN_DIMS[g] :] == 0) and th.all(last[g, :, OUT_DIMS[g] :] == 0)
        assert th.all(stack.biases[-1][g, OUT_DIMS[g] :] == 0)


def test_clip_grad_norm_per_member_equals_torch_on_each_member():
    th.manual_seed(2)
    stack = StackedMLP(IN_DIMS, OUT_DIMS, ARCH)
    plains = [_plain_mlp(stack, g) for g in range(3)]
    inputs = [th.randn(8, d) * (10.0 if g == 1 else 0.01) for g, d in enumerate(IN_DIMS)]
    out = stack(pad_inputs(stack, inputs))
    sum(out[g, :, : OUT_DIMS[g]].sum() for g in range(3)).backward()
    norms = stack.clip_grad_norm_(50.0)
    for g, plain in enumerate(plains):
        plain(inputs[g]).sum().backward()
        expected_norm = th.nn.utils.clip_grad_norm_(plain.parameters(), 50.0)
        assert norms[g].item() == pytest.approx(expected_norm.item(), rel=1e-5)
        linears = [m for m in plain if isinstance(m, nn.Linear)]
        for k, linear in enumerate(linears):
            th.testing.assert_close(
                stack.weights[k].grad[g, : linear.in_features, : linear.out_features], linear.weight.grad.T
            )
    assert norms[1] > 50.0 and norms[0] < 50.0  # one member clipped, one not


SPLITS = ((3,), (5, 3), (2, 2, 4))


def _stacked_logits(seed: int = 0) -> th.Tensor:
    th.manual_seed(seed)
    return th.randn(3, 4, 7, 8) * 3


def _assert_layout_equals_per_member_functions(
    layout: SegmentedSimplex, logits: th.Tensor, log_prob_atol: float
) -> th.Tensor:
    """The layout's softmax, Gumbel-Softmax log density (at random positive points) and entropy equal the
    one-member functions of distributions.py for every member of SPLITS; returns the softmax actions."""
    dims = [sum(s) for s in SPLITS]
    actions = layout.softmax(logits)
    values = th.softmax(th.randn(4, 7, sum(dims)), -1) + 0.01  # any positive points
    offsets = np.cumsum([0, *dims])
    log_prob, entropy = (layout.per_member(x) for x in segment_log_prob_and_entropy(layout, logits, values, 1.0))
    for g, split in enumerate(SPLITS):
        member_logits = logits[g, ..., : dims[g]]
        part = values[..., offsets[g] : offsets[g + 1]]
        th.testing.assert_close(actions[..., offsets[g] : offsets[g + 1]], softmax_split(member_logits, split))
        expected = relaxed_log_prob_split(member_logits, part, split)
        th.testing.assert_close(log_prob[g], expected, rtol=1e-5, atol=log_prob_atol)
        th.testing.assert_close(entropy[g], categorical_entropy_split(member_logits, split))
    return actions


def test_segmented_softmax_log_prob_and_entropy_equal_the_per_agent_functions():
    layout = SegmentedSimplex(SPLITS, width=8)
    logits = _stacked_logits()
    actions = _assert_layout_equals_per_member_functions(layout, logits, log_prob_atol=1e-4)
    assert actions.shape == (4, 7, sum(sum(s) for s in SPLITS))


def test_segmented_gumbel_softmax_is_softmax_of_perturbed_logits():
    layout = SegmentedSimplex(SPLITS, width=8)
    logits = _stacked_logits(1)
    th.manual_seed(5)
    sample = layout.gumbel_softmax(logits, temperature=0.7)
    th.manual_seed(5)
    z = layout.gather(logits)
    u = th.rand(z.shape)
    expected = layout.scatter(th.softmax((z - th.log(-th.log(u + 1e-20) + 1e-20)) / 0.7, -1))
    th.testing.assert_close(sample, expected)
    sums = [sample[..., a:b].sum(-1) for a, b in [(0, 3), (3, 8), (8, 11), (11, 13), (13, 15), (15, 19)]]
    for s in sums:
        th.testing.assert_close(s, th.ones_like(s))


def test_exp_floor_keeps_softmax_and_log_prob_exact_for_logit_gaps_beyond_it():
    """Entries more than -EXP_FLOOR below their sub-space's max (a confident policy) are clamped before exp():
    the probabilities, log-probabilities and entropies still equal torch's own to float precision."""
    layout = SegmentedSimplex(SPLITS, width=8)
    logits = _stacked_logits(3)
    logits[..., 0] = 150.0  # 150 above every other logit of the first sub-space of each member
    logits[1, ..., 3] = -200.0
    actions = _assert_layout_equals_per_member_functions(layout, logits, log_prob_atol=1e-3)
    assert actions[..., 0].min() == 1.0  # the dominant entry takes all the mass


def test_entropy_gradient_is_finite_with_padding():
    layout = SegmentedSimplex(SPLITS, width=8)
    logits = _stacked_logits(2).requires_grad_(True)
    values = th.softmax(th.randn(4, 7, 19), -1)
    sum(x.sum() for x in segment_log_prob_and_entropy(layout, logits, values)).backward()
    assert th.isfinite(logits.grad).all()


# -- the algorithm's batched paths against one agent at a time ------------------------------------------------
def _model(task: str, **kwargs) -> MADDPG:
    kwargs = {"batch_size": 32, "learning_starts": 0, "seed": 0, "use_agent_models": True, **kwargs}
    return MADDPG("MlpPolicy", task, **kwargs).learn(200)


@pytest.mark.parametrize("temperature", [1.0, 0.7])
def test_the_readable_agent_model_loss_is_eq_2_27_with_torchs_distributions(temperature):
    """Eq 2.27 for one model, ``-E[log mu_hat(a | o) + lambda H]``, against torch's RelaxedOneHotCategorical and
    Categorical on every sub-space (a reference split 5 + 10), away from the 1e-8 clamp."""
    from torch.distributions import Categorical, RelaxedOneHotCategorical

    from sb3_marl.maddpg.agent_models import agent_model_loss

    g = th.Generator().manual_seed(4)
    split = (5, 10)
    logits = th.randn(64, 15, generator=g)
    a_obs = th.cat([th.softmax(th.randn(64, k, generator=g), -1) for k in split], -1)
    got = agent_model_loss(logits, a_obs, split, temperature, entropy_coef=0.3)
    log_p, entropy, start = 0.0, 0.0, 0
    for k in split:
        part = slice(start, start + k)
        log_p = log_p + RelaxedOneHotCategorical(th.tensor(temperature), logits=logits[:, part]).log_prob(
            a_obs[:, part]
        )
        entropy = entropy + Categorical(logits=logits[:, part]).entropy()
        start += k
    assert got.item() == pytest.approx(-(log_p.mean() + 0.3 * entropy.mean()).item(), rel=1e-5)


@pytest.mark.parametrize(
    "task,compat", [("speaker_listener", False), ("reference", False), ("spread", False), ("spread", True)]
)
def test_closed_form_agent_model_gradients_equal_autograd(task, compat):
    """The agent models' hand-written backward (losses, logits and every weight's gradient) equals autograd on
    the same batch, padding included (speaker_listener: sub-spaces of 3 and 5; reference: 5 and 10); with
    thesis_code_compat the untrained models get exactly zero gradient."""
    model = _model(task, model_entropy_coef=0.1, thesis_code_compat=compat)
    policy = model.policy
    pairs = model._model_pairs()
    trained = th.tensor([pair in pairs for pair in policy.model_pairs], dtype=th.float32)
    batch = sample_model_batch(model)
    losses, logits = model._agent_model_losses(batch)
    policy.model_optimizer.zero_grad()
    (losses * trained).sum().backward()
    expected = [p.grad.clone() for p in policy.agent_models.parameters()]
    closed_losses, closed_logits = model._agent_model_grads(batch, trained)
    th.testing.assert_close(closed_losses, losses.detach())
    th.testing.assert_close(closed_logits, logits.detach())
    for want, param in zip(expected, policy.agent_models.parameters()):
        th.testing.assert_close(param.grad, want, rtol=1e-5, atol=1e-7)
        assert want.abs().max() > 1e-4  # the comparison is not between two zero tensors
    if compat:
        for k, pair in enumerate(policy.model_pairs):
            if pair not in pairs:
                assert all(p.grad[k].abs().max() == 0 for p in policy.agent_models.parameters())
    first = policy.agent_models.weights[0].grad
    for g, width in enumerate(policy.agent_models.in_dims):  # padded inputs: no gradient
        assert first[g, width:].abs().sum() == 0


@pytest.mark.parametrize("use_agent_models", [False, True])
def test_target_actions_equal_the_per_agent_loop(use_agent_models):
    model = _model("spread", use_agent_models=use_agent_models, other_obs_sigma=0.5)
    batch = model._sample_batch(16)
    policy = model.policy
    batched = model._target_actions(batch)
    for i in range(3):
        parts = []
        for j in range(3):
            net = policy.agent_model(i, j) if (use_agent_models and j != i) else policy.actors_target[j]
            parts.append(policy.to_action(j, net(batch.next_obs[i][:, policy.obs_slices[j]])))
        th.testing.assert_close(batched[i], th.cat(parts, -1), rtol=1e-5, atol=1e-6)


def test_actor_loss_equals_the_per_agent_loop():
    model = _model("speaker_listener", other_act_tau=2.0, use_agent_models=False)
    batch = model._sample_batch(16)
    policy = model.policy
    _, losses = model.actor_loss(batch)
    for i in range(2):
        logits = policy.actors[i](batch.obs[i][:, policy.obs_slices[i]])
        actions = batch.actions[i].clone()
        actions[:, policy.act_slices[i]] = policy.to_action(i, logits)
        q = policy.critics[i](th.cat([batch.obs[i], actions], -1))  # Q_i(x, a_1..a_n): the joint critic
        expected = -q.mean() + model.actor_logit_reg * (logits**2).mean()
        assert losses[i].item() == pytest.approx(expected.item(), rel=1e-5, abs=1e-6)
