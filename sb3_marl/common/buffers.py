"""Replay storage of joint transitions with every agent's own noisy view of the others (replay views R_i).

The exact joint data is stored once. When the observation model is active, each agent's draws of the other
agents' observations (noise, float16) and actions (the observed, resampled vectors, float16) are drawn once
when a step is stored, next observations included (thesis §3.1), so one agent always sees the same
noisy version of a stored step. A 1M-transition ``spread`` buffer with both noises takes about 1.55 GB.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.buffers import BaseBuffer

from sb3_marl.common.agents import AgentSpec
from sb3_marl.common.observation_model import OtherAgentsObservationModel


class MultiAgentSamples(NamedTuple):
    """A batch of transitions as seen by every agent.

    ``obs[i]`` is agent i's view of the joint observation ``(batch, joint_obs_dim)``: its own part exact, the
    others' through its observation model; the same for ``next_obs`` and ``actions``.
    """

    obs: th.Tensor  # (n_agents, batch, joint_obs_dim)
    actions: th.Tensor  # (n_agents, batch, joint_action_dim)
    next_obs: th.Tensor  # (n_agents, batch, joint_obs_dim)
    rewards: th.Tensor  # (batch, n_agents): each agent's own reward
    terminated: th.Tensor  # (batch, 1): 1 only on success, never on the time limit


class MultiAgentReplayBuffer(BaseBuffer):
    """FIFO replay of joint transitions, ``buffer_size`` transitions in all (over every env copy).

    :param buffer_size: capacity in transitions
    :param agent_spec: the agents
    :param observation_model: the other-agent observation model of every agent's view
    :param device: torch device of the samples
    :param n_envs: number of env copies adding at once
    :param seed: seed of the generator of the stored noise and of the sampling
    :param redraw_noise: the thesis code's semantics: observation noise redrawn at every sample on the current
        observations only (next observations exact), action noise too; nothing is stored
    """

    def __init__(
        self,
        buffer_size: int,
        agent_spec: AgentSpec,
        observation_model: OtherAgentsObservationModel,
        device: th.device | str = "cpu",
        n_envs: int = 1,
        seed: int | None = None,
        redraw_noise: bool = False,
    ) -> None:
        # BaseBuffer's spaces are unused: the layout comes from the agent spec.
        self.buffer_size = int(buffer_size)
        if self.buffer_size < n_envs:
            raise ValueError(f"buffer_size ({buffer_size}) must be at least n_envs ({n_envs})")
        self.spec = agent_spec
        self.model = observation_model
        self.device = th.device(device) if isinstance(device, str) and device != "auto" else th.device("cpu")
        self.n_envs = n_envs
        self.redraw_noise = redraw_noise
        self.pos = 0
        self.full = False
        self.n_added = 0
        self.rng = np.random.default_rng(seed)
        n, jo, ja = agent_spec.n_agents, agent_spec.joint_obs_dim, agent_spec.joint_action_dim
        self.observations = np.zeros((self.buffer_size, jo), dtype=np.float32)
        self.next_observations = np.zeros((self.buffer_size, jo), dtype=np.float32)
        self.actions = np.zeros((self.buffer_size, ja), dtype=np.float32)
        self.rewards = np.zeros((self.buffer_size, n), dtype=np.float32)
        self.terminated = np.zeros((self.buffer_size,), dtype=np.float32)
        store = observation_model.active and not redraw_noise
        self.stores_obs_noise = store and observation_model.obs_noise
        self.stores_act_noise = store and observation_model.act_noise
        self.obs_noise = (
            [np.zeros((self.buffer_size, len(idx)), dtype=np.float16) for idx in observation_model.others_obs_idx]
            if self.stores_obs_noise
            else None
        )
        self.next_obs_noise = (
            [np.zeros((self.buffer_size, len(idx)), dtype=np.float16) for idx in observation_model.others_obs_idx]
            if self.stores_obs_noise
            else None
        )
        self.observed_actions = (
            [np.zeros((self.buffer_size, len(idx)), dtype=np.float16) for idx in observation_model.others_act_idx]
            if self.stores_act_noise
            else None
        )

    # -- storing ---------------------------------------------------------------------------------------
    def size(self) -> int:
        return self.buffer_size if self.full else self.pos

    def reset(self) -> None:
        self.pos, self.full, self.n_added = 0, False, 0

    def nbytes(self) -> int:
        arrays = [self.observations, self.next_observations, self.actions, self.rewards, self.terminated]
        for group in (self.obs_noise, self.next_obs_noise, self.observed_actions):
            arrays.extend(group or [])
        return int(sum(a.nbytes for a in arrays))

    def joint_obs(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([np.asarray(obs[name], dtype=np.float32) for name in self.spec.names], axis=-1)

    def add(
        self,
        obs: dict[str, np.ndarray],
        next_obs: dict[str, np.ndarray],
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """Store one vector step: ``n_envs`` transitions (SB3's ``ReplayBuffer.add`` signature)."""
        joint_obs = self.joint_obs(obs).reshape(self.n_envs, -1)
        joint_next = self.joint_obs(next_obs).reshape(self.n_envs, -1)
        action = np.asarray(action, dtype=np.float32).reshape(self.n_envs, -1)
        agent_rewards = np.stack(
            [
                np.asarray(info.get("agent_rewards", np.full(self.spec.n_agents, r)), dtype=np.float32)
                for info, r in zip(infos, np.asarray(reward).reshape(-1))
            ]
        )
        # Bootstrapping is cut only on termination (success), never on the time limit.
        timeouts = np.array([info.get("TimeLimit.truncated", False) for info in infos], dtype=bool)
        terminated = np.asarray(done, dtype=bool).reshape(-1) & ~timeouts

        rows = (self.pos + np.arange(self.n_envs)) % self.buffer_size
        self.observations[rows] = joint_obs
        self.next_observations[rows] = joint_next
        self.actions[rows] = action
        self.rewards[rows] = agent_rewards
        self.terminated[rows] = terminated
        for i in range(self.spec.n_agents):
            if self.stores_obs_noise:
                self.obs_noise[i][rows] = self.model.others_obs_noise(self.rng, self.n_envs, i)
                self.next_obs_noise[i][rows] = self.model.others_obs_noise(self.rng, self.n_envs, i)
            if self.stores_act_noise:
                self.observed_actions[i][rows] = self.model.observed_others_actions(self.rng, action, i)
        self.n_added += self.n_envs
        new_pos = self.pos + self.n_envs
        if new_pos >= self.buffer_size:
            self.full = True
        self.pos = new_pos % self.buffer_size

    # -- sampling --------------------------------------------------------------------------------------
    def sample(self, batch_size: int, env: Any = None) -> MultiAgentSamples:
        """Uniform transitions (with replacement), each agent's view."""
        upper = self.size()
        if upper == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        return self._views(self.rng.integers(0, upper, size=batch_size))

    def recent_indices(self, batch_size: int, window: int) -> np.ndarray:
        """Indices of transitions drawn uniformly from the most recent ``window`` stored ones."""
        size = self.size()
        window = min(int(window), size)
        back = self.rng.integers(1, window + 1, size=batch_size)
        return (self.pos - back) % self.buffer_size

    def sample_recent(self, batch_size: int, window: int) -> MultiAgentSamples:
        """Transitions from the most recent ``window`` ones (agent-model training, Algorithm 4)."""
        return self._views(self.recent_indices(batch_size, window))

    def _views(self, idx: np.ndarray) -> MultiAgentSamples:
        n = self.spec.n_agents
        obs = np.repeat(self.observations[idx][None], n, axis=0)
        next_obs = np.repeat(self.next_observations[idx][None], n, axis=0)
        actions = np.repeat(self.actions[idx][None], n, axis=0)
        model = self.model
        for i in range(n):
            o_idx, a_idx = model.others_obs_idx[i], model.others_act_idx[i]
            if self.stores_obs_noise:
                obs[i][:, o_idx] += self.obs_noise[i][idx].astype(np.float32)
                next_obs[i][:, o_idx] += self.next_obs_noise[i][idx].astype(np.float32)
            elif self.redraw_noise and model.obs_noise:
                obs[i][:, o_idx] += model.others_obs_noise(self.rng, len(idx), i).astype(np.float32)
            if self.stores_act_noise:
                actions[i][:, a_idx] = self.observed_actions[i][idx].astype(np.float32)
            elif self.redraw_noise and model.act_noise:
                actions[i][:, a_idx] = model.observed_others_actions(self.rng, actions[i], i).astype(np.float32)
        return MultiAgentSamples(
            obs=self.to_torch(obs),
            actions=self.to_torch(actions),
            next_obs=self.to_torch(next_obs),
            rewards=self.to_torch(self.rewards[idx]),
            terminated=self.to_torch(self.terminated[idx][:, None]),
        )

    def _get_samples(self, batch_inds: np.ndarray, env: Any = None) -> MultiAgentSamples:
        return self._views(batch_inds)
