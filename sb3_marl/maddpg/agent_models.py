"""Models of the other agents' policies (thesis §2.3.5, Algorithm 4 TRAINMODELS, eq 2.27 / 3.7).

Agent i keeps a model of every other agent j's policy, trained to maximise the log density of j's action as agent i
observes it (with the action noise of the observation model), plus an entropy bonus; the critic targets then use
the models instead of the other agents' target actors (eq 2.28, :meth:`sb3_marl.MADDPG._target_actions`).

Eq 2.27 is written three times, each the reference of the next and all tested equal:
:meth:`AgentModels._agent_model_loss` (one model, readable; the path of Box agents),
:meth:`AgentModels._agent_model_losses` (all models in one stacked pass, autograd) and
:meth:`AgentModels._agent_model_grads` (the same losses with their gradients in closed form, which the 20 small
steps of a round run fastest with). :meth:`AgentModels._train_agent_models` picks the closed form where it holds
(every modelled action a simplex, ReLU networks) and autograd otherwise. Under ``compile_agent_models`` the round's
steps run as compiled graphs of :data:`MODEL_STEPS_PER_GRAPH` steps each, every step's closed form followed by
``torch.optim.Adam``'s update written out (:func:`closed_form_model_steps`, :func:`compiled_model_steps`); the eager
loop of :func:`closed_form_model_step` and ``optimizer.step()`` is their reference and fallback.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th

from sb3_marl.common.buffers import MultiAgentSamples, batch_of
from sb3_marl.common.distributions import (
    argmax_agreement_split,
    categorical_entropy_split,
    categorical_kl_split,
    relaxed_log_prob_split,
)
from sb3_marl.common.stacked import EXP_FLOOR, SegmentedSimplex, StackedMLP
from sb3_marl.envs.agents import BOX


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


class AgentModels:
    """Algorithm 4 for :class:`~sb3_marl.MADDPG` (a mixin: it reads the algorithm's policy, replay buffer and
    ``model_*`` hyperparameters)."""

    def _model_pairs(self) -> list[tuple[int, int]]:
        """The agent models (i, j) that learn (the semantics' choice)."""
        return self.semantics.model_pairs(self.agent_spec.n_agents)

    def _sample_model_batch(self) -> MultiAgentSamples:
        """Recent transitions, each agent's view (agent-model training), as the semantics draw them."""
        return self.semantics.sample_model_batch(self.replay_buffer, self.model_batch_size, self.model_window)

    def _sample_model_batches(self) -> list[MultiAgentSamples]:
        """The ``model_gradient_steps`` batches of a round, drawn before its first step."""
        return self.semantics.sample_model_batches(
            self.replay_buffer, self.model_gradient_steps, self.model_batch_size, self.model_window
        )

    @property
    def _model_temperature(self) -> float:
        """Temperature of the agent-model density (the semantics' choice)."""
        return self.semantics.model_temperature(self.gumbel_temperature)

    def _model_loss_scale(self, j: int) -> float:
        """Factor of the loss of a model of agent j (the semantics' choice)."""
        return self.semantics.model_loss_scale(self.agent_spec, j)

    def _agent_model_loss(
        self, i: int, j: int, obs_view: th.Tensor, act_view: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor]:
        """Eq 2.27 / 3.7: ``-log p(a_obs | o_obs) - coef * H`` of agent i's model of agent j; also its logits.
        (One model at a time: the reference for :meth:`_agent_model_losses`, and the path of Box agents.)"""
        policy, spec = self.policy, self.agent_spec
        logits = policy.agent_model(i, j)(obs_view[:, policy.obs_slices[j]])
        target = act_view[:, policy.act_slices[j]]
        if spec.action_kinds[j] == BOX:
            # A Gaussian likelihood with a fixed std: the negative log-likelihood is the squared error.
            return ((policy.box_action(j, logits) - target) ** 2).sum(-1).mean(), logits
        split = spec.action_splits[j]
        nll = -relaxed_log_prob_split(logits, target, split, temperature=self._model_temperature).mean()
        entropy = categorical_entropy_split(logits, split).mean()
        return (nll - self.model_entropy_coef * entropy) * self._model_loss_scale(j), logits

    def _agent_model_losses(self, batch: MultiAgentSamples) -> tuple[th.Tensor, th.Tensor]:
        """Eq 2.27 / 3.7 for every agent model (i, j) at once, from agent i's view of the batch.

        :return: the losses ``(pairs,)`` in ``policy.model_pairs`` order and the logits ``(pairs, B, act_max)``
        """
        policy = self.policy
        if not policy.all_simplex:
            losses, logits = zip(
                *(self._agent_model_loss(i, j, batch.obs[i], batch.actions[i]) for i, j in policy.model_pairs)
            )
            width = max(lg.shape[-1] for lg in logits)
            return th.stack(losses), th.stack([th.nn.functional.pad(lg, (0, width - lg.shape[-1])) for lg in logits])
        layout = policy.model_layout.to(batch.obs.device)
        logits = policy.agent_models(policy.model_obs(batch.obs))
        targets = policy.model_targets(batch.actions)
        log_prob, entropy = layout.log_prob_and_entropy(logits, targets, temperature=self._model_temperature)
        per_member = layout.per_member(log_prob + self.model_entropy_coef * entropy)  # (pairs, B)
        return -per_member.mean(1) * self._model_loss_scales(), logits

    def _model_loss_scales(self) -> th.Tensor:
        """:meth:`_model_loss_scale` of every agent model ``(pairs,)``."""
        scales = [self._model_loss_scale(j) for _, j in self.policy.model_pairs]
        return th.tensor(scales, dtype=th.float32, device=self.device)

    def _agent_model_grads(
        self, batch: MultiAgentSamples, trained: th.Tensor, scales: th.Tensor | None = None
    ) -> tuple[th.Tensor, th.Tensor]:
        """:meth:`_agent_model_losses` with the gradient of ``sum(trained * losses)`` computed in closed form and
        stored in the models' ``.grad`` (equal to autograd's; tested): the 20 small steps of a round are bound by
        autograd's per-operation cost, not by arithmetic (docs/performance.md).

        :param trained: ``(pairs,)`` 1 for the models that learn, 0 for the others
        :param scales: :meth:`_model_loss_scales` (computed here when not given)
        :return: as :meth:`_agent_model_losses`
        """
        policy = self.policy
        layout = policy.model_layout.to(batch.obs.device)
        scales = self._model_loss_scales() if scales is None else scales
        with th.no_grad():
            inputs = (policy.model_obs(batch.obs), policy.model_targets(batch.actions))
            args = (self.model_entropy_coef, self._model_temperature, trained * scales)
            losses, logits, grads = closed_form_model_step(policy.agent_models, layout, *inputs, *args)
        policy.agent_models.set_grads(grads)
        return losses * scales, logits

    def _choose_model_step(self) -> None:
        """The one place that picks how the agent-model steps run (:attr:`_model_step`): ``"compiled"`` (rounds of
        :func:`compiled_model_steps` graphs, asked for with ``compile_agent_models``), ``"closed_form"`` (eager
        :meth:`_agent_model_grads`, then torch's Adam; every modelled action a simplex and ReLU networks) or
        ``"autograd"`` (:meth:`_agent_model_losses` and backward: any actions and activations). Where compiling was
        asked for and cannot be, it says why (once) and runs the best eager step."""
        policy = self.policy
        models = policy.agent_models
        closed_form = models is not None and policy.all_simplex and isinstance(models.activation, th.nn.ReLU)
        self._model_step = "closed_form" if closed_form else "autograd"
        if not (getattr(self, "compile_agent_models", False) and models is not None):
            return
        if self.device.type != "cpu":
            reason = f"the step compiles on the CPU only (device {self.device})"
        elif not closed_form:
            reason = "only the closed-form step (every action a simplex, ReLU networks) compiles"
        elif (unsupported := adam_options_unsupported(policy.model_optimizer)) is not None:
            reason = unsupported
        elif callable(self.model_learning_rate):
            reason = "the agent models' learning rate is a schedule (the compiled step takes a constant)"
        else:
            self._model_step = "compiled"
            return
        self._run_eagerly(reason)

    def _compiles_model_steps(self) -> bool:
        """Whether the rounds run as compiled graphs (``compile_agent_models``, no fallback yet)."""
        return self._model_step == "compiled"

    def _sample_model_round(self) -> MultiAgentSamples:
        """:meth:`_sample_model_batches` as one batch (batch k: entries ``k * model_batch_size`` on)."""
        return self.semantics.sample_model_round(
            self.replay_buffer, self.model_gradient_steps, self.model_batch_size, self.model_window
        )

    def _adam_state(self, param: th.Tensor) -> AdamState:
        """The model optimizer's state of ``param`` for :func:`adam_step_`, created as Adam creates it at its first
        step where it has none yet."""
        state = self.policy.model_optimizer.state[param]
        if not state:
            state["step"] = th.zeros((), dtype=th.float32, device=param.device)
            state["exp_avg"] = th.zeros_like(param, memory_format=th.preserve_format)
            state["exp_avg_sq"] = th.zeros_like(param, memory_format=th.preserve_format)
        return state["exp_avg"], state["exp_avg_sq"], state["step"]

    def _compiled_model_round(
        self, trained: th.Tensor, scales: th.Tensor
    ) -> tuple[MultiAgentSamples, th.Tensor, th.Tensor]:
        """The round's ``model_gradient_steps`` steps as :func:`compiled_model_steps` graphs of
        :data:`MODEL_STEPS_PER_GRAPH` steps, on the draws of :meth:`_sample_model_batches`. Where a graph does not
        compile, the round goes on eagerly from its first step (and so do the later rounds).

        :return: the last step's batch, losses and logits (as :meth:`_agent_model_grads`)
        """
        policy, optimizer = self.policy, self.policy.model_optimizer
        models, steps, size = policy.agent_models, self.model_gradient_steps, self.model_batch_size
        whole = self._sample_model_round()
        with th.no_grad():
            model_obs = policy.model_obs(whole.obs)  # (pairs, steps * B, obs_max) -> (steps, pairs, B, obs_max)
            model_obs = model_obs.reshape(len(model_obs), steps, size, -1).movedim(1, 0).contiguous()
            targets = policy.model_targets(whole.actions).reshape(steps, size, -1)
        group = optimizer.param_groups[0]
        states = [self._adam_state(p) for layer in zip(models.weights, models.biases) for p in layer]
        adam = (states, group["lr"], group["betas"], group["eps"])
        args = (self.model_entropy_coef, self._model_temperature, trained * scales, *adam)
        for start in range(0, steps, MODEL_STEPS_PER_GRAPH):
            part = slice(start, start + MODEL_STEPS_PER_GRAPH)
            try:
                with th.no_grad():
                    step = compiled_model_steps()
                    losses, logits = step(models, policy.model_layout, model_obs[part], targets[part], *args)
            except Exception as err:  # noqa: BLE001 (compilation failed: no C++ compiler, unsupported platform, ...)
                self._run_eagerly(f"torch.compile failed ({type(err).__name__}: {str(err).strip().splitlines()[0]})")
                for k in range(start, steps):
                    batch = batch_of(whole, k, steps)
                    losses, logits = self._agent_model_grads(batch, trained, scales)
                    optimizer.step()
                return batch, losses, logits
        return batch_of(whole, steps - 1, steps), losses * scales, logits

    def _run_eagerly(self, reason: str) -> None:
        """Give up compiling the agent-model step, and say why (once): the eager closed form runs from here on."""
        self._compile_fallback = reason
        if self._model_step == "compiled":
            self._model_step = "closed_form"
        warnings.warn(
            f"compile_agent_models: {reason}; the agent models run eagerly (the same results to float rounding, "
            "slower)",
            stacklevel=3,
        )

    def _train_agent_models(self) -> None:
        """Algorithm 4 (TRAINMODELS): ``model_gradient_steps`` Adam steps on recent transitions of each view, all
        agent models in one batched pass per step."""
        policy = self.policy
        pairs = self._model_pairs()
        if policy.model_optimizer is None or not pairs or self.model_gradient_steps == 0:
            return
        # Members outside `pairs` (thesis_code_compat) get zero gradients: Adam leaves them untouched.
        trained = th.tensor([pair in pairs for pair in policy.model_pairs], dtype=th.float32, device=self.device)
        scales = self._model_loss_scales()  # once a round, not once a step
        if self._model_step == "compiled":
            batch, losses, logits = self._compiled_model_round(trained, scales)
        else:  # one step at a time, torch's optimizer
            for batch in self._sample_model_batches():
                if self._model_step == "closed_form":
                    losses, logits = self._agent_model_grads(batch, trained, scales)
                else:
                    losses, logits = self._agent_model_losses(batch)
                    policy.model_optimizer.zero_grad()
                    (losses * trained).sum().backward()
                policy.model_optimizer.step()
        # the statistics only feed the logs: kept for the next dump (:meth:`_agent_model_stats`), not computed here
        self._last_model_step = (batch, losses.detach(), logits.detach(), pairs)

    def _agent_model_stats(self) -> dict[str, float]:
        """Statistics of the last agent-model step, computed when the logs are written (once per dump, not every
        round): each model's loss and, for simplex actions, the KL divergence and argmax agreement between the
        true policy at the true observation (its current actor) and the model at the observed one."""
        last = getattr(self, "_last_model_step", None)
        if last is None:
            return {}
        batch, losses, logits, pairs = last
        policy, spec = self.policy, self.agent_spec
        stats: dict[str, float] = {}
        with th.no_grad():
            for k, (i, j) in enumerate(policy.model_pairs):
                if (i, j) not in pairs:
                    continue
                name_i, name_j = spec.names[i], spec.names[j]
                stats[f"{name_i}/model_{name_j}/loss"] = losses[k].item()
                # recurrent actors: the true policy needs j's history, which a transition batch lacks
                if spec.action_kinds[j] != BOX and not policy.recurrent_actor:
                    split, dim = spec.action_splits[j], spec.action_dims[j]
                    true_logits = policy.actors[j](batch.obs[j][:, policy.obs_slices[j]])
                    stats[f"{name_i}/model_{name_j}/kl"] = (
                        categorical_kl_split(true_logits, logits[k, :, :dim], split).mean().item()
                    )
                    stats[f"{name_i}/model_{name_j}/argmax_agreement"] = argmax_agreement_split(
                        true_logits, logits[k, :, :dim], split
                    ).item()
        for i, name in enumerate(spec.names):
            own = [(i, j) for (a, j) in pairs if a == i]
            if own:
                stats[f"{name}/model_loss"] = float(
                    np.mean([stats[f"{name}/model_{spec.names[j]}/loss"] for _, j in own])
                )
                kls = [stats.get(f"{name}/model_{spec.names[j]}/kl") for _, j in own]
                kls = [k for k in kls if k is not None]
                if kls:
                    stats[f"{name}/model_kl"] = float(np.mean(kls))
        return stats
