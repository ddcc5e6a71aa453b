"""Models of the other agents' policies (thesis §2.3.5, Algorithm 4 TRAINMODELS, eq 2.27 / 3.7).

Agent i keeps a model of every other agent j's policy, trained to maximise the log density of j's action as agent i
observes it (with the action noise of the observation model), plus an entropy bonus; the critic targets then use
the models instead of the other agents' target actors (eq 2.28, :meth:`sb3_marl.MADDPG._target_actions`).

Eq 2.27 is written twice: :func:`agent_model_loss`, the readable equation for one model (through autograd; the path
of Box agents and of other activations than ReLU), and its fast twin in :mod:`sb3_marl.maddpg.agent_model_steps`
(every model at once, gradients in closed form, Adam written out, rounds compiled), tested equal to it.
:meth:`AgentModels._choose_model_round` picks a round's function once, when the model is set up.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np
import torch as th

from sb3_marl.common.buffers import MultiAgentSamples, batch_of, split_batches
from sb3_marl.common.distributions import (
    argmax_agreement_split,
    categorical_entropy_split,
    categorical_kl_split,
    relaxed_log_prob_split,
)
from sb3_marl.envs.agents import BOX
from sb3_marl.maddpg import agent_model_steps as fast

#: what a round returns: the last step's batch, its losses ``(pairs,)`` and logits ``(pairs, B, act_max)``
RoundResult = tuple[MultiAgentSamples, th.Tensor, th.Tensor]


def agent_model_loss(
    logits: th.Tensor, a_obs: th.Tensor, split: Sequence[int], temperature: float, entropy_coef: float
) -> th.Tensor:
    """Eq 2.27 / 3.7 for agent i's model of agent j, ``L(phi_i^j) = -E_b[log mu_hat_i^j(a_j | o_j) + lambda
    H(mu_hat_i^j(o_j))]``: ``mu_hat`` the Gumbel-Softmax density of temperature ``T`` over j's action sub-spaces
    (their product: the log densities summed), ``a_j`` and ``o_j`` as agent i observes them, ``H`` the entropy of the
    categorical distribution it relaxes.

    :param logits: the model's logits ``mu_hat_i^j(o_j)`` ``(B, D_j)``
    :param a_obs: the observed actions ``(B, D_j)``, points of j's simplices
    :param split: j's action sub-spaces
    :return: the loss (a scalar)
    """
    log_mu_hat = relaxed_log_prob_split(logits, a_obs, split, temperature=temperature)
    entropy = categorical_entropy_split(logits, split)
    return -(log_mu_hat.mean() + entropy_coef * entropy.mean())


class AgentModels:
    """Algorithm 4 for :class:`~sb3_marl.MADDPG` (a mixin: it reads the algorithm's policy, replay buffer and
    ``model_*`` hyperparameters)."""

    def _model_pairs(self) -> list[tuple[int, int]]:
        """The agent models (i, j) that learn (the semantics' choice)."""
        return self.semantics.model_pairs(self.agent_spec.n_agents)

    def _sample_model_round(self) -> MultiAgentSamples:
        """The ``model_gradient_steps`` batches of a round, drawn before its first step, as one batch (batch k:
        entries ``k * model_batch_size`` on)."""
        return self.semantics.sample_model_round(
            self.replay_buffer, self.model_gradient_steps, self.model_batch_size, self.model_window
        )

    def _sample_model_batches(self) -> list[MultiAgentSamples]:
        """:meth:`_sample_model_round` cut into its batches (each with its own storage, as one draw's)."""
        return split_batches(self._sample_model_round(), self.model_gradient_steps)

    @property
    def _model_temperature(self) -> float:
        """Temperature of the agent-model density (the semantics' choice)."""
        return self.semantics.model_temperature(self.gumbel_temperature)

    def _model_loss_scale(self, j: int) -> float:
        """Factor of the loss of a model of agent j (the semantics' choice)."""
        return self.semantics.model_loss_scale(self.agent_spec, j)

    def _model_loss_scales(self) -> th.Tensor:
        """:meth:`_model_loss_scale` of every agent model ``(pairs,)``."""
        scales = [self._model_loss_scale(j) for _, j in self.policy.model_pairs]
        return th.tensor(scales, dtype=th.float32, device=self.device)

    # -- eq 2.27, readable: one model at a time through autograd ------------------------------------------------
    def _agent_model_loss(
        self, i: int, j: int, obs_view: th.Tensor, act_view: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor]:
        """:func:`agent_model_loss` of agent i's model of agent j on agent i's view of a batch, scaled as the semantics
        say; Box agents' models are trained by squared error (a Gaussian likelihood with fixed std). Also its
        logits."""
        policy, spec = self.policy, self.agent_spec
        logits = policy.agent_model(i, j)(obs_view[:, policy.obs_slices[j]])
        target = act_view[:, policy.act_slices[j]]
        if spec.action_kinds[j] == BOX:
            return ((policy.box_action(j, logits) - target) ** 2).sum(-1).mean(), logits
        loss = agent_model_loss(logits, target, spec.action_splits[j], self._model_temperature, self.model_entropy_coef)
        return loss * self._model_loss_scale(j), logits

    def _agent_model_losses(self, batch: MultiAgentSamples) -> tuple[th.Tensor, th.Tensor]:
        """:meth:`_agent_model_loss` of every agent model (i, j) from agent i's view of the batch.

        :return: the losses ``(pairs,)`` in ``policy.model_pairs`` order and the logits ``(pairs, B, act_max)``
        """
        policy = self.policy
        losses, logits = zip(
            *(self._agent_model_loss(i, j, batch.obs[i], batch.actions[i]) for i, j in policy.model_pairs)
        )
        width = max(lg.shape[-1] for lg in logits)
        return th.stack(losses), th.stack([th.nn.functional.pad(lg, (0, width - lg.shape[-1])) for lg in logits])

    # -- eq 2.27, fast: every model at once in closed form ---------------------------------------------------------
    def _agent_model_grads(
        self, batch: MultiAgentSamples, trained: th.Tensor, scales: th.Tensor | None = None
    ) -> tuple[th.Tensor, th.Tensor]:
        """:meth:`_agent_model_losses` with the gradient of ``sum(trained * losses)`` computed in closed form
        (:func:`~sb3_marl.maddpg.agent_model_steps.closed_form_model_step`) and stored in the models' ``.grad``.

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
            losses, logits, grads = fast.closed_form_model_step(policy.agent_models, layout, *inputs, *args)
        policy.agent_models.set_grads(grads)
        return losses * scales, logits

    # -- the round: chosen once ------------------------------------------------------------------------------
    def _choose_model_round(self) -> None:
        """The one place that picks how a round of agent-model steps runs (:attr:`_model_round`): compiled graphs
        (:meth:`_compiled_round`, asked for with ``compile_agent_models``), the eager closed form
        (:meth:`_closed_form_round`; every modelled action a simplex and ReLU networks) or autograd
        (:meth:`_autograd_round`: any actions and activations). Where compiling was asked for and cannot be, it says
        why (once) and runs the best eager round."""
        policy = self.policy
        models = policy.agent_models
        if policy.recurrent_agent_models:  # along episodes, through autograd (no closed form of the LSTM's)
            self._model_round = self._recurrent_round
            if getattr(self, "compile_agent_models", False):
                self._run_eagerly("recurrent agent models train through autograd along episodes")
            return
        closed_form = models is not None and policy.all_simplex and isinstance(models.activation, th.nn.ReLU)
        self._model_round = self._closed_form_round if closed_form else self._autograd_round
        if not (getattr(self, "compile_agent_models", False) and models is not None):
            return
        if self.device.type != "cpu":
            reason = f"the step compiles on the CPU only (device {self.device})"
        elif not closed_form:
            reason = "only the closed-form step (every action a simplex, ReLU networks) compiles"
        elif (unsupported := fast.adam_options_unsupported(policy.model_optimizer)) is not None:
            reason = unsupported
        elif callable(self.model_learning_rate):
            reason = "the agent models' learning rate is a schedule (the compiled step takes a constant)"
        else:
            self._model_round = self._compiled_round
            return
        self._run_eagerly(reason)

    def _autograd_round(self, trained: th.Tensor, scales: th.Tensor) -> RoundResult:
        """The round's steps through autograd and torch's Adam, one step at a time."""
        for batch in self._sample_model_batches():
            losses, logits = self._agent_model_losses(batch)
            self.policy.model_optimizer.zero_grad()
            (losses * trained).sum().backward()
            self.policy.model_optimizer.step()
        return batch, losses, logits

    def _recurrent_agent_model_losses(self, batch: MultiAgentSamples) -> tuple[th.Tensor, th.Tensor]:
        """Recurrent agent models (Rec-MADDPG's ``recurrent_agent_models``): :func:`agent_model_loss` at every step of
        whole episodes, each model reading i's view of ``o_j`` along the episode from its learned initial state;
        averaged over the valid steps, scaled as the semantics say.

        :return: the losses ``(pairs,)`` and the logits ``(pairs, B, L, act_max)``
        """
        policy, spec = self.policy, self.agent_spec
        logits = policy.agent_models.sequence(policy.model_obs(batch.obs))  # (pairs, B, L, act_max), with gradient
        valid = batch.mask[..., 0]  # (B, L)
        losses = []
        for k, (i, j) in enumerate(policy.model_pairs):
            split, dims = spec.action_splits[j], spec.action_dims[j]
            z, a_obs = logits[k, ..., :dims], batch.actions[i][..., policy.act_slices[j]]
            # eq 2.27 per step (the mean of agent_model_loss over one step is that step's term), then over valid steps
            log_mu_hat = relaxed_log_prob_split(z, a_obs, split, temperature=self._model_temperature)
            per_step = -(log_mu_hat + self.model_entropy_coef * categorical_entropy_split(z, split))
            losses.append((per_step * valid).sum() / valid.sum().clamp_min(1.0) * self._model_loss_scale(j))
        return th.stack(losses), logits

    def _recurrent_round(self, trained: th.Tensor, scales: th.Tensor) -> RoundResult:
        """The round's steps for recurrent agent models: whole recent episodes, autograd and torch's Adam."""
        for _ in range(self.model_gradient_steps):
            batch = self.replay_buffer.sample_recent_episodes(self.model_batch_size, self.model_window)
            losses, logits = self._recurrent_agent_model_losses(batch)
            self.policy.model_optimizer.zero_grad()
            (losses * trained).sum().backward()
            self.policy.model_optimizer.step()
        return batch, losses, logits

    def _closed_form_round(self, trained: th.Tensor, scales: th.Tensor) -> RoundResult:
        """The round's steps in closed form and torch's Adam, one step at a time (eager)."""
        for batch in self._sample_model_batches():
            losses, logits = self._agent_model_grads(batch, trained, scales)
            self.policy.model_optimizer.step()
        return batch, losses, logits

    def _adam_state(self, param: th.Tensor) -> fast.AdamState:
        """The model optimizer's state of ``param`` for :func:`~sb3_marl.maddpg.agent_model_steps.adam_step_`,
        created as Adam creates it at its first step where it has none yet."""
        state = self.policy.model_optimizer.state[param]
        if not state:
            state["step"] = th.zeros((), dtype=th.float32, device=param.device)
            state["exp_avg"] = th.zeros_like(param, memory_format=th.preserve_format)
            state["exp_avg_sq"] = th.zeros_like(param, memory_format=th.preserve_format)
        return state["exp_avg"], state["exp_avg_sq"], state["step"]

    def _compiled_round(self, trained: th.Tensor, scales: th.Tensor) -> RoundResult:
        """The round's ``model_gradient_steps`` steps as :func:`~sb3_marl.maddpg.agent_model_steps.compiled_model_steps`
        graphs of :data:`~sb3_marl.maddpg.agent_model_steps.MODEL_STEPS_PER_GRAPH` steps, on the draws of
        :meth:`_sample_model_batches`. Where a graph does not compile, the round goes on eagerly from its first
        step (and so do the later rounds)."""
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
        for start in range(0, steps, fast.MODEL_STEPS_PER_GRAPH):
            part = slice(start, start + fast.MODEL_STEPS_PER_GRAPH)
            try:
                with th.no_grad():
                    step = fast.compiled_model_steps()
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
        """Give up compiling the agent-model round, and say why (once): the eager closed form runs from here on."""
        self._compile_fallback = reason
        if self._model_round == self._compiled_round:
            self._model_round = self._closed_form_round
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
        # Members outside `pairs` (the thesis code's first_model_only) get zero gradients: Adam leaves them untouched.
        trained = th.tensor([pair in pairs for pair in policy.model_pairs], dtype=th.float32, device=self.device)
        batch, losses, logits = self._model_round(trained, self._model_loss_scales())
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
                if spec.action_kinds[j] != BOX and not (policy.recurrent_actor or policy.recurrent_agent_models):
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
