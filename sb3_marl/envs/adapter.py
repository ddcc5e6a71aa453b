"""The seam between PettingZoo and SB3: one ``ParallelEnv`` as one ``gymnasium.Env``.

Observations are a ``spaces.Dict`` keyed by agent name in ``possible_agents`` order, the action one flat
float32 Box (each agent's vector concatenated in that order), the reward the mean of the agents' rewards.
Per-agent rewards travel in ``info["agent_rewards"]``, so every agent's critic can learn from its own.
"""

from __future__ import annotations

import copy
from collections import OrderedDict
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from mpe2._mpe_utils.simple_env import SimpleEnv
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils.conversions import aec_to_parallel
from stable_baselines3.common.vec_env import VecEnv

from sb3_marl.envs.agents import BOX, ONEHOT, AgentSpec, agent_spec_from_parallel_env, onehot_indices

# What an mpe2 SimpleEnv changes during an episode (its world, scenario, RNG and AEC bookkeeping).
_SIMPLE_ENV_STATE = (
    "world",
    "scenario",
    "np_random",
    "steps",
    "agents",
    "agent_selection",
    "_agent_selector",
    "rewards",
    "_cumulative_rewards",
    "terminations",
    "truncations",
    "infos",
    "current_actions",
    "original_cam_range",
)


