"""The thesis text's semantics with the thesis code's items that ``thesis_code_compat`` selects, one object.

An algorithm builds its object once, when it is set up (``MADDPG.semantics``, from its ``semantics_class``), and
asks it at every place where the text and the code differ; no other module tests ``thesis_code_compat``. Each
item has a name (:mod:`sb3_marl.common.thesis_code_items`, one row of docs/deviations.md each) and switches one
method or attribute below from the text's choice to the code's; ``thesis_code_compat=True`` selects every item
(the thesis code), ``False`` none (the text, the default). ``tests/test_method.py`` checks the items that change
numbers. Rec-MADDPG adds its items in :mod:`sb3_marl.rec_maddpg.semantics`.

- ``actor_first``: :meth:`~ThesisSemantics.update_order`, the actor step before the critic step (Algorithm 2/3:
  critic first).
- ``episode_sampling``: :meth:`~ThesisSemantics.sample_transitions`, an episode uniformly, then one of its steps
  (the text: transitions uniformly).
- ``first_model_only``: :meth:`~ThesisSemantics.model_pairs`, only the first modelled agent of every agent learns
  (a bug of the code, kept).
- ``model_window_episodes``: :meth:`~ThesisSemantics.sample_model_round`, the agent models' recent window counts
  episodes, and an episode of it is drawn uniformly, then a step.
- ``model_temperature_one``: :meth:`~ThesisSemantics.model_temperature`, the agent-model density at temperature 1
  (the text: the exploration temperature).
- ``model_loss_mean``: :meth:`~ThesisSemantics.model_loss_scale`, the agent-model loss averaged over an action's
  sub-spaces (the text: summed).
- ``whole_action_noise``: :attr:`~ThesisSemantics.action_simplices`, the observation model resamples
  another agent's whole action vector as one simplex (the text: each sub-space).
- ``redraw_noise``: :attr:`~ThesisSemantics.noise_draws`, new draws of the noise at every sample on the current
  observations, the next observations exact (the text: one draw per stored transition, next observations included).
- ``tasks``: :meth:`~ThesisSemantics.task_kwargs`, a thesis task given by name is built as the code's env fork
  has it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any, ClassVar

import torch as th

from sb3_marl.common.batch_means import mean_over_all, mean_over_valid, mean_zeroed_padding
from sb3_marl.common.buffers import (
    FreshNoiseDraws,
    MultiAgentReplayBuffer,
    MultiAgentSamples,
    NoiseDraws,
)
from sb3_marl.common.observation_model import ActionSimplices, WholeActionSimplex
from sb3_marl.common.thesis_code_items import canonical, select_items
from sb3_marl.envs.agents import BOX, AgentSpec
from sb3_marl.envs.registry import THESIS_TASKS


class ThesisSemantics:
    """MADDPG's choices: the thesis text's, except for the thesis code's ``items``.

    :param items: names of the thesis code's items (:func:`~sb3_marl.common.thesis_code_items.select_items` of a
        ``thesis_code_compat`` value gives them, checked)
    """

    #: whether the items are Rec-MADDPG's (its own two and the loss padding) or MADDPG's
    recurrent: ClassVar[bool] = False
    #: the thesis code's mean of each loss term over a padded episode batch (item ``loss_padding``): its MSE over all
    #: steps, padded ones included; its actor Q zeroed on padding and averaged over all steps; its logit regularizer
    #: over every step, unmasked
    CODE_LOSS_MEANS: ClassVar[dict[str, Callable[[th.Tensor, th.Tensor], th.Tensor]]] = {
        "critic": lambda x, mask: mean_over_all(x),
        "actor_q": mean_zeroed_padding,
        "actor_reg": lambda x, mask: mean_over_all(x),
    }

    def __init__(self, items: Iterable[str] = ()) -> None:
        self.items = frozenset(items)

    @classmethod
    def of(cls, thesis_code_compat: Any) -> ThesisSemantics:
        """The object of a ``thesis_code_compat`` value (a bool, a name or a list of names), checked."""
        return cls(select_items(thesis_code_compat, cls.recurrent))

    @property
    def selection(self) -> bool | list[str]:
        """The items as ``thesis_code_compat`` records them: ``False``, ``True`` (all) or their names."""
        return canonical(self.items, self.recurrent)

    @property
    def action_simplices(self) -> ActionSimplices:
        """``whole_action_noise``: the simplices the observation model resamples another agent's action on: each
        sub-space (the text) or the whole action vector as one (the code)."""
        return WholeActionSimplex() if "whole_action_noise" in self.items else ActionSimplices()

    @property
    def noise_draws(self) -> NoiseDraws:
        """``redraw_noise``: when the replay buffer draws the observation model's noise: once per stored step, next
        observations included (the text), or anew at every sample, next observations exact (the code)."""
        return FreshNoiseDraws() if "redraw_noise" in self.items else NoiseDraws()

    def loss_mean(self, x: th.Tensor, mask: th.Tensor | None, term: str | None = None) -> th.Tensor:
        """``loss_padding`` (Rec-MADDPG): per agent, the mean of ``x`` ``(n, B, ..., k)`` over the batch ``(n,)``.
        Transitions: over all of them. Episode batches (``mask``): over the valid steps only (the text), or, for the
        loss ``term`` (``"critic"``, ``"actor_q"``, ``"actor_reg"``), as the code averages it over its padded batch
        (:data:`CODE_LOSS_MEANS`)."""
        if mask is None:
            return mean_over_all(x)
        if term is not None and "loss_padding" in self.items:
            return self.CODE_LOSS_MEANS[term](x, mask)
        return mean_over_valid(x, mask)

    def task_kwargs(self, env: Any) -> dict[str, Any]:
        """``tasks``: what a thesis task (given by name, or any env: the model checks an object against it) is built
        with: as the text has it (nothing), or as the code's fork has it (``thesis_code=True``)."""
        if "tasks" in self.items and (not isinstance(env, str) or env in THESIS_TASKS):
            return {"thesis_code": True}
        return {}

    def update_order(self) -> tuple[str, str]:
        """``actor_first``: the order of an update round's two steps on its batch, by name: the critic, then the
        actor (Algorithm 2/3), or the actor first (the code)."""
        return ("actor", "critic") if "actor_first" in self.items else ("critic", "actor")

    def sample_transitions(self, buffer: MultiAgentReplayBuffer, batch_size: int) -> MultiAgentSamples:
        """``episode_sampling``: the batch of an update (eq 2.25: ``o, a, r, o' ~ U(R_i)``). The text: transitions
        uniformly. The code: a stored episode uniformly, then one of its steps, so that steps of short (successful)
        episodes and early steps are drawn more often."""
        if "episode_sampling" in self.items:
            return buffer.sample_episode_steps(batch_size)
        return buffer.sample(batch_size)

    def model_pairs(self, n_agents: int) -> list[tuple[int, int]]:
        """``first_model_only``: the agent models (i, j) that learn. The text: every agent's model of every other
        agent; the code: of every agent i's models, only the first."""
        pairs = [(i, j) for i in range(n_agents) for j in range(n_agents) if i != j]
        if "first_model_only" not in self.items:
            return pairs
        firsts: dict[int, int] = {}
        for i, j in pairs:
            firsts.setdefault(i, j)
        return list(firsts.items())

    def sample_model_round(
        self, buffer: MultiAgentReplayBuffer, n_batches: int, batch_size: int, window: int
    ) -> MultiAgentSamples:
        """``model_window_episodes``: the ``n_batches`` agent-model batches of a round (Algorithm 4), drawn at once
        before its first step, as one batch (batch k: entries ``k * batch_size`` on; the steps themselves draw
        nothing). The text: uniform over the last ``window`` stored transitions. The code: an episode of the last
        ``window`` episodes uniformly, then one of its steps."""
        if "model_window_episodes" in self.items:
            return buffer.sample_recent_episode_steps(n_batches * batch_size, window, n_batches=n_batches)
        return buffer.sample_recent_round(n_batches, batch_size, window)

    def model_temperature(self, exploration_temperature: float) -> float:
        """``model_temperature_one``: temperature of the agent-model density. The text: that of the exploration
        samples the models learn from; the code: always 1 (equal in the thesis's settings)."""
        return 1.0 if "model_temperature_one" in self.items else exploration_temperature

    def model_loss_scale(self, spec: AgentSpec, j: int) -> float:
        """``model_loss_mean``: factor of the loss of a model of agent j. The text: its sum over j's action
        sub-spaces (1); the code: their mean."""
        if "model_loss_mean" in self.items and spec.action_kinds[j] != BOX:
            return 1.0 / len(spec.action_splits[j])
        return 1.0

    def __repr__(self) -> str:
        return f"{type(self).__name__}(thesis_code_compat={self.selection!r})"


__all__ = ["ThesisSemantics"]
