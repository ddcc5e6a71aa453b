"""Episodic replay storage (thesis §3.2.1) with every agent's own noisy view of the others (replay views R_i).

Transitions are stored along (episode, time) axes, zero-padded to the maximum episode length; episodes are
evicted first-in first-out. One storage serves both algorithms: uniform transitions (MADDPG), uniform whole
episodes (Rec-MADDPG) and transitions from the most recent ``p`` steps (agent models, Algorithm 4).

Observations are stored once per step: ``obs[e, t]`` is the observation at step ``t`` of episode ``e`` and
``obs[e, length]`` the final next observation, so the next observation of step ``t`` is ``obs[e, t + 1]``. When
the observation model is active, each agent's draws of the other agents' observations (noise, float16) and
actions (the observed, resampled vectors, float16) are drawn once when a step is stored (thesis §3.1), so an
agent always sees the same noisy version of a step, as observation of one transition and as next observation
of the one before.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.buffers import BaseBuffer

from sb3_marl.common.observation_model import OtherAgentsObservationModel
from sb3_marl.envs.agents import AgentSpec


class MultiAgentSamples(NamedTuple):
    """Transitions (MADDPG) or whole episodes (Rec-MADDPG) as seen by every agent.

    ``obs[i]`` is agent i's view of the joint observation: its own part exact, the others' through its
    observation model; the same for ``next_obs`` and ``actions``. Transitions: ``(n, B, dim)``; episodes:
    ``(n, B, L, dim)`` with ``mask`` ``(B, L)`` (1 on valid steps, 0 on padding).
    """

    obs: th.Tensor
    actions: th.Tensor
    next_obs: th.Tensor
    rewards: th.Tensor  # (B, n) or (B, L, n): each agent's own reward
    terminated: th.Tensor  # (B, 1) or (B, L, 1): 1 only on success, never on the time limit
    mask: th.Tensor | None = None  # (B, L, 1) for episodes


def batch_of(whole: MultiAgentSamples, k: int, n_batches: int) -> MultiAgentSamples:
    """Batch ``k`` of transitions ``whole`` cut into ``n_batches`` equal successive batches, a copy with its own
    storage (as one draw's: the same memory alignment, so the same float results)."""
    size = whole.rewards.shape[0] // n_batches

    def cut(x: th.Tensor, dim: int) -> th.Tensor:
        return x.narrow(dim, k * size, size).clone()

    return MultiAgentSamples(
        obs=cut(whole.obs, 1),
        actions=cut(whole.actions, 1),
        next_obs=cut(whole.next_obs, 1),
        rewards=cut(whole.rewards, 0),
        terminated=cut(whole.terminated, 0),
    )


def split_batches(whole: MultiAgentSamples, n_batches: int) -> list[MultiAgentSamples]:
    """Every :func:`batch_of` ``whole``."""
    return [batch_of(whole, k, n_batches) for k in range(n_batches)]


def join_batches(batches: list[MultiAgentSamples]) -> MultiAgentSamples:
    """Transitions one after the other in one batch (the inverse of :func:`split_batches`)."""
    return MultiAgentSamples(
        obs=th.cat([b.obs for b in batches], dim=1),
        actions=th.cat([b.actions for b in batches], dim=1),
        next_obs=th.cat([b.next_obs for b in batches], dim=1),
        rewards=th.cat([b.rewards for b in batches]),
        terminated=th.cat([b.terminated for b in batches]),
    )


class NoiseDraws:
    """When the observation model's noise is drawn (thesis §3.1): once, when a step is stored, the next observation
    included (the thesis text; this class), or anew at every sample (:class:`FreshNoiseDraws`). The buffer calls it
    where it stores a step and where it builds each agent's view; the draws are the buffer's arrays."""

    def allocate(self, buffer: MultiAgentReplayBuffer) -> None:
        """The arrays of the stored draws (float16, one per viewer), where the model has noise of that kind."""
        model, e, t = buffer.model, buffer.n_episodes, buffer.max_episode_steps
        buffer.obs_noise = (
            [np.zeros((e, t + 1, len(idx)), dtype=np.float16) for idx in model.others_obs_idx]
            if model.obs_noise
            else None
        )
        buffer.observed_actions = (
            [np.zeros((e, t, len(idx)), dtype=np.float16) for idx in model.others_act_idx] if model.act_noise else None
        )

    def store(
        self, buffer: MultiAgentReplayBuffer, rows: np.ndarray, steps: np.ndarray, starts: np.ndarray, action: Any
    ) -> None:
        """Draw the noise of the steps just stored: the first observations of new episodes, the next observations,
        the observed actions (in this order: the generator's draws)."""
        if buffer.obs_noise is not None:
            if starts.any():
                buffer.draw_obs_noise(rows[starts], steps[starts])
            buffer.draw_obs_noise(rows, steps + 1)
        if buffer.observed_actions is not None:
            for i in range(buffer.spec.n_agents):
                buffer.observed_actions[i][rows, steps] = buffer.model.observed_others_actions(buffer.rng, action, i)

    def store_episode(self, buffer: MultiAgentReplayBuffer, row: int, steps: int, actions: np.ndarray) -> None:
        """Draw the noise of a whole episode written into ``row`` at once (:meth:`MultiAgentReplayBuffer.
        write_episode`): its observations, then each viewer's observed actions."""
        if buffer.obs_noise is not None:
            buffer.draw_obs_noise(np.full(steps + 1, row), np.arange(steps + 1))
        if buffer.observed_actions is not None:
            for i in range(buffer.spec.n_agents):
                buffer.observed_actions[i][row, :steps] = buffer.model.observed_others_actions(buffer.rng, actions, i)

    def transition_overlays(
        self, buffer: MultiAgentReplayBuffer, obs: np.ndarray, actions: np.ndarray, rows: np.ndarray, steps: np.ndarray
    ) -> tuple[list, list, list]:
        """Per viewer, the noise on the others' entries of the observations and next observations, and the observed
        actions, of the transitions at (row, step): the stored draws (None where there is no noise)."""
        return (
            buffer.stored(buffer.obs_noise, rows, steps),
            buffer.stored(buffer.obs_noise, rows, steps + 1),
            buffer.stored(buffer.observed_actions, rows, steps),
        )

    def episode_overlays(
        self, buffer: MultiAgentReplayBuffer, all_obs: np.ndarray, actions: np.ndarray, rows: np.ndarray, length: int
    ) -> tuple[list, list]:
        """Per viewer, the noise of the observations ``o_1..o_{L+1}`` of whole episodes (one draw each, seen as
        observation and as next observation) and the observed actions."""
        n = buffer.spec.n_agents
        noise = [a[rows, : length + 1].astype(np.float32) for a in buffer.obs_noise] if buffer.obs_noise else [None] * n
        observed = buffer.observed_actions
        return noise, [a[rows, :length].astype(np.float32) for a in observed] if observed else [None] * n

    def episode_views(
        self, buffer: MultiAgentReplayBuffer, all_obs: th.Tensor, noise: list, length: int
    ) -> tuple[th.Tensor, th.Tensor]:
        """Each agent's view of the episodes' observations and next observations: one view of ``o_1..o_{L+1}``."""
        views = buffer.views(all_obs, noise, buffer.model.obs_slices, add=True)
        return views[:, :, :length], views[:, :, 1:]

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"

    def __eq__(self, other: object) -> bool:  # no state: one draws object is as good as another of its kind
        return type(self) is type(other)

    def __hash__(self) -> int:
        return hash(type(self))


class FreshNoiseDraws(NoiseDraws):
    """The thesis code's draws (item ``redraw_noise``): nothing stored; at every sample, new noise on the current
    observations and new observed actions, the next observations exact."""

    def allocate(self, buffer: MultiAgentReplayBuffer) -> None:
        buffer.obs_noise, buffer.observed_actions = None, None

    def store(self, buffer, rows, steps, starts, action) -> None:  # noqa: ANN001 (the base's signature)
        pass

    def store_episode(self, buffer, row, steps, actions) -> None:  # noqa: ANN001
        pass

    def transition_overlays(self, buffer, obs, actions, rows, steps):  # noqa: ANN001
        return buffer.drawn_obs_noise(obs), [None] * buffer.spec.n_agents, buffer.drawn_observed_actions(actions)

    def episode_overlays(self, buffer, all_obs, actions, rows, length):  # noqa: ANN001
        return buffer.drawn_obs_noise(all_obs[:, :length]), buffer.drawn_observed_actions(actions)

    def episode_views(self, buffer, all_obs, noise, length):  # noqa: ANN001
        obs = buffer.views(all_obs[:, :length], noise, buffer.model.obs_slices, add=True)
        return obs, all_obs[None, :, 1:].expand(buffer.spec.n_agents, -1, -1, -1)


class MultiAgentReplayBuffer(BaseBuffer):
    """FIFO episodic replay of joint transitions.

    :param n_episodes: capacity in episodes
    :param max_episode_steps: the time axis: the longest episode (a longer one is an error, not split)
    :param agent_spec: the agents
    :param observation_model: the other-agent observation model of every agent's view
    :param device: torch device of the samples
    :param n_envs: number of env copies adding at once (may change between ``add`` calls of a resumed run)
    :param seed: seed of the generator of the stored noise and of the sampling
    :param noise_draws: when the observation model's noise is drawn: once per stored step (:class:`NoiseDraws`, the
        default) or at every sample (the thesis code's :class:`FreshNoiseDraws`)
    :param recent_window: how many of the most recent transitions :meth:`sample_recent` can reach
    """

    def __init__(
        self,
        n_episodes: int,
        max_episode_steps: int,
        agent_spec: AgentSpec,
        observation_model: OtherAgentsObservationModel,
        device: th.device | str = "cpu",
        n_envs: int = 1,
        seed: int | None = None,
        noise_draws: NoiseDraws = NoiseDraws(),  # noqa: B008 (no state: one instance serves every buffer)
        recent_window: int = 5000,
    ) -> None:
        if n_episodes < 2 * n_envs:
            raise ValueError(
                f"the replay buffer must hold at least 2 x n_envs = {2 * n_envs} episodes, got {n_episodes}"
            )
        self.n_episodes = int(n_episodes)
        self.max_episode_steps = int(max_episode_steps)
        self.buffer_size = self.n_episodes * self.max_episode_steps
        self.spec = agent_spec
        self.model = observation_model
        self.device = th.device(device) if not (isinstance(device, str) and device == "auto") else th.device("cpu")
        self.n_envs = n_envs
        self.noise_draws = noise_draws
        self.rng = np.random.default_rng(seed)
        n, jo, ja = agent_spec.n_agents, agent_spec.joint_obs_dim, agent_spec.joint_action_dim
        e, t = self.n_episodes, self.max_episode_steps
        self.observations = np.zeros((e, t + 1, jo), dtype=np.float32)
        self.actions = np.zeros((e, t, ja), dtype=np.float32)
        self.rewards = np.zeros((e, t, n), dtype=np.float32)
        self.terminated = np.zeros((e, t), dtype=np.float32)
        self.lengths = np.zeros(e, dtype=np.int64)
        self.obs_noise: list[np.ndarray] | None = None  # each viewer's stored draws (NoiseDraws.allocate)
        self.observed_actions: list[np.ndarray] | None = None
        self.noise_draws.allocate(self)
        # The most recent transitions as (episode row, step) in a ring, for the agent models.
        self.recent_window = int(recent_window)
        self._recent = np.zeros((self.recent_window, 2), dtype=np.int64)
        self._recent_pos = 0
        self.n_added = 0
        self.pos = 0  # next row to allocate
        self.full = False
        self._env_rows = np.zeros(0, dtype=np.int64)  # row of each env's running episode
        self._env_steps = np.zeros(0, dtype=np.int64)
        self._ensure_envs(n_envs)

    # -- bookkeeping -----------------------------------------------------------------------------------
    def _allocate_row(self) -> int:
        """The next row in FIFO order, skipping rows of episodes still running (their envs keep writing)."""
        running = set(self._env_rows.tolist())
        while True:
            row = self.pos
            self.pos = (self.pos + 1) % self.n_episodes
            if self.pos == 0:
                self.full = True
            if row not in running:
                break
        self.lengths[row] = 0  # evicts the oldest episode
        return row

    def _ensure_envs(self, n_envs: int) -> None:
        if len(self._env_rows) == n_envs:
            return
        # A different number of envs (e.g. a model loaded onto another VecEnv): running episodes are closed.
        self._env_rows = np.full(n_envs, -1, dtype=np.int64)
        self._env_rows[:] = [self._allocate_row() for _ in range(n_envs)]
        self._env_steps = np.zeros(n_envs, dtype=np.int64)
        self.n_envs = n_envs

    def start_new_episodes(self) -> None:
        """The envs start new episodes without ending the running ones (a resume that could not restore their
        states): each running episode ends where it is, as a truncated one, and the next step opens a new row."""
        for k in np.flatnonzero(self._env_steps > 0):
            self._env_rows[k] = -1
            self._env_rows[k] = self._allocate_row()
            self._env_steps[k] = 0

    def size(self) -> int:
        """Stored transitions."""
        return int(self.lengths.sum())

    def n_stored_episodes(self) -> int:
        return int((self.lengths > 0).sum())

    def reset(self) -> None:
        self.lengths[:] = 0
        self.pos, self.full, self.n_added, self._recent_pos = 0, False, 0, 0
        self._env_rows = np.zeros(0, dtype=np.int64)
        self._ensure_envs(self.n_envs)

    def nbytes(self) -> int:
        arrays = [self.observations, self.actions, self.rewards, self.terminated, self.lengths, self._recent]
        for group in (self.obs_noise, self.observed_actions):
            arrays.extend(group or [])
        return int(sum(a.nbytes for a in arrays))

    # -- pickling: only the rows written so far ---------------------------------------------------------
    #: the arrays with one row per episode (the noise groups are lists of them)
    _ROW_ARRAYS = ("observations", "actions", "rewards", "terminated", "lengths")
    _ROW_GROUPS = ("obs_noise", "observed_actions")

    def stored_rows(self) -> int:
        """Rows written so far: all of them once the FIFO has wrapped, else the rows before the next one."""
        return self.n_episodes if self.full else self.pos

    def stored_nbytes(self) -> int:
        """Bytes of the rows written so far: what a pickle of the buffer holds (a checkpoint's size)."""
        rows = self.stored_rows()
        arrays = [getattr(self, key) for key in self._ROW_ARRAYS]
        for key in self._ROW_GROUPS:
            arrays.extend(getattr(self, key) or [])
        return int(sum(a[:rows].nbytes for a in arrays) + self._recent.nbytes)

    def __getstate__(self) -> dict[str, Any]:
        # The arrays are preallocated for the whole capacity; rows past stored_rows() were never written (zeros),
        # so a pickle holds only the rows before it and __setstate__ pads them back: the same arrays, bit for bit.
        state = self.__dict__.copy()
        rows = self.stored_rows()
        for key in self._ROW_ARRAYS:
            state[key] = state[key][:rows]
        for key in self._ROW_GROUPS:
            if state[key] is not None:
                state[key] = [a[:rows] for a in state[key]]
        state["_pickled_rows"] = rows
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        if "noise_draws" not in state:  # a buffer pickled before the draws were their own object
            state["noise_draws"] = FreshNoiseDraws() if state.pop("redraw_noise", False) else NoiseDraws()
            state.pop("stores_obs_noise", None), state.pop("stores_act_noise", None)
        rows = state.pop("_pickled_rows", None)
        self.__dict__.update(state)
        if rows is None:  # a buffer pickled whole (before lean checkpoints)
            return

        def padded(stored: np.ndarray) -> np.ndarray:
            full = np.zeros((self.n_episodes, *stored.shape[1:]), dtype=stored.dtype)
            full[:rows] = stored
            return full

        for key in self._ROW_ARRAYS:
            setattr(self, key, padded(getattr(self, key)))
        for key in self._ROW_GROUPS:
            if getattr(self, key) is not None:
                setattr(self, key, [padded(a) for a in getattr(self, key)])

    def joint_obs(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([np.asarray(obs[name], dtype=np.float32) for name in self.spec.names], axis=-1)

    # -- storing ---------------------------------------------------------------------------------------
    def draw_obs_noise(self, rows: np.ndarray, steps: np.ndarray) -> None:
        """Store every viewer's draw of the noise on the others' observations at (row, step)."""
        for i in range(self.spec.n_agents):
            self.obs_noise[i][rows, steps] = self.model.others_obs_noise(self.rng, len(rows), i)

    def add(
        self,
        obs: dict[str, np.ndarray],
        next_obs: dict[str, np.ndarray],
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """Store one vector step: one transition per env copy (SB3's ``ReplayBuffer.add`` signature).

        ``next_obs`` holds the terminal observation of the envs whose episode ended.
        """
        action = np.asarray(action, dtype=np.float32)
        n_envs = action.shape[0]
        self._ensure_envs(n_envs)
        joint_obs = self.joint_obs(obs).reshape(n_envs, -1)
        joint_next = self.joint_obs(next_obs).reshape(n_envs, -1)
        action = action.reshape(n_envs, -1)
        reward = np.asarray(reward, dtype=np.float32).reshape(-1)
        agent_rewards = np.stack(
            [
                np.asarray(info["agent_rewards"], dtype=np.float32)
                if "agent_rewards" in info
                else np.full(self.spec.n_agents, r, np.float32)
                for info, r in zip(infos, reward)
            ]
        )
        # Bootstrapping is cut only on termination (success), never on the time limit.
        timeouts = np.array([bool(info.get("TimeLimit.truncated", False)) for info in infos])
        done = np.asarray(done, dtype=bool).reshape(-1)
        terminated = done & ~timeouts

        rows, steps = self._env_rows.copy(), self._env_steps.copy()
        starts = steps == 0
        if starts.any():
            self.observations[rows[starts], 0] = joint_obs[starts]
        self.observations[rows, steps + 1] = joint_next
        self.actions[rows, steps] = action
        self.rewards[rows, steps] = agent_rewards
        self.terminated[rows, steps] = terminated
        self.noise_draws.store(self, rows, steps, starts, action)
        self.lengths[rows] = steps + 1
        ring = (self._recent_pos + np.arange(n_envs)) % self.recent_window
        self._recent[ring, 0], self._recent[ring, 1] = rows, steps
        self._recent_pos = int((self._recent_pos + n_envs) % self.recent_window)
        self.n_added += n_envs

        self._env_steps = steps + 1
        overrun = np.flatnonzero(~done & (self._env_steps >= self.max_episode_steps))
        if len(overrun):
            raise ValueError(
                f"an episode of env copy {int(overrun[0])} ran {self.max_episode_steps} steps without ending: the "
                f"replay storage keeps whole episodes of at most max_episode_steps={self.max_episode_steps} steps; "
                "give the algorithm max_episode_steps=N, the env's longest episode"
            )
        for k in np.flatnonzero(done):
            self._env_rows[k] = -1
            self._env_rows[k] = self._allocate_row()
            self._env_steps[k] = 0

    def write_episode(
        self, row: int, obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray, terminated: np.ndarray
    ) -> None:
        """Write one whole episode into ``row`` (joint observations with the final one ``(T + 1, joint_obs)``,
        actions, each agent's rewards, terminations), with the noise its draws keep."""
        steps = len(actions)
        self.observations[row, : steps + 1] = obs
        self.actions[row, :steps] = actions
        self.rewards[row, :steps] = rewards
        self.terminated[row, :steps] = terminated
        self.lengths[row] = steps
        self.noise_draws.store_episode(self, row, steps, actions)

    # -- sampling --------------------------------------------------------------------------------------
    def _transition_coords(self, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        lengths = self.lengths
        total = int(lengths.sum())
        if total == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        flat = self.rng.integers(0, total, size=batch_size)
        ends = np.cumsum(lengths)
        rows = np.searchsorted(ends, flat, side="right")
        steps = flat - (ends[rows] - lengths[rows])
        return rows, steps

    def sample(self, batch_size: int, env: Any = None) -> MultiAgentSamples:
        """Uniform transitions (with replacement), each agent's view (MADDPG)."""
        return self.transitions(*self._transition_coords(batch_size))

    def sample_episode_steps(self, batch_size: int) -> MultiAgentSamples:
        """The thesis code's transition sampling: a stored episode uniformly, then its step ``randint(T) % length``
        (steps of short, successful episodes and early steps are drawn more often than uniformly)."""
        stored = np.flatnonzero(self.lengths > 0)
        if len(stored) == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        return self.transitions(*self._one_step_of_each(stored[self.rng.integers(0, len(stored), size=batch_size)]))

    def sample_recent_episode_steps(self, batch_size: int, window: int, n_batches: int = 1) -> MultiAgentSamples:
        """The thesis code's agent-model batches: an episode of the last ``window`` episode rows uniformly, then its
        step ``randint(T) % length``; ``n_batches`` successive batches of ``batch_size / n_batches`` drawn one after
        the other (the code's draws: episodes, then steps, batch by batch), in one batch."""
        # rows in allocation order, newest first: the running episodes' rows, then the finished ones before them
        back = (self.pos - 1 - np.arange(min(int(window), self.n_episodes))) % self.n_episodes
        recent = back[self.lengths[back] > 0]
        if len(recent) == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        size = batch_size // n_batches  # batch by batch: its rows, its steps, then its views (fresh noise draws)
        batches = []
        for _ in range(n_batches):
            batches.append(self.transitions(*self._one_step_of_each(recent[self.rng.integers(0, len(recent), size)])))
        return join_batches(batches)

    def _one_step_of_each(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The thesis code's step of each drawn episode, ``randint(max_episode_steps) % length``: ``(rows, steps)``."""
        return rows, self.rng.integers(0, self.max_episode_steps, size=len(rows)) % self.lengths[rows]

    def recent_coords(self, batch_size: int, window: int) -> tuple[np.ndarray, np.ndarray]:
        """(row, step) of transitions drawn uniformly from the most recent ``window`` stored ones."""
        reach = min(int(window), self.recent_window, self.n_added)
        if reach == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        back = self.rng.integers(1, reach + 1, size=batch_size)
        coords = self._recent[(self._recent_pos - back) % self.recent_window]
        return coords[:, 0], coords[:, 1]

    def sample_recent(self, batch_size: int, window: int) -> MultiAgentSamples:
        """Transitions from the most recent ``window`` ones (agent-model training, Algorithm 4 / eq 3.7)."""
        return self.transitions(*self.recent_coords(batch_size, window))

    def sample_recent_round(self, n_batches: int, batch_size: int, window: int) -> MultiAgentSamples:
        """``n_batches`` successive :meth:`sample_recent` batches drawn at once (the same draws in the same order),
        as one batch of ``n_batches * batch_size`` transitions: batch k is entries ``k * batch_size`` to
        ``(k + 1) * batch_size - 1`` (:func:`split_batches`). One gather and one host-to-device copy for a whole
        round of agent-model steps instead of one per step."""
        return self.transitions(*self.recent_coords(n_batches * batch_size, window))

    def sample_recent_batches(self, n_batches: int, batch_size: int, window: int) -> list[MultiAgentSamples]:
        """:meth:`sample_recent_round` cut into its ``n_batches`` batches."""
        return split_batches(self.sample_recent_round(n_batches, batch_size, window), n_batches)

    def sample_recent_episodes(self, batch_size: int, window: int) -> MultiAgentSamples:
        """Whole episodes uniformly from those the most recent ``window`` stored transitions belong to (recurrent
        agent models: Algorithm 4's window, episode by episode), each agent's view, padded to the longest."""
        reach = min(int(window), self.recent_window, self.n_added)
        if reach == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        rows = np.unique(self._recent[(self._recent_pos - np.arange(1, reach + 1)) % self.recent_window, 0])
        rows = rows[self.lengths[rows] > 0]
        return self.episodes(rows[self.rng.integers(0, len(rows), size=batch_size)])

    def to_torch(self, array: np.ndarray, copy: bool = True) -> th.Tensor:
        if self.device.type == "cuda":  # through pinned memory, without blocking the host
            return th.from_numpy(np.ascontiguousarray(array)).pin_memory().to(self.device, non_blocking=True)
        return super().to_torch(array, copy)

    def sample_episodes(self, batch_size: int, pad_to_max: bool = False) -> MultiAgentSamples:
        """Uniform whole episodes (with replacement), each agent's view, padded to the longest one (Rec-MADDPG),
        or to ``max_episode_steps`` with ``pad_to_max``."""
        stored = np.flatnonzero(self.lengths > 0)
        if len(stored) == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        rows = stored[self.rng.integers(0, len(stored), size=batch_size)]
        return self.episodes(rows, self.max_episode_steps if pad_to_max else None)

    # Only the joint arrays and each viewer's noise leave the host; every agent's view of them, the masks and the
    # padding are built where the model is (n times less to copy to a GPU than the views themselves).
    def stored(self, draws: list[np.ndarray] | None, rows: np.ndarray, steps: np.ndarray) -> list[np.ndarray | None]:
        """Per viewer, its stored draws at (row, step) as float32 (None for each where nothing is stored)."""
        return [None] * self.spec.n_agents if draws is None else [d[rows, steps].astype(np.float32) for d in draws]

    def drawn_obs_noise(self, obs: np.ndarray) -> list[np.ndarray | None]:
        """Per viewer, new noise on the others' entries of ``obs`` ``(..., joint_obs)`` (None without obs noise)."""
        model, lead = self.model, obs.shape[:-1]
        if not model.obs_noise:
            return [None] * self.spec.n_agents
        return [
            model.others_obs_noise(self.rng, int(np.prod(lead)), i).astype(np.float32).reshape(*lead, -1)
            for i in range(self.spec.n_agents)
        ]

    def drawn_observed_actions(self, actions: np.ndarray) -> list[np.ndarray | None]:
        """Per viewer, a new observation of the others' entries of ``actions`` (None without action noise)."""
        model, lead = self.model, actions.shape[:-1]
        if not model.act_noise:
            return [None] * self.spec.n_agents
        flat = actions.reshape(-1, actions.shape[-1])
        return [
            model.observed_others_actions(self.rng, flat, i).astype(np.float32).reshape(*lead, -1)
            for i in range(self.spec.n_agents)
        ]

    def _to_device(self, arrays: list[np.ndarray | None]) -> list[th.Tensor | None]:
        """Host arrays with the same first axis to the model's device in one copy (packed side by side, split
        there into contiguous tensors of their shapes, float32). On the CPU they are not copied at all: each is a
        fresh gather from the storage, so its tensor may share its memory."""
        if self.device.type == "cpu":
            return [None if a is None else th.from_numpy(np.ascontiguousarray(a, dtype=np.float32)) for a in arrays]
        present = [a for a in arrays if a is not None]
        rows = present[0].shape[0]
        packed = self.to_torch(
            np.concatenate([np.asarray(a, dtype=np.float32).reshape(rows, -1) for a in present], axis=1)
        )
        out: list[th.Tensor | None] = []
        start = 0
        for a in arrays:
            if a is None:
                out.append(None)
                continue
            width = int(np.prod(a.shape[1:]))
            out.append(packed[:, start : start + width].reshape(a.shape).contiguous())
            start += width
        return out

    @staticmethod
    def views(joint: th.Tensor, overlays: list[th.Tensor | None], own: list[slice], add: bool) -> th.Tensor:
        """``(n, *joint.shape)``: agent i's view of ``joint``, its own entries (``own[i]``) as they are and the
        others' with ``overlays[i]`` added (observation noise) or in their place (observed actions)."""
        views = []
        for sl, overlay in zip(own, overlays):
            if overlay is None:
                views.append(joint)
                continue
            before, after = joint[..., : sl.start], joint[..., sl.stop :]
            if add:
                before, after = before + overlay[..., : sl.start], after + overlay[..., sl.start :]
            else:
                before, after = overlay[..., : sl.start], overlay[..., sl.start :]
            views.append(th.cat([before, joint[..., sl], after], dim=-1))
        return th.stack(views)

    def transitions(self, rows: np.ndarray, steps: np.ndarray) -> MultiAgentSamples:
        """The transitions at (row, step), each agent's view."""
        n = self.spec.n_agents
        obs, next_obs, actions = (
            self.observations[rows, steps],
            self.observations[rows, steps + 1],
            self.actions[rows, steps],
        )
        obs_noise, next_noise, observed = self.noise_draws.transition_overlays(self, obs, actions, rows, steps)
        rewards, terminated = self.rewards[rows, steps], self.terminated[rows, steps][:, None]
        parts = self._to_device([obs, next_obs, actions, rewards, terminated, *obs_noise, *next_noise, *observed])
        obs_t, next_t, actions_t, rewards_t, terminated_t = parts[:5]
        obs_noise_t, next_noise_t, observed_t = parts[5 : 5 + n], parts[5 + n : 5 + 2 * n], parts[5 + 2 * n :]
        obs_slices, act_slices = self.model.obs_slices, self.model.act_slices
        return MultiAgentSamples(
            obs=self.views(obs_t, obs_noise_t, obs_slices, add=True),
            actions=self.views(actions_t, observed_t, act_slices, add=False),
            next_obs=self.views(next_t, next_noise_t, obs_slices, add=True),
            rewards=rewards_t,
            terminated=terminated_t,
        )

    def episodes(self, rows: np.ndarray, length: int | None = None) -> MultiAgentSamples:
        """Whole episodes of the given rows, padded to the longest of them (or to ``length``); padded steps are
        zero, mask 0."""
        n = self.spec.n_agents
        length = int(self.lengths[rows].max()) if length is None else int(length)
        mask = (np.arange(length)[None, :] < self.lengths[rows][:, None]).astype(np.float32)
        all_obs, actions = self.observations[rows, : length + 1], self.actions[rows, :length]
        obs_noise, observed = self.noise_draws.episode_overlays(self, all_obs, actions, rows, length)
        rewards, terminated = self.rewards[rows, :length], self.terminated[rows, :length]
        parts = self._to_device([all_obs, actions, rewards, terminated, mask, *obs_noise, *observed])
        all_obs_t, actions_t, rewards_t, terminated_t, mask_t = parts[:5]
        obs_noise_t, observed_t = parts[5 : 5 + n], parts[5 + n :]
        obs_t, next_t = self.noise_draws.episode_views(self, all_obs_t, obs_noise_t, length)
        actions_t = self.views(actions_t, observed_t, self.model.act_slices, add=False)
        # Rows hold the previous occupant's data beyond their length: zero the padding.
        pad = mask_t[None, :, :, None] == 0
        return MultiAgentSamples(
            obs=th.where(pad, 0.0, obs_t),
            actions=th.where(pad, 0.0, actions_t),
            next_obs=th.where(pad, 0.0, next_t),
            rewards=th.where(pad[0], 0.0, rewards_t),
            terminated=(terminated_t * mask_t)[..., None],
            mask=mask_t[..., None],
        )

    def _get_samples(self, batch_inds: np.ndarray, env: Any = None) -> MultiAgentSamples:
        return self.episodes(batch_inds)


def episodes_for_transitions(buffer_size: int, max_episode_steps: int) -> int:
    """Rows needed to hold ``buffer_size`` transitions of full-length episodes."""
    return max(1, math.ceil(buffer_size / max_episode_steps))