class MultiAgentEnv(gym.Env):
    """A PettingZoo ``ParallelEnv`` as a single-agent gymnasium env for SB3.

    :param env: the parallel environment (its agents must all stay until the episode ends); a PettingZoo
        ``AECEnv`` is stepped in parallel through PettingZoo's ``aec_to_parallel``
    """

    def __init__(self, env: ParallelEnv | AECEnv) -> None:
        super().__init__()
        if isinstance(env, AECEnv):
            env = aec_to_parallel(env)
        self.parallel_env = env
        self.agent_spec: AgentSpec = agent_spec_from_parallel_env(env)
        spec = self.agent_spec
        # An OrderedDict keeps possible_agents order (a plain dict would be sorted by gymnasium).
        self.observation_space = spaces.Dict(
            OrderedDict(
                (name, spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32))
                for name, dim in zip(spec.names, spec.obs_dims)
            )
        )
        low = np.concatenate(
            [np.zeros(d) if lo is None else np.asarray(lo) for d, lo in zip(spec.action_dims, spec.action_low)]
        )
        high = np.concatenate(
            [np.ones(d) if hi is None else np.asarray(hi) for d, hi in zip(spec.action_dims, spec.action_high)]
        )
        self.action_space = spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
        self._slices = spec.action_slices()
        self._env_spaces = {name: env.action_space(name) for name in spec.names}
        self.render_mode = getattr(env, "render_mode", None)
        self.metadata = dict(getattr(env, "metadata", {}))
        #: the episode length limit where the env has one (mpe2's ``max_cycles``), else None
        inner = getattr(env, "unwrapped", env)
        self.max_episode_steps: int | None = getattr(inner, "max_cycles", None) or getattr(
            inner, "max_episode_steps", None
        )
        #: a thesis task as the thesis code's env fork has it (True) or as the text has it (False); None: no thesis task
        self.thesis_code: bool | None = getattr(getattr(env, "unwrapped", env), "thesis_code", None)
        self._episode_returns = np.zeros(spec.n_agents)
        self._last_obs: OrderedDict[str, np.ndarray] | None = None

    # -- conversions ---------------------------------------------------------------------------------
    def to_env_actions(self, joint_action: np.ndarray) -> dict[str, Any]:
        """The ``{agent: action}`` dict the ParallelEnv takes for a flat joint action.

        Soft vectors stay soft (float32); one-hot agents get the index (Discrete) or indices (MultiDiscrete).
        """
        return env_actions(self.agent_spec, self._env_spaces, joint_action)

    def from_env_actions(self, actions: dict[str, Any]) -> np.ndarray:
        """The flat joint action for ``{agent: action}`` (indices of one-hot agents become one-hot vectors)."""
        parts = {}
        for name, kind, split in zip(
            self.agent_spec.names, self.agent_spec.action_kinds, self.agent_spec.action_splits
        ):
            if name not in actions:
                raise ValueError(f"no action for agent {name!r}; agents: {list(self.agent_spec.names)}")
            value = actions[name]
            if kind == ONEHOT:
                indices = np.atleast_1d(np.asarray(value, dtype=np.int64))
                vector = np.zeros(sum(split), dtype=np.float32)
                offsets = np.concatenate([[0], np.cumsum(split)[:-1]])
                vector[offsets + indices] = 1.0
                parts[name] = vector
            else:
                parts[name] = np.asarray(value, dtype=np.float32)
        return self.agent_spec.join_actions(parts)

    def _to_obs(self, observations: dict[str, np.ndarray]) -> OrderedDict[str, np.ndarray]:
        return OrderedDict(
            (name, np.asarray(observations[name], dtype=np.float32).reshape(-1)) for name in self.agent_spec.names
        )

    # -- gymnasium API -------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        observations, _ = self.parallel_env.reset(seed=seed, options=options)
        self._episode_returns[:] = 0.0
        self._last_obs = self._to_obs(observations)
        return self._last_obs, {}

    def step(self, action: np.ndarray):
        names = self.agent_spec.names
        observations, rewards, terminations, truncations, infos = self.parallel_env.step(self.to_env_actions(action))
        if any(name not in rewards for name in names):
            raise ValueError(
                f"agents {[n for n in names if n not in rewards]} left the episode before it ended; "
                "MultiAgentEnv needs every agent at every step: wrap the ParallelEnv with "
                "supersuit.black_death_v3 first"
            )
        finished = [bool(terminations[name] or truncations[name]) for name in names]
        if any(finished) and not all(finished):
            # Some agents are done while the others go on: the PettingZoo way for agents to leave early.
            raise ValueError(
                f"agents {[n for n, f in zip(names, finished) if f]} left the episode before it ended; "
                "MultiAgentEnv needs every agent at every step: wrap the ParallelEnv with "
                "supersuit.black_death_v3 first"
            )
        agent_rewards = np.array([float(rewards[name]) for name in names])
        self._episode_returns += agent_rewards
        terminated = bool(any(terminations[name] for name in names))
        truncated = bool(any(truncations[name] for name in names)) and not terminated
        if (terminated or truncated) is False:
            agents_left = getattr(self.parallel_env, "agents", None)
            if agents_left is not None and len(agents_left) < len(names):
                raise ValueError(
                    f"agents {[n for n in names if n not in agents_left]} left the episode before it ended; "
                    "MultiAgentEnv needs every agent at every step: wrap the ParallelEnv with "
                    "supersuit.black_death_v3 first"
                )
        missing_obs = [name for name in names if name not in observations]
        if missing_obs:
            # Finished episodes of some envs return no observation; keep the last one.
            observations = {**self._last_obs, **observations}
        obs = self._to_obs(observations)
        self._last_obs = obs
        info: dict[str, Any] = {"agent_rewards": agent_rewards}
        if terminated or truncated:
            successes = [infos.get(name, {}).get("is_success") for name in names]
            if any(s is not None for s in successes):
                info["is_success"] = bool(any(bool(s) for s in successes if s is not None))
            info["agent_returns"] = self._episode_returns.copy()
        return obs, float(agent_rewards.mean()), terminated, truncated, info

    def get_state(self) -> dict[str, Any]:
        """The state needed to continue exactly where this env is (for checkpoints): the ParallelEnv's own
        ``get_state`` (the thesis tasks), or the episode state of an mpe2 ``SimpleEnv`` under PettingZoo's own
        wrappers. Other envs, and envs under other wrappers (SuperSuit's keep state of their own, e.g. a frame
        stack), raise NotImplementedError."""
        env = self.parallel_env
        if getattr(type(env), "get_state", None) is not None:  # its own method, not one forwarded by a wrapper
            inner = env.get_state()
        elif isinstance(env.unwrapped, SimpleEnv) and all(_is_pettingzoo_wrapper(w) for w in _wrappers(env)):
            raw = env.unwrapped
            inner = copy.deepcopy({key: getattr(raw, key) for key in _SIMPLE_ENV_STATE})
        else:
            outer = next((w for w in _wrappers(env) if not _is_pettingzoo_wrapper(w)), env)
            raise NotImplementedError(f"{type(outer).__module__}.{type(outer).__name__} cannot save its state")
        return {"env": inner, "returns": self._episode_returns.copy(), "last_obs": copy.deepcopy(self._last_obs)}

    def state_or_none(self) -> dict[str, Any] | None:
        """:meth:`get_state`, or None for an env that cannot save its state (what a subprocess VecEnv can ask: an
        exception there would end its worker)."""
        try:
            return self.get_state()
        except (NotImplementedError, AttributeError):
            return None

    def set_state(self, state: dict[str, Any]) -> None:
        if hasattr(self.parallel_env, "set_state"):
            self.parallel_env.set_state(state["env"])
        else:
            for key, value in copy.deepcopy(state["env"]).items():
                setattr(self.parallel_env.unwrapped, key, value)
            # PettingZoo's order-enforcing wrapper refuses a never-reset env: it is mid-episode now.
            wrapper = getattr(self.parallel_env, "aec_env", None)
            while wrapper is not None:
                if hasattr(wrapper, "_has_reset"):
                    wrapper._has_reset = True
                wrapper = getattr(wrapper, "env", None)
        self._episode_returns = state["returns"].copy()
        self._last_obs = copy.deepcopy(state["last_obs"])

    def render(self):
        return self.parallel_env.render()

    def close(self) -> None:
        self.parallel_env.close()


