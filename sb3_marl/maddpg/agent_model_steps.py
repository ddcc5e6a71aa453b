"""The fast twin of eq 2.27 / 3.7 (the agent models' loss, thesis §2.3.5): every agent model at once in closed form,
with ``torch.optim.Adam``'s update written out and a round's steps compiled into graphs.

:func:`sb3_marl.maddpg.agent_models.agent_model_loss` is the readable equation, one model at a time, through
autograd; this module computes the same losses and gradients for all models in one stacked pass, without autograd,
because the 20 small steps of a round are bound by autograd's per-operation cost, not by arithmetic
(docs/performance.md; the tests hold it to the readable one, values and gradients). Under ``compile_agent_models`` a
round's steps run as ``torch.compile`` graphs of :data:`MODEL_STEPS_PER_GRAPH` steps, each step's closed form
followed by Adam's update (:func:`closed_form_model_steps`); the eager loop of :func:`closed_form_model_step` and
``optimizer.step()`` is their reference and fallback.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch as th

from sb3_marl.common.simplex import EXP_FLOOR, SegmentedSimplex
from sb3_marl.common.stacked import StackedMLP


def agent_model_loss_and_grad(
    layout: SegmentedSimplex,
    logits: th.Tensor,
    targets: th.Tensor,
    entropy_coef: float,
    temperature: float,
    member_weights: th.Tensor,
) -> tuple[th.Tensor, th.Tensor]:
    """Eq 2.27 / 3.7 for every agent model g = (i, j) at once, ``L_g = -mean_b [log p_g(a_j | o_j) + lambda H(p_g)]``
    (``p_g``: the Gumbel-Softmax density of temperature ``T`` of agent i's model of j; ``a_j``, ``o_j`` as agent i
    observes them), and the gradient of ``sum_g member_weights_g L_g`` with respect to the logits in closed form.
    Per sub-space of ``k`` entries, with ``pi = softmax(z)`` and ``w = softmax(log pi - T log a_j)``::

        d log p / d z = 1 - k w          d H / d z = -pi (log pi + H)

    (the ``log_softmax`` term of the first drops out: ``sum(1 - k w) = 0``). Autograd's gradient of
    :meth:`AgentModels._agent_model_losses` is its reference (tested equal).

    :param layout: the models' action sub-spaces
    :param logits: stacked ``(G, B, D_max)``
    :param targets: the observed actions, concatenated ``(B, sum D_g)``
    :param member_weights: ``(G,)`` factor of each model's loss in the gradient
    :return: the losses ``(G,)`` and the gradient ``(G, B, D_max)``
    """
    log_prob, entropy, log_pi, w = layout.density_terms(logits, targets, temperature)
    losses = -layout.per_member(log_prob + entropy_coef * entropy).reshape(layout.n_members, -1).mean(1)
    # dL_g/dz = -(d log p/dz + lambda dH/dz) / B, per valid entry and weighted by its model's factor
    scale = layout.valid / log_prob[..., 0].numel() * member_weights[layout.member_of].unsqueeze(-1)
    pi = log_pi.clamp_min(EXP_FLOOR).exp()  # softmax(z), as the density's own exp (no underflow slow path)
    grad = (layout.sizes.unsqueeze(-1) * w - 1.0 + entropy_coef * pi * (log_pi + entropy.unsqueeze(-1))) * scale
    return losses, layout.ungather(grad)


def closed_form_model_step(
    models: StackedMLP,
    layout: SegmentedSimplex,
    model_obs: th.Tensor,
    targets: th.Tensor,
    entropy_coef: float,
    temperature: float,
    member_weights: th.Tensor,
) -> tuple[th.Tensor, th.Tensor, list[tuple[th.Tensor, th.Tensor]]]:
    """One agent-model step's losses (eq 2.27 / 3.7), logits and weight gradients in closed form, for every model
    at once: a pure function of its inputs (nothing stored), so that it can be compiled.

    :param models: the stacked agent models (ReLU)
    :param layout: their action sub-spaces
    :param model_obs: ``(pairs, B, obs_max)``: for model (i, j), agent j's observation in agent i's view
    :param targets: the observed actions of the modelled agents, concatenated
    :param member_weights: ``(pairs,)`` factor of each model's loss in the gradient
    """
    logits, inputs = models.forward_keeping_inputs(model_obs)
    losses, grad = agent_model_loss_and_grad(layout, logits, targets, entropy_coef, temperature, member_weights)
    return losses, logits, models.relu_grads(inputs, grad)


#: runs of at least this many env steps compile the agent-model rounds by default in the zoo: a long run pays the
#: compilation (seconds, once per process) back many times, a short one would not
COMPILE_MIN_TIMESTEPS = 300_000


def worth_compiling(total_timesteps: int) -> bool:
    """The zoo's rule for ``compile_agent_models`` where the hyperparameters do not say."""
    return int(total_timesteps) >= COMPILE_MIN_TIMESTEPS


