"""Rec-MADDPG (thesis §3.2, Algorithm 3): MADDPG with recurrent critics trained on whole episodes.

It differs from :class:`~sb3_marl.MADDPG` only where the method does: the replay is sampled by episodes and the
critic and actor losses run the recurrent critic along them (eq 3.3-3.6). Everything else (observation model,
agent models, the update round, frequencies in env steps, saving) is MADDPG's; the thesis text's and the thesis
code's choices of its own (the recurrent branches of eq 3.3 and 3.6, the episode padding) are in
:mod:`sb3_marl.rec_maddpg.semantics`.

With ``policy_kwargs=dict(recurrent_actor=True)`` the actors are recurrent too (the thesis's future work, §5): each
acts on its own observation history, carried through the episode while collecting; the actor loss runs every
actor along the stored episodes from its learned initial state (backpropagation through the whole episode, so no
hidden state is ever stale), and the target actors run along them to give the next actions of eq 3.3.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch as th
from stable_baselines3.common.policies import BasePolicy

from sb3_marl.common.buffers import MultiAgentSamples
from sb3_marl.maddpg.maddpg import MADDPG
from sb3_marl.rec_maddpg.policies import MlpLstmPolicy
from sb3_marl.rec_maddpg.semantics import RecThesisSemantics


class RecMADDPG(MADDPG):
    """Recurrent MADDPG. Same parameters as :class:`~sb3_marl.MADDPG`, with the thesis's defaults for it:

    :param policy: ``"MlpLstmPolicy"`` (alias ``"MlpLstm"``) or a policy class
    :param env: a task name (the zoo's VecEnv, see ``n_envs``), a PettingZoo ParallelEnv, a MultiAgentEnv or a VecEnv
    :param buffer_size: replay capacity in **episodes** (thesis: 50,000)
    :param batch_size: **episodes** per update (thesis: 256)
    :param use_agent_models: models of the other agents in the targets (Algorithm 3 uses them; default on)
    :param thesis_code_compat: the thesis code's items (docs/deviations.md), as MADDPG's plus Rec-MADDPG's own:
        ``target_from_h0`` (target critic rerun from h0 over the next steps), ``actor_rerun_detached`` (critic rerun
        with the substituted actions and detached states for the actor loss) and ``loss_padding``; ``True`` all
    :param kwargs: every other :class:`~sb3_marl.MADDPG` argument
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpLstmPolicy": MlpLstmPolicy, "MlpLstm": MlpLstmPolicy}
    semantics_class: ClassVar[type[RecThesisSemantics]] = RecThesisSemantics
    semantics: RecThesisSemantics

    def __init__(
        self,
        policy: str | type[MlpLstmPolicy],
        env: Any,
        buffer_size: int = 50_000,
        batch_size: int = 256,
        use_agent_models: bool = True,
        **kwargs: Any,
    ) -> None:
        # the semantics refuse what they cannot run with (the whole thesis code has no recurrent actors)
        self.make_semantics(kwargs.get("thesis_code_compat", False)).check_policy_kwargs(kwargs.get("policy_kwargs"))
        #: the recurrent actors' state while collecting, ``(h, c)`` each ``(n_agents, n_envs, H)`` (saved with the
        #: model, so that a resumed run continues its episodes); None: the learned initial state
        self._actor_state: tuple[np.ndarray, np.ndarray] | None = None
        super().__init__(
            policy, env, buffer_size=buffer_size, batch_size=batch_size, use_agent_models=use_agent_models, **kwargs
        )

    def _buffer_episodes(self) -> int:
        """Rows of the replay storage: ``buffer_size`` counts episodes."""
        return self.buffer_size

    def _sample_batch(self, batch_size: int) -> MultiAgentSamples:
        """Whole episodes (eq 3.2), zero-padded with a mask, as the semantics draw them."""
        return self.semantics.sample_episodes(self.replay_buffer, batch_size)

    # -- recurrent actors ---------------------------------------------------------------------------------------
    def _sample_action(self, learning_starts: int, action_noise: Any = None, n_envs: int = 1):
        """MADDPG's exploration; recurrent actors act on their state, carried from step to step and reset to the
        learned initial state where an episode starts."""
        if not self.policy.recurrent_actor:
            return super()._sample_action(learning_starts, action_noise, n_envs)
        self.policy.set_training_mode(False)
        state = self._actor_state
        if state is not None and state[0].shape[1] != n_envs:  # another env was set
            state = None
        action, self._actor_state, _ = self.policy.recurrent_step(
            self._last_obs, state, self._last_episode_starts, explore=True
        )
        action = action.reshape(n_envs, -1).astype(np.float32)
        return action, action

    def _store_transition(
        self,
        replay_buffer: Any,
        buffer_action: np.ndarray,
        new_obs: dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        # the envs reset themselves where done: those copies start a new episode at the next step
        self._last_episode_starts = np.asarray(dones, dtype=bool).copy()

    # -- the update: Algorithm 3, all agents at once along whole episodes ------------------------------------
    def critic_targets(self, batch: MultiAgentSamples, stored_inputs: th.Tensor | None = None) -> th.Tensor:
        """Eq 3.3: ``y_t = r_t + gamma (1 - d_t) Q'_i(o_{t+1}, a', h_t)`` for every step t of the episodes and every
        agent i, in agent i's view; ``h_t`` the target critic's state after the stored steps ``1..t``.

        :param stored_inputs: each critic's input of the stored steps (built here when not given)
        :return: ``(n, B, L, 1)``
        """
        policy = self.policy
        if stored_inputs is None:
            stored_inputs = policy.critic_inputs_all(batch.obs, batch.actions)
        with th.no_grad():
            next_actions = self._target_actions(batch)  # a' (eq 3.3): mu'_i, and i's models of the others
            next_inputs = policy.critic_inputs_all(batch.next_obs, next_actions)
            q_next = self.semantics.target_q_next(policy.critics_target, stored_inputs, next_inputs)
            rewards = batch.rewards.movedim(-1, 0).unsqueeze(-1)  # r_t of each agent
            return rewards + self.gamma * (1.0 - batch.terminated) * q_next

    def critic_loss(self, batch: MultiAgentSamples) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """Eq 3.4-3.5: ``mean (y_t - Q_i(o_t, a_t, h_{t-1}))^2`` over the valid steps of the episodes, ``Q_i`` run
        along each stored episode from its learned initial state (one LSTM pass with gradient); summed over agents.

        :return: the total, and per agent the loss and the mean Q ``(n,)``
        """
        policy = self.policy
        stored_inputs = policy.critic_inputs_all(batch.obs, batch.actions)  # (o_t, a_t) in agent i's view
        targets = self.critic_targets(batch, stored_inputs)
        q = policy.critic_values(stored_inputs)  # Q_i(o_t, a_t, h_{t-1}) along each stored episode
        losses = self._batch_mean((q - targets) ** 2, batch, "critic")
        return losses.sum(), losses, self._batch_mean(q.detach(), batch)

    def actor_loss(self, batch: MultiAgentSamples) -> tuple[th.Tensor, th.Tensor]:
        """Eq 3.6 as a loss: ``-Q_i(o_t, mu_i(o_t), a_-i,t, h_{t-1}) + reg * mean(logits^2)`` at every valid step,
        ``h_{t-1}`` the critic's state along the stored episode, ``a_-i`` from agent i's view.

        :return: the total and per agent the loss ``(n,)``
        """
        policy = self.policy
        logits = policy.actor_logits(batch.obs)  # mu_i(o_t) (recurrent actors: mu_i(o_1..o_t)), with gradient
        own_replaced = policy.with_own_actions(batch.actions, policy.joint_actions(logits))
        stored_inputs = policy.critic_inputs_all(batch.obs, batch.actions)
        branch_inputs = policy.critic_inputs_all(batch.obs, own_replaced)
        q = self.semantics.q_own_action(policy.critics, stored_inputs, branch_inputs)  # Q_i(.., mu_i(o_t), .., h_{t-1})
        regularizer = policy.logit_sq_mean(logits)
        losses = -self._batch_mean(q, batch, "actor_q") + self.actor_logit_reg * self._batch_mean(
            regularizer, batch, "actor_reg"
        )
        return losses.sum(), losses
