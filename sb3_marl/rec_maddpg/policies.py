"""Rec-MADDPG policies: recurrent critics with a learned initial state (thesis §3.2.2), feedforward actors (the
thesis) or recurrent ones (its future work, §5; :class:`RecurrentActorPolicy`). The networks are in
:mod:`sb3_marl.rec_maddpg.recurrent`, their LSTM cell in :mod:`sb3_marl.rec_maddpg.lstm`."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.type_aliases import PyTorchObs
from torch import nn

from sb3_marl.maddpg.policies import MADDPGPolicy
from sb3_marl.rec_maddpg.lstm import lstm_cell
from sb3_marl.rec_maddpg.recurrent import (
    RecurrentActors,
    RecurrentCritic,
    RecurrentCritics,
    RecurrentNet,
    StackedRecurrent,
)


class MlpLstmPolicy(MADDPGPolicy):
    """Per agent an actor and a recurrent centralized critic (:class:`RecurrentCritic`).

    The actors are MLPs ``mu_i(o_i)`` (the thesis); ``recurrent_actor=True`` builds :class:`RecurrentActorPolicy`,
    with LSTM actors (the thesis's future work).

    :param lstm_hidden_size: width of the critics' (and recurrent actors') input layer and LSTM
    :param recurrent_actor: LSTM actors instead of MLP actors (:class:`RecurrentActorPolicy`)
    :param recurrent_agent_models: agent models that read the modelled agent's observation history through an LSTM
        along the stored episode (trained on whole episodes, eq 2.27 at every step) instead of MLPs
    :param kwargs: :class:`~sb3_marl.maddpg.policies.MADDPGPolicy`'s (``net_arch`` gives the MLP actors' and the
        agent models' hidden layers)
    """

    def __new__(cls, *args: Any, recurrent_actor: bool = False, **kwargs: Any) -> MlpLstmPolicy:
        # recurrent_actor=True (policy_kwargs, as sb3-contrib's recurrent policies take theirs) builds the class of
        # its own, RecurrentActorPolicy, whatever class was asked for
        if recurrent_actor is True and cls is MlpLstmPolicy:
            cls = RecurrentActorPolicy
        return super().__new__(cls)

    def __init__(
        self,
        *args,
        lstm_hidden_size: int = 64,
        recurrent_actor: bool = False,
        recurrent_agent_models: bool = False,
        **kwargs,
    ) -> None:
        for name, value in (("recurrent_actor", recurrent_actor), ("recurrent_agent_models", recurrent_agent_models)):
            if not isinstance(value, bool):
                raise ValueError(f"{name} must be True or False, got {value!r}")
        if recurrent_actor is not isinstance(self, RecurrentActorPolicy):
            raise ValueError(f"{type(self).__name__} takes recurrent_actor={isinstance(self, RecurrentActorPolicy)}")
        self.lstm_hidden_size = lstm_hidden_size
        self.recurrent_actor = recurrent_actor
        self.recurrent_agent_models = recurrent_agent_models
        super().__init__(*args, **kwargs)

    def make_agent_models(self) -> nn.Module:
        """MLP agent models (the thesis), or with ``recurrent_agent_models`` LSTMs along i's view of ``o_j``'s history
        (the thesis's future work: :class:`RecurrentActors` of the modelled agents' sizes, one per model)."""
        if not self.recurrent_agent_models:
            return super().make_agent_models()
        spec = self.agent_spec
        obs, actions = (
            [spec.obs_dims[j] for _, j in self.model_pairs],
            [spec.action_dims[j] for _, j in self.model_pairs],
        )
        return RecurrentActors(obs, actions, self.lstm_hidden_size)

    def model_next_logits(self, obs_views: th.Tensor, next_obs_views: th.Tensor) -> th.Tensor:
        """Recurrent agent models: the state after i's view of ``o_j,1..t`` along the stored episode, then one step on
        ``o'_j,t`` (the next action ``a'_j,t+1`` of eq 3.3), for every t; the MLP models' otherwise."""
        if not self.recurrent_agent_models:
            return super().model_next_logits(obs_views, next_obs_views)
        return self.agent_models.next_step_logits(self.model_obs(obs_views), self.model_obs(next_obs_views))

    def make_critics(self) -> nn.ModuleList:
        # critic_inputs_all pads the agents' inputs to the largest: each critic reads that width (zeros beyond
        # its own input in "local" mode, where the padding columns get no gradient).
        width = max(self.critic_input_dim(i) for i in range(self.agent_spec.n_agents))
        return RecurrentCritics(
            [RecurrentCritic(width, self.lstm_hidden_size) for _ in range(self.agent_spec.n_agents)]
        )

    def critic_values(self, critic_inputs: th.Tensor) -> th.Tensor:
        """Every agent's ``Q_i`` along whole episodes ``(n, B, L, in)`` from its learned initial state (eq 3.4: each
        critic one ``nn.LSTM`` pass, with gradient) -> ``(n, B, L, 1)``."""
        return self.critics.from_initial_state(critic_inputs)

    def _get_constructor_parameters(self) -> dict:
        data = super()._get_constructor_parameters()
        data["lstm_hidden_size"] = self.lstm_hidden_size
        data["recurrent_actor"] = self.recurrent_actor
        data["recurrent_agent_models"] = self.recurrent_agent_models
        return data