#: agent-model steps per compiled graph: the steps of a graph share its fixed costs (call, guards, no optimizer
#: Python), and a longer graph compiles for longer (the choice measured: docs/benchmarks.md)
MODEL_STEPS_PER_GRAPH = 5

AdamState = tuple[th.Tensor, th.Tensor, th.Tensor]  # (exp_avg, exp_avg_sq, step) of one parameter


def adam_step_(
    params: list[th.Tensor],
    grads: list[th.Tensor],
    states: list[AdamState],
    lr: float,
    beta1: float,
    beta2: float,
    eps: float,
) -> None:
    """``torch.optim.Adam``'s update (no weight decay, no amsgrad, minimizing) written with tensor operations, in
    place on the parameters and their states, so that it compiles into the same graph as the gradients."""
    for param, grad, (exp_avg, exp_avg_sq, step) in zip(params, grads, states):
        step.add_(1)
        exp_avg.lerp_(grad, 1 - beta1)
        exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
        bias_correction1 = 1 - beta1**step
        bias_correction2_sqrt = (1 - beta2**step).sqrt()
        param.sub_(lr * (exp_avg / bias_correction1) / (exp_avg_sq.sqrt() / bias_correction2_sqrt + eps))


def closed_form_model_steps(
    models: StackedMLP,
    layout: SegmentedSimplex,
    model_obs: th.Tensor,
    targets: th.Tensor,
    entropy_coef: float,
    temperature: float,
    member_weights: th.Tensor,
    adam_states: list[AdamState],
    lr: float,
    betas: tuple[float, float],
    eps: float,
) -> tuple[th.Tensor, th.Tensor]:
    """``len(model_obs)`` successive agent-model steps, each :func:`closed_form_model_step` then Adam
    (:func:`adam_step_`), updating the models' weights and ``adam_states`` in place: what the eager loop of
    :func:`closed_form_model_step` and ``optimizer.step()`` does, as one function to compile.

    :param model_obs: ``(steps, pairs, B, obs_max)``: step k's :func:`closed_form_model_step` input
    :param targets: ``(steps, B, sum dims)``
    :param adam_states: of the models' parameters in ``weights[0], biases[0], weights[1], ...`` order
    :return: the last step's losses and logits
    """
    params = [p for layer in zip(models.weights, models.biases) for p in layer]
    for k in range(model_obs.shape[0]):
        losses, logits, grads = closed_form_model_step(
            models, layout, model_obs[k], targets[k], entropy_coef, temperature, member_weights
        )
        adam_step_(params, [g for layer in grads for g in layer], adam_states, lr, betas[0], betas[1], eps)
    return losses, logits


_compiled_model_steps: Callable[..., Any] | None = None


def compiled_model_steps() -> Callable[..., Any]:
    """:func:`closed_form_model_steps` through ``torch.compile`` (inductor), made once per process: every model of
    the same sizes reuses its graphs, so the compilation (seconds) is paid once, at the first round."""
    global _compiled_model_steps
    if _compiled_model_steps is None:
        _compiled_model_steps = th.compile(closed_form_model_steps, dynamic=False)
    return _compiled_model_steps


def adam_options_unsupported(optimizer: th.optim.Optimizer) -> str | None:
    """Why :func:`adam_step_` cannot stand in for ``optimizer.step()`` (``None`` where it can)."""
    if type(optimizer) is not th.optim.Adam:
        return f"the agent-model optimizer is {type(optimizer).__name__}, the compiled step writes out Adam's update"
    if len(optimizer.param_groups) != 1:
        return "the agent-model optimizer has several parameter groups"
    group = optimizer.param_groups[0]
    for option, plain in (("weight_decay", 0), ("amsgrad", False), ("maximize", False), ("differentiable", False)):
        if group.get(option, plain) != plain:
            return f"the agent-model optimizer's {option}={group[option]!r} (the compiled step: {option}={plain!r})"
    if isinstance(group["lr"], th.Tensor):
        return "the agent-model optimizer's learning rate is a tensor"
    return None


__all__ = [
    "COMPILE_MIN_TIMESTEPS",
    "MODEL_STEPS_PER_GRAPH",
    "adam_options_unsupported",
    "adam_step_",
    "agent_model_loss_and_grad",
    "closed_form_model_step",
    "closed_form_model_steps",
    "compiled_model_steps",
    "worth_compiling",
]