def _wrappers(env: Any) -> list[Any]:
    """The wrappers around an env's ``unwrapped`` core, outermost first."""
    chain = []
    while env is not env.unwrapped:
        chain.append(env)
        env = getattr(env, "aec_env", None) or env.env
    return chain


def _is_pettingzoo_wrapper(wrapper: Any) -> bool:
    """PettingZoo's conversion and checking wrappers hold no state of their own beyond the AEC bookkeeping."""
    return type(wrapper).__module__.startswith("pettingzoo.")


def get_max_episode_steps(env: gym.Env | VecEnv) -> int | None:
    """The episode length limit of a (vectorized, wrapped) :class:`MultiAgentEnv`, if it has one."""
    if isinstance(env, VecEnv):
        return env.get_attr("max_episode_steps", indices=[0])[0]
    return getattr(env.unwrapped, "max_episode_steps", None)


def env_actions(spec: AgentSpec, action_spaces: dict[str, spaces.Space], joint_action: np.ndarray) -> dict[str, Any]:
    """A flat joint action as the ``{agent: action}`` dict a ParallelEnv with these action spaces takes: soft vectors
    stay soft (float32), one-hot agents get the index (Discrete) or indices (MultiDiscrete), Box agents their values
    clipped to the bounds."""
    joint_action = np.asarray(joint_action, dtype=np.float32).reshape(-1)
    if joint_action.shape[0] != spec.joint_action_dim:
        raise ValueError(f"joint action has size {joint_action.shape[0]}, expected {spec.joint_action_dim}")
    actions: dict[str, Any] = {}
    for name, sl, kind, split in zip(spec.names, spec.action_slices(), spec.action_kinds, spec.action_splits):
        vector, space = joint_action[sl], action_spaces[name]
        if kind == ONEHOT:
            indices = onehot_indices(vector, split)
            actions[name] = int(indices[0]) if isinstance(space, spaces.Discrete) else indices
        elif kind == BOX:
            actions[name] = np.clip(vector, space.low, space.high).astype(space.dtype)
        else:
            actions[name] = vector
    return actions


def get_agent_spec(env: gym.Env | VecEnv) -> AgentSpec:
    """The agent spec of a (vectorized, wrapped) :class:`MultiAgentEnv`."""
    if isinstance(env, VecEnv):
        specs = env.get_attr("agent_spec", indices=[0])
        return specs[0]
    spec = getattr(env.unwrapped, "agent_spec", None)
    if spec is None:
        raise ValueError(f"{env} is not a MultiAgentEnv (no agent_spec)")
    return spec