class RecurrentActorPolicy(MlpLstmPolicy):
    """:class:`MlpLstmPolicy` with LSTM actors ``mu_i(o_{i,1..t})`` (:class:`RecurrentActors`, the thesis's future
    work): ``MlpLstmPolicy(..., recurrent_actor=True)`` builds it. The actors learn along the stored episodes from
    their learned initial state; acting, they carry a hidden state, and :meth:`predict` follows sb3-contrib's
    recurrent contract (``state`` in, next ``state`` out, reset where ``episode_start``)."""

    def __init__(self, *args, recurrent_actor: bool = True, **kwargs) -> None:
        super().__init__(*args, recurrent_actor=recurrent_actor, **kwargs)

    def make_actors(self) -> nn.Module:
        spec = self.agent_spec
        return RecurrentActors(spec.obs_dims, spec.action_dims, self.lstm_hidden_size)

    # -- learning along the stored episodes -------------------------------------------------------------------
    def actor_logits(self, obs_views: th.Tensor) -> th.Tensor:
        """``mu_i(o_{i,1..t})`` along the stored episodes ``(n, B, L, joint_obs)`` from the learned initial state,
        with gradient through the whole episode (no stored, stale hidden state)."""
        return self.actors.sequence(self.own_obs(obs_views))

    def target_actor_logits(
        self, obs_views: th.Tensor, next_obs_views: th.Tensor, every_view: bool = False
    ) -> th.Tensor:
        """The target actors' state after ``o_1..o_t`` of the stored episode, then one step on ``o'_t``, for every t
        (the next action of eq 3.3)."""
        select = self.all_views_obs if every_view else self.own_obs
        return self.actors_target.next_step_logits(select(obs_views), select(next_obs_views))

    # -- acting on the history ------------------------------------------------------------------------------
    @property
    def actor_state_shape(self) -> tuple[int, int]:
        """``(n_agents, H)``: a state is ``(h, c)``, each ``(n_agents, n_envs, H)`` (sb3-contrib's ``(layers, n_envs,
        H)`` with one LSTM per agent)."""
        return self.agent_spec.n_agents, self.lstm_hidden_size

    def _actor_state(
        self, state: tuple[np.ndarray, np.ndarray] | None, episode_start: np.ndarray | None, n_envs: int
    ) -> tuple[th.Tensor, th.Tensor]:
        """The actors' state before this step: the learned initial state where there is none or an episode starts."""
        h0, c0 = self.actors.initial_state(n_envs)
        if state is None:
            return h0, c0
        n, hidden = self.actor_state_shape
        expected = (n, n_envs, hidden)
        if not (isinstance(state, (tuple, list)) and len(state) == 2) or any(np.shape(s) != expected for s in state):
            got = [np.shape(s) for s in state] if isinstance(state, (tuple, list)) else type(state).__name__
            raise ValueError(f"state must be (h, c), each of shape {expected} (agents, envs, hidden), got {got}")
        h, c = (th.as_tensor(np.asarray(s), dtype=th.float32, device=self.device) for s in state)
        if episode_start is not None:
            start = th.as_tensor(np.asarray(episode_start, dtype=bool).reshape(1, -1, 1), device=self.device)
            if start.shape[1] != n_envs:
                raise ValueError(f"episode_start must hold one flag per env ({n_envs}), got {np.shape(episode_start)}")
            h, c = th.where(start, h0, h), th.where(start, c0, c)
        return h, c

    def recurrent_step(
        self,
        observation: dict[str, np.ndarray],
        state: tuple[np.ndarray, np.ndarray] | None,
        episode_start: np.ndarray | None,
        explore: bool,
    ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray], bool]:
        """One step of the recurrent actors for numpy observations: the joint actions ``(n_envs, joint_action)``
        (Gumbel-Softmax samples when ``explore``, else softmax probabilities), the next state, and whether the
        observation was a batch."""
        obs_tensor, vectorized = self.obs_to_tensor(observation)
        joint = self.joint_obs_tensor(obs_tensor)
        h, c = self._actor_state(state, episode_start, joint.shape[0])
        with th.no_grad():
            stacked = self.own_obs(joint.unsqueeze(0).expand(self.agent_spec.n_agents, *joint.shape))
            logits, h, c = self.actors.step(stacked, h, c)
            actions = self.joint_actions(logits, explore=explore)
        return actions.cpu().numpy(), (h.cpu().numpy(), c.cpu().numpy()), vectorized

    def predict(
        self,
        observation: dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """sb3-contrib's recurrent ``predict``: ``state`` (``None``: the learned initial state)
        and ``episode_start`` (reset those envs to it) in, the actions and the next state out."""
        self.set_training_mode(False)
        actions, next_state, vectorized = self.recurrent_step(observation, state, episode_start, not deterministic)
        space = self.action_space
        actions = np.clip(actions.reshape((-1, *space.shape)), space.low, space.high)
        return (actions if vectorized else actions.squeeze(axis=0)), next_state

    def explore(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        # without a state: the first step of an episode (the algorithm's collection carries the state)
        return self.recurrent_step(observation, None, None, explore=True)[0]

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        # without a state: the first step of an episode (predict() carries the state from step to step)
        joint = self.joint_obs_tensor(observation)
        h, c = self.actors.initial_state(joint.shape[0])
        stacked = self.own_obs(joint.unsqueeze(0).expand(self.agent_spec.n_agents, *joint.shape))
        return self.joint_actions(self.actors.step(stacked, h, c)[0], explore=not deterministic)


__all__ = [
    "MlpLstmPolicy",
    "RecurrentActorPolicy",
    "RecurrentActors",
    "RecurrentCritic",
    "RecurrentNet",
    "StackedRecurrent",
    "lstm_cell",
]
