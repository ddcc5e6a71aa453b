"""Partial observability of the other agents (thesis §3.1): the observation model of each agent's view.

Agent i sees its own observation and action exactly and the other agents' through
``omega(o_obs | o) = N(o, sigma^2)`` and ``alpha(a_obs | a) = GumbelSoftmax(a, tau)`` (per action sub-space).
Each agent has its own independent draws (its own replay view ``R_i``).
"""

from __future__ import annotations

import numpy as np

from sb3_marl.envs.agents import BOX, AgentSpec


def validate_noise(other_obs_sigma: float, other_act_tau: float | None) -> None:
    """Raise a ValueError naming the bad value and the accepted range."""
    if isinstance(other_obs_sigma, bool) or not isinstance(other_obs_sigma, (int, float)) or not other_obs_sigma >= 0:
        raise ValueError(f"other_obs_sigma must be a number >= 0, got {other_obs_sigma!r}")
    if other_act_tau is not None and (
        isinstance(other_act_tau, bool) or not isinstance(other_act_tau, (int, float)) or not other_act_tau > 0
    ):
        raise ValueError(f"other_act_tau must be None (no action noise) or a number > 0, got {other_act_tau!r}")


def _softmax(x: np.ndarray) -> np.ndarray:
    x = x - x.max(axis=-1, keepdims=True)
    e = np.exp(x)
    return e / e.sum(axis=-1, keepdims=True)


class ActionSimplices:
    """The simplices an agent's action is resampled on by the action noise: each of its sub-spaces on its own (the
    thesis text, ``GumbelSoftmax(log a, tau)`` per sub-space), or :class:`WholeActionSimplex`."""

    def of(self, spec: AgentSpec, j: int) -> list[int]:
        """The sizes of agent j's simplices, in its action's order."""
        return list(spec.action_splits[j])

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"

    def __eq__(self, other: object) -> bool:
        return type(self) is type(other)

    def __hash__(self) -> int:
        return hash(type(self))


class WholeActionSimplex(ActionSimplices):
    """The thesis code's action noise: an agent's whole action vector (movement and communication concatenated)
    resampled as one simplex (item ``whole_action_noise``)."""

    def of(self, spec: AgentSpec, j: int) -> list[int]:
        return [spec.action_dims[j]]


class OtherAgentsObservationModel:
    """Draws each agent's noisy view of the other agents' observations and actions.

    Index helpers give, for viewer ``i``, the positions in the joint observation / joint action that belong
    to the other agents (``others_obs_idx[i]``, ``others_act_idx[i]``).

    :param spec: the agents
    :param other_obs_sigma: std of the Gaussian on the other agents' observations
    :param other_act_tau: Gumbel-Softmax temperature for the other agents' actions (``None``: exact)
    :param simplices: the simplices an action is resampled on: each sub-space (the default) or the thesis code's
        :class:`WholeActionSimplex`
    """

    def __init__(
        self,
        spec: AgentSpec,
        other_obs_sigma: float = 0.0,
        other_act_tau: float | None = None,
        simplices: ActionSimplices = ActionSimplices(),  # noqa: B008 (no state: one instance serves every model)
    ) -> None:
        validate_noise(other_obs_sigma, other_act_tau)
        self.spec = spec
        self.sigma = float(other_obs_sigma)
        self.tau = None if other_act_tau is None else float(other_act_tau)
        self.simplices = simplices
        n = spec.n_agents
        self.obs_slices = spec.obs_slices()
        self.act_slices = spec.action_slices()

        def others(slices: list[slice], i: int) -> np.ndarray:
            parts = [np.arange(sl.start, sl.stop) for j, sl in enumerate(slices) if j != i]
            return np.concatenate(parts) if parts else np.zeros(0, dtype=int)

        self.others_obs_idx = [others(self.obs_slices, i) for i in range(n)]
        self.others_act_idx = [others(self.act_slices, i) for i in range(n)]
        # Sub-spaces of the other agents' actions, in joint-action order, for every viewer.
        self.others_act_split = []
        for i in range(n):
            split: list[int] = []
            for j in range(n):
                if j == i:
                    continue
                if spec.action_kinds[j] == BOX:
                    split.append(-spec.action_dims[j])  # negative: a Box part, not resampled
                else:
                    split.extend(self.simplices.of(spec, j))
            self.others_act_split.append(split)

    @property
    def obs_noise(self) -> bool:
        return self.sigma > 0

    @property
    def act_noise(self) -> bool:
        return self.tau is not None

    @property
    def active(self) -> bool:
        return self.obs_noise or self.act_noise

    def others_obs_noise(self, rng: np.random.Generator, n_rows: int, viewer: int) -> np.ndarray:
        """Gaussian noise ``(n_rows, dims of the others' observations)`` for ``viewer``."""
        return rng.standard_normal((n_rows, len(self.others_obs_idx[viewer]))) * self.sigma

    def observed_others_actions(self, rng: np.random.Generator, joint_actions: np.ndarray, viewer: int) -> np.ndarray:
        """The viewer's observation of the others' actions: GumbelSoftmax(log a, tau) on each simplex."""
        others = joint_actions[:, self.others_act_idx[viewer]].astype(np.float64)
        out = np.empty_like(others)
        start = 0
        for size in self.others_act_split[viewer]:
            if size < 0:  # Box agents' actions: Gaussian observation noise instead (sigma of the obs model)
                part = others[:, start : start - size]
                out[:, start : start - size] = part
                start -= size
                continue
            part = others[:, start : start + size]
            gumbel = rng.gumbel(size=part.shape)
            out[:, start : start + size] = _softmax((np.log(np.maximum(part, 1e-20)) + gumbel) / self.tau)
            start += size
        return out
