"""The agent spec: everything the algorithms know about the agents of an environment.

The algorithms read only this spec (names, observation dims, action sub-space splits and kinds), never
the environment's spaces directly, so that the agent order is always ``possible_agents`` order.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from gymnasium import spaces

#: Soft probability vectors, one simplex per sub-space, sent to the env unchanged (MPE continuous actions).
SIMPLEX = "simplex"
#: One-hot vectors per sub-space, turned into the index (Discrete / MultiDiscrete) at the env.
ONEHOT = "onehot"
#: A bounded continuous Box: tanh actor with Gaussian exploration, DDPG style.
BOX = "box"
ACTION_KINDS = (SIMPLEX, ONEHOT, BOX)


@dataclass(frozen=True)
class AgentSpec:
    """Static description of the agents of a multi-agent environment, in ``possible_agents`` order.

    :param names: agent names
    :param obs_dims: flat observation size of each agent
    :param action_splits: sizes of the action sub-spaces of each agent (each a simplex for
        ``simplex``/``onehot`` agents; a single entry, the Box size, for ``box`` agents)
    :param action_kinds: ``"simplex"``, ``"onehot"`` or ``"box"`` per agent
    :param action_low: per agent the lower bounds of a ``box`` agent (``None`` for the others)
    :param action_high: per agent the upper bounds of a ``box`` agent (``None`` for the others)
    :param team_of: per agent its team in a mixed or competitive task (mpe2's adversaries and good agents; an own
        task's ``agent_teams``); ``None``: one team, a cooperative task. Not part of equality: the same agents in
        another grouping are the same agents
    """

    names: tuple[str, ...]
    obs_dims: tuple[int, ...]
    action_splits: tuple[tuple[int, ...], ...]
    action_kinds: tuple[str, ...]
    action_low: tuple[tuple[float, ...] | None, ...] = field(default=())
    action_high: tuple[tuple[float, ...] | None, ...] = field(default=())
    team_of: tuple[str, ...] | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        n = len(self.names)
        if not (len(self.obs_dims) == len(self.action_splits) == len(self.action_kinds) == n):
            raise ValueError("AgentSpec: names, obs_dims, action_splits and action_kinds must have one entry per agent")
        for kind in self.action_kinds:
            if kind not in ACTION_KINDS:
                raise ValueError(f"AgentSpec: unknown action kind {kind!r}; accepted: {ACTION_KINDS}")
        if not self.action_low:
            object.__setattr__(self, "action_low", (None,) * n)
        if not self.action_high:
            object.__setattr__(self, "action_high", (None,) * n)

    @property
    def n_agents(self) -> int:
        return len(self.names)

    @property
    def action_dims(self) -> tuple[int, ...]:
        return tuple(int(sum(split)) for split in self.action_splits)

    @property
    def joint_action_dim(self) -> int:
        return int(sum(self.action_dims))

    @property
    def joint_obs_dim(self) -> int:
        return int(sum(self.obs_dims))

    @staticmethod
    def _slices(dims: tuple[int, ...]) -> list[slice]:
        offsets = np.concatenate([[0], np.cumsum(dims)]).astype(int)
        return [slice(int(offsets[i]), int(offsets[i + 1])) for i in range(len(dims))]

    @property
    def teams(self) -> dict[str, tuple[int, ...]]:
        """The agents (their indices) by team, in the order of the names; one team, ``all``, in a cooperative task."""
        if self.team_of is None:
            return {"all": tuple(range(self.n_agents))}
        out: dict[str, list[int]] = {}
        for i, team in enumerate(self.team_of):
            out.setdefault(team, []).append(i)
        return {team: tuple(members) for team, members in out.items()}

    def action_slices(self) -> list[slice]:
        """Slices of each agent's vector inside the flat joint action."""
        return self._slices(self.action_dims)

    def obs_slices(self) -> list[slice]:
        """Slices of each agent's observation inside the joint observation."""
        return self._slices(self.obs_dims)

    def split_joint_action(self, joint_action: np.ndarray) -> dict[str, np.ndarray]:
        """Turn a flat joint action ``(..., joint_action_dim)`` into ``{agent: action}``.

        The vectors stay soft (as the adapter receives them); use
        :meth:`sb3_marl.envs.adapter.MultiAgentEnv.to_env_actions` for what the ParallelEnv takes.
        """
        joint_action = np.asarray(joint_action, dtype=np.float32)
        if joint_action.shape[-1] != self.joint_action_dim:
            raise ValueError(
                f"joint action has size {joint_action.shape[-1]}, expected {self.joint_action_dim} "
                f"({dict(zip(self.names, self.action_dims))})"
            )
        return {name: joint_action[..., sl] for name, sl in zip(self.names, self.action_slices())}

    def join_actions(self, actions: Mapping[str, Any]) -> np.ndarray:
        """Concatenate ``{agent: vector}`` into the flat joint action, in spec order."""
        missing = [name for name in self.names if name not in actions]
        if missing:
            raise ValueError(f"actions for agents {missing} are missing; expected one for each of {list(self.names)}")
        parts = []
        for name, dim in zip(self.names, self.action_dims):
            part = np.asarray(actions[name], dtype=np.float32)
            if part.shape[-1] != dim:
                raise ValueError(f"action of agent {name!r} has size {part.shape[-1]}, expected {dim}")
            parts.append(part)
        return np.concatenate(parts, axis=-1)

    def to_dict(self) -> dict[str, Any]:
        return {
            "names": list(self.names),
            "obs_dims": list(self.obs_dims),
            "action_splits": [list(s) for s in self.action_splits],
            "action_kinds": list(self.action_kinds),
            "action_low": [None if lo is None else list(lo) for lo in self.action_low],
            "action_high": [None if hi is None else list(hi) for hi in self.action_high],
            "team_of": None if self.team_of is None else list(self.team_of),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> AgentSpec:
        return cls(
            names=tuple(data["names"]),
            obs_dims=tuple(int(d) for d in data["obs_dims"]),
            action_splits=tuple(tuple(int(x) for x in s) for s in data["action_splits"]),
            action_kinds=tuple(data["action_kinds"]),
            action_low=tuple(
                None if lo is None else tuple(lo) for lo in data.get("action_low", [None] * len(data["names"]))
            ),
            action_high=tuple(
                None if hi is None else tuple(hi) for hi in data.get("action_high", [None] * len(data["names"]))
            ),
            team_of=None if data.get("team_of") is None else tuple(data["team_of"]),
        )


def _mpe_action_splits(world: Any, n_agents: int) -> list[tuple[int, ...]] | None:
    """Sub-spaces of each MPE agent's continuous action: movement 5 if movable, ``dim_c`` if not silent."""
    agents = getattr(world, "agents", None)
    if agents is None or len(agents) != n_agents:
        return None
    splits = []
    for agent in agents:
        split: list[int] = []
        if agent.movable:
            split.append(world.dim_p * 2 + 1)
        if not agent.silent:
            split.append(world.dim_c)
        splits.append(tuple(split))
    return splits


def agent_spec_from_parallel_env(env: Any) -> AgentSpec:
    """Read the agent spec of a PettingZoo ``ParallelEnv`` (possibly wrapped, e.g. by SuperSuit).

    MPE worlds give soft simplex vectors split by movement / communication; Discrete and MultiDiscrete
    agents get one-hot vectors; bounded Box agents are continuous control.
    """
    names = tuple(env.possible_agents)
    world = getattr(getattr(env, "unwrapped", env), "world", None)
    mpe_splits = _mpe_action_splits(world, len(names)) if world is not None else None
    world_names = [a.name for a in world.agents] if mpe_splits is not None else None

    obs_dims, splits, kinds, lows, highs = [], [], [], [], []
    for i, name in enumerate(names):
        obs_space = env.observation_space(name)
        if not isinstance(obs_space, spaces.Box):
            raise ValueError(
                f"agent {name!r} has observation space {obs_space}; only Box observations are supported "
                "(flatten others first, e.g. with supersuit.flatten_v0)"
            )
        obs_dims.append(int(np.prod(obs_space.shape)))
        act_space = env.action_space(name)
        low = high = None
        if isinstance(act_space, spaces.Discrete):
            split, kind = (int(act_space.n),), ONEHOT
        elif isinstance(act_space, spaces.MultiDiscrete):
            split, kind = tuple(int(n) for n in np.asarray(act_space.nvec).ravel()), ONEHOT
        elif isinstance(act_space, spaces.Box) and len(act_space.shape) == 1:
            dim = int(act_space.shape[0])
            is_unit = bool(np.all(act_space.low == 0.0) and np.all(act_space.high == 1.0))
            if mpe_splits is not None and is_unit and world_names == list(names) and sum(mpe_splits[i]) == dim:
                split, kind = mpe_splits[i], SIMPLEX
            else:
                if not (np.all(np.isfinite(act_space.low)) and np.all(np.isfinite(act_space.high))):
                    raise ValueError(f"agent {name!r}: Box action spaces must be bounded, got {act_space}")
                split, kind = (dim,), BOX
                low, high = tuple(float(x) for x in act_space.low), tuple(float(x) for x in act_space.high)
        else:
            raise ValueError(
                f"agent {name!r} has action space {act_space}; supported: Discrete, MultiDiscrete, 1-D bounded Box"
            )
        splits.append(split)
        kinds.append(kind)
        lows.append(low)
        highs.append(high)
    return AgentSpec(
        tuple(names), tuple(obs_dims), tuple(splits), tuple(kinds), tuple(lows), tuple(highs), _teams(env, world, names)
    )


def _teams(env: Any, world: Any, names: tuple[str, ...]) -> tuple[str, ...] | None:
    """Each agent's team: an env's own ``agent_teams`` mapping (name -> team), else mpe2's ``adversary`` flags
    (``adversary`` and ``agent``, where the world has both); None for a task of one team."""
    mapping = getattr(getattr(env, "unwrapped", env), "agent_teams", None)
    if isinstance(mapping, Mapping):
        return tuple(str(mapping[name]) for name in names)
    if world is None or [a.name for a in world.agents] != list(names):
        return None
    flags = [bool(getattr(a, "adversary", False)) for a in world.agents]
    if not any(flags) or all(flags):
        return None
    return tuple("adversary" if flag else "agent" for flag in flags)


def check_same_spec(a: AgentSpec, b: AgentSpec, what: str = "environment") -> None:
    """Raise a ValueError when two specs disagree (e.g. loading a model onto another task)."""
    if a != b:
        raise ValueError(f"the {what}'s agents {b.to_dict()} do not match the model's agents {a.to_dict()}")


def onehot_indices(vector: np.ndarray, split: Sequence[int]) -> np.ndarray:
    """Argmax of each sub-space of a one-hot/soft vector."""
    out, start = [], 0
    for size in split:
        out.append(int(np.argmax(vector[start : start + size])))
        start += size
    return np.asarray(out, dtype=np.int64)
