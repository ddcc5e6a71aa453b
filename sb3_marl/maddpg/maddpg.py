"""MADDPG (Lowe et al. 2017; thesis §2.3.4, Algorithm 2) as an SB3 off-policy algorithm."""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.utils import polyak_update

from sb3_marl.common.buffers import MultiAgentReplayBuffer, MultiAgentSamples, episodes_for_transitions
from sb3_marl.common.off_policy import MultiAgentOffPolicyAlgorithm
from sb3_marl.maddpg.policies import MlpPolicy


def masked_mean(x: th.Tensor, mask: th.Tensor) -> th.Tensor:
    """Mean of ``x`` ``(B, L, k)`` over the valid steps only (padded steps weigh nothing)."""
    return (x * mask).sum() / (mask.sum() * x.shape[-1]).clamp_min(1.0)


class MADDPG(MultiAgentOffPolicyAlgorithm):
    """Multi-Agent DDPG with Gumbel-Softmax actors, centralized critics, an observation model of the other
    agents (thesis §3.1) and optional models of their policies (thesis §2.3.5).

    :param policy: ``"MlpPolicy"`` (alias ``"Mlp"``) or a policy class
    :param env: a task name, a PettingZoo ParallelEnv, a :class:`~sb3_marl.envs.MultiAgentEnv` or a VecEnv of them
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
        """Uniform transitions (eq 2.25: o, a, r, o' ~ U(R_i))."""
        return self.replay_buffer.sample(batch_size)

    # -- the critic along a batch: feedforward here; RecMADDPG runs its recurrent critic along episodes ------
    def _batch_mean(self, x: th.Tensor, batch: MultiAgentSamples) -> th.Tensor:
        """Mean over the batch (over valid steps only for padded episodes)."""
        return x.mean() if batch.mask is None else masked_mean(x, batch.mask)

    def _q(self, i: int, batch: MultiAgentSamples) -> th.Tensor:
        """``Q_i(o, a)`` of the stored data in agent i's view."""
        policy = self.policy
        return policy.critics[i](policy.critic_input(i, batch.obs[i], batch.actions[i]))

    def _q_next(self, i: int, batch: MultiAgentSamples, next_input: th.Tensor) -> th.Tensor:
        """``Q'_i(o', a')`` of the target critic for the critic inputs of the next steps."""
        return self.policy.critics_target[i](next_input)

    def _q_branch(self, i: int, batch: MultiAgentSamples, branch_input: th.Tensor) -> th.Tensor:
        """``Q_i`` with agent i's stored action replaced by its current policy's (the actor loss)."""
        return self.policy.critics[i](branch_input)

    def critic_targets(self, batch: MultiAgentSamples) -> th.Tensor:
        """``y_i = r_i + gamma (1 - terminated) Q'_i(o', a')`` for every agent i (eq 2.26 / 2.28; 3.3)."""
        policy = self.policy
        with th.no_grad():
            targets = []
            for i in range(self.agent_spec.n_agents):
                next_actions = self._target_actions(i, batch.next_obs[i])
                q_next = self._q_next(i, batch, policy.critic_input(i, batch.next_obs[i], next_actions))
                targets.append(batch.rewards[..., i : i + 1] + self.gamma * (1.0 - batch.terminated) * q_next)
            return th.stack(targets)

    def critic_loss(self, batch: MultiAgentSamples) -> tuple[th.Tensor, list[th.Tensor], list[th.Tensor]]:
        """Eq 2.25 (3.4-3.5), summed over agents (each critic's gradient comes only from its own term)."""
        targets = self.critic_targets(batch)
        losses, q_values = [], []
        for i in range(self.agent_spec.n_agents):
            q = self._q(i, batch)
            losses.append(self._batch_mean((q - targets[i]) ** 2, batch))
            q_values.append(self._batch_mean(q.detach(), batch))
        return th.stack(losses).sum(), losses, q_values

    def actor_loss(self, batch: MultiAgentSamples) -> tuple[th.Tensor, list[th.Tensor]]:
        """Eq 2.24 (3.6) as a loss: ``-Q_i(o, a_-i, mu_i(o_i)) + reg * mean(logits^2)``, a_-i from agent i's view."""
        policy = self.policy
        losses = []
        for i in range(self.agent_spec.n_agents):
            logits = policy.actors[i](batch.obs[i][..., policy.obs_slices[i]])
            actions = batch.actions[i].clone()
            actions[..., policy.act_slices[i]] = policy.to_action(i, logits)
            q = self._q_branch(i, batch, policy.critic_input(i, batch.obs[i], actions))
            losses.append(-self._batch_mean(q, batch) + self.actor_logit_reg * self._batch_mean(logits**2, batch))
        return th.stack(losses).sum(), losses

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
        total, losses = self.actor_loss(batch)
        policy.actor_optimizer.zero_grad()
        policy.critic_optimizer.zero_grad()
        total.backward()
        self._clip(policy.actors)
        policy.actor_optimizer.step()
        policy.critic_optimizer.zero_grad()  # the actor loss must not leave gradients in the critics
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
            stats[f"{name}/q_mean"] = results["q_mean"][i].mean().item()
        return stats
