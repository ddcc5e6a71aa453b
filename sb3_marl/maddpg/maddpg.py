"""MADDPG (Lowe et al. 2017; thesis §2.3.4, Algorithm 2) as an SB3 off-policy algorithm."""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.utils import polyak_update

from sb3_marl.common.buffers import MultiAgentReplayBuffer, MultiAgentSamples, episodes_for_transitions
from sb3_marl.common.off_policy import MultiAgentOffPolicyAlgorithm
from sb3_marl.maddpg.policies import MlpPolicy


class MADDPG(MultiAgentOffPolicyAlgorithm):
    """Multi-Agent DDPG with Gumbel-Softmax actors, centralized critics, an observation model of the other
    agents (thesis §3.1) and optional models of their policies (thesis §2.3.5).

    :param policy: ``"MlpPolicy"`` (alias ``"Mlp"``) or a policy class
    :param env: a task name (the zoo's VecEnv, see ``n_envs``), a PettingZoo ParallelEnv (one env copy), a
        :class:`~sb3_marl.envs.MultiAgentEnv` or a VecEnv of them
    :param learning_rate: actors' Adam learning rate
    :param critic_learning_rate: critics' Adam learning rate
    :param buffer_size: replay capacity in transitions
    :param learning_starts: env steps before the first update (default ``batch_size * 25``, openai/maddpg's rule)
    :param batch_size: transitions per update
    :param tau: Polyak rate of the target networks
    :param gamma: discount
    :param train_freq: env steps between two update rounds of all agents
    :param gradient_steps: updates per agent per round
    :param gumbel_temperature: temperature of the exploration samples
    :param actor_logit_reg: weight of ``mean(logits^2)`` in the actor loss
    :param max_grad_norm: gradient-norm clip of each network
    :param critic_inputs: ``"joint"`` (MADDPG) or ``"local"`` (independent DDPG, the thesis's baseline)
    :param other_obs_sigma: std of the Gaussian on the other agents' observations (thesis §3.1)
    :param other_act_tau: Gumbel-Softmax temperature on the other agents' actions (``None``: exact)
    :param use_agent_models: learn models of the other agents' policies and use them in the targets (eq 2.28)
    :param model_learning_rate: agent models' Adam learning rate
    :param model_gradient_steps: agent-model steps before every update
    :param model_batch_size: agent-model batch size
    :param model_window: agent models train on the most recent ``model_window`` transitions
    :param model_entropy_coef: entropy bonus of the agent-model loss (lambda of eq 2.27)
    :param thesis_code_compat: the thesis code's semantics instead of the thesis text's (docs/deviations.md)
    :param policy_kwargs: passed to the policy (``net_arch``, ``activation_fn``, ``box_noise_std``)
    :param n_envs: env copies of a task name given as ``env`` (default 32, the zoo's: the same VecEnv as
        ``make_vec_env(task, 32, seed=seed)``, batched where the task allows); other envs keep their own copies
    :param fast_cpu: when the model is set up, switch this process to the CPU settings training runs fastest with:
        torch flushes denormal floats to zero (:func:`~sb3_marl.common.utils.flush_denormals`; trained Rec-MADDPG
        rounds 1.75x faster) and glibc keeps freed memory (:func:`~sb3_marl.common.utils.keep_freed_memory`;
        Rec-MADDPG rounds 1.2x faster). Both change the whole process, not only this model; results change only
        below 1.2e-38. ``False`` leaves the process as it is
    :param stats_window_size: episodes in the rollout statistics
    :param tensorboard_log: TensorBoard log folder
    :param verbose: 0, 1 or 2
    :param seed: seed of all random generators
    :param device: torch device
    :param _init_setup_model: build the networks now
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy, "Mlp": MlpPolicy}
    replay_buffer: MultiAgentReplayBuffer

    def _buffer_episodes(self) -> int:
        # buffer_size counts transitions: enough rows for that many steps of full-length episodes.
        return episodes_for_transitions(self.buffer_size, self.max_episode_steps)

    def _sample_batch(self, batch_size: int) -> MultiAgentSamples:
        """Uniform transitions (eq 2.25: o, a, r, o' ~ U(R_i)); the thesis code: an episode uniformly, then a step."""
        if self.thesis_code_compat:
            return self.replay_buffer.sample_by_episode(batch_size)
        return self.replay_buffer.sample(batch_size)

    # -- the critic along a batch: feedforward here; RecMADDPG runs its recurrent critics along episodes -----
    # All agents at once: inputs and outputs carry the agents on their first axis (agent i's view).
    def _batch_mean(self, x: th.Tensor, batch: MultiAgentSamples, padding: str = "exclude") -> th.Tensor:
        """Per agent, the mean of ``x`` ``(n, ..., k)`` over the batch -> ``(n,)``. For padded episodes:
        ``"exclude"`` averages over valid steps only; the thesis code's losses average over all steps, with the
        padded values (``"include"``) or with them zeroed (``"zero"``)."""
        n = x.shape[0]
        if batch.mask is None or padding == "include":
            return x.reshape(n, -1).mean(1)
        if padding == "zero":
            return (x * batch.mask).reshape(n, -1).mean(1)
        return (x * batch.mask).reshape(n, -1).sum(1) / (batch.mask.sum() * x.shape[-1]).clamp_min(1.0)

    def _loss_padding(self, term: str) -> str:
        """How a loss term (``"critic"``, ``"actor_q"``, ``"actor_reg"``) treats padded steps: excluded, except
        under ``thesis_code_compat`` (the thesis code's MSE over all steps of the padded batch, its masked Q
        averaged over all steps, its logit regularizer unmasked)."""
        if not self.thesis_code_compat:
            return "exclude"
        return {"critic": "include", "actor_q": "zero", "actor_reg": "include"}[term]

    def _q(self, batch: MultiAgentSamples, inputs: th.Tensor) -> th.Tensor:
        """``Q_i(o, a)`` of the stored data in every agent's view (``inputs`` ``(n, ..., in)``) -> ``(n, ..., 1)``."""
        return self.policy.critics(inputs)

    def _q_next(self, batch: MultiAgentSamples, next_inputs: th.Tensor) -> th.Tensor:
        """``Q'_i(o', a')`` of the target critics for the critic inputs of the next steps."""
        return self.policy.critics_target(next_inputs)

    def _q_branch(self, batch: MultiAgentSamples, branch_inputs: th.Tensor) -> th.Tensor:
        """``Q_i`` with agent i's stored action replaced by its current policy's (the actor loss)."""
        return self.policy.critics(branch_inputs)

    def critic_targets(self, batch: MultiAgentSamples) -> th.Tensor:
        """``y_i = r_i + gamma (1 - terminated) Q'_i(o', a')`` for every agent i (eq 2.26 / 2.28; 3.3).

        :return: ``(n, ..., 1)``
        """
        policy = self.policy
        with th.no_grad():
            next_actions = self._target_actions(batch.next_obs)
            q_next = self._q_next(batch, policy.critic_inputs_all(batch.next_obs, next_actions))
            rewards = batch.rewards.movedim(-1, 0).unsqueeze(-1)  # each agent's own reward
            return rewards + self.gamma * (1.0 - batch.terminated) * q_next

    def critic_loss(self, batch: MultiAgentSamples) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """Eq 2.25 (3.4-3.5), summed over agents (each critic's gradient comes only from its own term).

        :return: the total, and per agent the loss and the mean Q ``(n,)``
        """
        targets = self.critic_targets(batch)
        q = self._q(batch, self.policy.critic_inputs_all(batch.obs, batch.actions))
        losses = self._batch_mean((q - targets) ** 2, batch, self._loss_padding("critic"))
        return losses.sum(), losses, self._batch_mean(q.detach(), batch)

    def actor_loss(self, batch: MultiAgentSamples) -> tuple[th.Tensor, th.Tensor]:
        """Eq 2.24 (3.6) as a loss: ``-Q_i(o, a_-i, mu_i(o_i)) + reg * mean(logits^2)``, a_-i from agent i's view."""
        policy = self.policy
        logits = policy.actors(policy.own_obs(batch.obs))
        branch = policy.with_own_actions(batch.actions, policy.joint_actions(logits))
        q = self._q_branch(batch, policy.critic_inputs_all(batch.obs, branch))
        losses = -self._batch_mean(q, batch, self._loss_padding("actor_q")) + self.actor_logit_reg * self._batch_mean(
            policy.logit_sq_mean(logits), batch, self._loss_padding("actor_reg")
        )
        return losses.sum(), losses

    def _critic_step(self, batch: MultiAgentSamples) -> dict[str, Any]:
        policy = self.policy
        total, losses, q_values = self.critic_loss(batch)
        policy.critic_optimizer.zero_grad()
        total.backward()
        self._clip(policy.critics)
        policy.critic_optimizer.step()
        return {"critic_loss": losses, "q_mean": q_values}

    def _actor_step(self, batch: MultiAgentSamples) -> dict[str, Any]:
        policy = self.policy
        # The actor loss differentiates through the critics but must not leave gradients in them; freezing
        # their parameters also skips computing those gradients (a third of the backward pass).
        policy.critics.requires_grad_(False)
        try:
            total, losses = self.actor_loss(batch)
            policy.actor_optimizer.zero_grad()
            total.backward()
        finally:
            policy.critics.requires_grad_(True)
        self._clip(policy.actors)
        policy.actor_optimizer.step()
        return {"actor_loss": losses}

    def _update(self, batch_size: int) -> dict[str, float]:
        batch = self._sample_batch(batch_size)
        # Algorithm 2/3 order: critic, then actor (the thesis code: actor first).
        if self.thesis_code_compat:
            results = {**self._actor_step(batch), **self._critic_step(batch)}
        else:
            results = {**self._critic_step(batch), **self._actor_step(batch)}
        policy = self.policy
        polyak_update(policy.critics.parameters(), policy.critics_target.parameters(), self.tau)
        polyak_update(policy.actors.parameters(), policy.actors_target.parameters(), self.tau)
        stats: dict[str, float] = {}
        for i, name in enumerate(self.agent_spec.names):
            stats[f"{name}/critic_loss"] = results["critic_loss"][i].item()
            stats[f"{name}/actor_loss"] = results["actor_loss"][i].item()
            stats[f"{name}/q_mean"] = results["q_mean"][i].item()
        return stats
