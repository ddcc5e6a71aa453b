"""Rec-MADDPG (thesis §3.2, Algorithm 3): MADDPG with recurrent critics trained on whole episodes.

It differs from :class:`~sb3_marl.MADDPG` only where the method does: the replay is sampled by episodes and the
critic and actor losses run the recurrent critic along them (eq 3.3-3.6). Everything else (observation model,
agent models, the update round, frequencies in env steps, saving) is MADDPG's.

With ``policy_kwargs=dict(recurrent_actor=True)`` the actors are recurrent too (the thesis's future work, §5): each
acts on its own observation history, carried through the episode while collecting; the actor loss runs every
actor along the stored episodes from its learned initial state (backpropagation through the whole episode, so no
hidden state is ever stale), and the target actors run along them to give the next actions of eq 3.3.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np
import torch as th
from stable_baselines3.common.policies import BasePolicy

from sb3_marl.common.buffers import MultiAgentSamples
from sb3_marl.maddpg import thesis_code
from sb3_marl.maddpg.maddpg import MADDPG
from sb3_marl.rec_maddpg.policies import MlpLstmPolicy, StackedRecurrent


class RecMADDPG(MADDPG):
    """Recurrent MADDPG. Same parameters as :class:`~sb3_marl.MADDPG`, with the thesis's defaults for it:

    :param policy: ``"MlpLstmPolicy"`` (alias ``"MlpLstm"``) or a policy class
    :param env: a task name (the zoo's VecEnv, see ``n_envs``), a PettingZoo ParallelEnv, a MultiAgentEnv or a VecEnv
    :param buffer_size: replay capacity in **episodes** (thesis: 50,000)
    :param batch_size: **episodes** per update (thesis: 256)
    :param use_agent_models: models of the other agents in the targets (Algorithm 3 uses them; default on)
    :param thesis_code_compat: the thesis code's losses (target critic rerun from h0 over the next steps; critic
        rerun with the substituted actions and detached states for the actor loss; actor before critic) and its
        noise semantics (docs/deviations.md)
    :param kwargs: every other :class:`~sb3_marl.MADDPG` argument
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpLstmPolicy": MlpLstmPolicy, "MlpLstm": MlpLstmPolicy}

    def __init__(
        self,
        policy: str | type[MlpLstmPolicy],
        env: Any,
        buffer_size: int = 50_000,
        batch_size: int = 256,
        use_agent_models: bool = True,
        **kwargs: Any,
    ) -> None:
        recurrent_actor = (kwargs.get("policy_kwargs") or {}).get("recurrent_actor", False)
        if recurrent_actor and kwargs.get("thesis_code_compat", False):
            raise ValueError(
                "recurrent_actor=True cannot run with thesis_code_compat=True: the thesis code has no recurrent actors"
            )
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
        """Uniform whole episodes (eq 3.2), zero-padded with a mask (to the longest of the batch; the thesis code:
        to the full episode length, whose padded steps its losses count)."""
        if self.thesis_code_compat:
            return thesis_code.sample_episodes(self.replay_buffer, batch_size)
        return self.replay_buffer.sample_episodes(batch_size)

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

    def _actor_logits(self, batch: MultiAgentSamples) -> th.Tensor:
        """Recurrent actors: ``mu_i(o_{i,1..t})`` along the stored episodes from the learned initial state, with
        gradient through the whole episode (no stored, stale hidden state)."""
        if not self.policy.recurrent_actor:
            return super()._actor_logits(batch)
        return self.policy.actors.sequence(self.policy.own_obs(batch.obs))

    def _target_actor_logits(
        self, batch: MultiAgentSamples, actor_inputs: Callable[[th.Tensor], th.Tensor]
    ) -> th.Tensor:
        """Recurrent target actors: the state after ``o_1..o_t`` of the stored episode, then one step on ``o'_t``
        for every t (the next action of eq 3.3)."""
        if not self.policy.recurrent_actor:
            return super()._target_actor_logits(batch, actor_inputs)
        return self.policy.actors_target.next_step_logits(actor_inputs(batch.obs), actor_inputs(batch.next_obs))

    # -- the recurrent critics ------------------------------------------------------------------------------------
    def _q_stored(self, batch: MultiAgentSamples, inputs: th.Tensor) -> th.Tensor:
        """Eq 3.4: Q along the stored episodes from the learned initial state (one LSTM pass with gradient)."""
        return th.stack([critic.sequence(x)[0] for critic, x in zip(self.policy.critics, inputs)])

    def _target_q_next(self, batch: MultiAgentSamples, next_inputs: th.Tensor) -> th.Tensor:
        """Eq 3.3. Default: the target critic's state ``h_t`` is carried along the real episode (o_1..o_t with the
        stored actions), then one step with ``(o_{t+1}, a'_{t+1})`` is branched off it for all (b, t) at once.
        ``thesis_code_compat``: the target critic is rerun from h0 over the sequence of next steps only."""
        critics = self.policy.critics_target
        if self.thesis_code_compat:
            return thesis_code.target_q_next(critics, next_inputs)
        # one batched pass over all agents: the states along the stored episodes, then the branched steps
        stacked = StackedRecurrent(critics)
        h_all, c_all = stacked.states(self.policy.critic_inputs_all(batch.obs, batch.actions))
        return stacked.step(next_inputs, h_all[:, :, 1:], c_all[:, :, 1:])

    def _q_own_action(self, batch: MultiAgentSamples, branch_inputs: th.Tensor) -> th.Tensor:
        """Eq 3.6. Default: one step branched from the critic's real-episode state ``h_{t-1}`` for all (b, t) at
        once. ``thesis_code_compat``: the critic is rerun along the episode with ``a_i := mu_i(o_s)`` at every step,
        its states detached between steps."""
        critics = self.policy.critics
        if self.thesis_code_compat:
            return thesis_code.q_own_action(critics, branch_inputs)
        stacked = StackedRecurrent(critics)
        h_all, c_all = stacked.states(self.policy.critic_inputs_all(batch.obs, batch.actions))
        return stacked.step(branch_inputs, h_all[:, :, :-1], c_all[:, :, :-1])
