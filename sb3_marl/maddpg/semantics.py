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
- ``model_window_episodes``: :meth:`~ThesisSemantics.sample_model_batches`, the agent models' recent window counts
  episodes, and an episode of it is drawn uniformly, then a step.
- ``model_temperature_one``: :meth:`~ThesisSemantics.model_temperature`, the agent-model density at temperature 1
  (the text: the exploration temperature).
- ``model_loss_mean``: :meth:`~ThesisSemantics.model_loss_scale`, the agent-model loss averaged over an action's
  sub-spaces (the text: summed).
- ``whole_action_noise``: :attr:`~ThesisSemantics.action_noise_per_subspace`, the observation model resamples
  another agent's whole action vector as one simplex (the text: each sub-space).
- ``redraw_noise``: :attr:`~ThesisSemantics.redraw_noise`, new draws of the noise at every sample on the current
  observations, the next observations exact (the text: one draw per stored transition, next observations included).
- ``tasks``: :attr:`~ThesisSemantics.thesis_code_tasks`, a thesis task given by name is built as the code's env fork
  has it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any, ClassVar

import numpy as np

from sb3_marl.common.buffers import MultiAgentReplayBuffer, MultiAgentSamples, join_batches
from sb3_marl.common.thesis_code_items import canonical, select_items
from sb3_marl.envs.agents import BOX, AgentSpec

#: one update step of all agents on a batch (the critic step or the actor step), returning its statistics
UpdateStep = Callable[[MultiAgentSamples], dict[str, Any]]


class ThesisSemantics:
    """MADDPG's choices: the thesis text's, except for the thesis code's ``items``.

    :param items: names of the thesis code's items (:func:`~sb3_marl.common.thesis_code_items.select_items` of a
        ``thesis_code_compat`` value gives them, checked)
    """

    #: whether the items are Rec-MADDPG's (its own two and the loss padding) or MADDPG's
    recurrent: ClassVar[bool] = False
    #: the thesis code's loss padding (item ``loss_padding``): its MSE over all steps of the padded batch, its
    #: masked Q averaged over all steps, its logit regularizer unmasked
    CODE_LOSS_PADDING: ClassVar[dict[str, str]] = {"critic": "include", "actor_q": "zero", "actor_reg": "include"}
    TEXT_LOSS_PADDING: ClassVar[dict[str, str]] = {"critic": "exclude", "actor_q": "exclude", "actor_reg": "exclude"}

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
    def action_noise_per_subspace(self) -> bool:
        """``whole_action_noise``: the observation model draws each action sub-space of another agent separately."""
        return "whole_action_noise" not in self.items

    @property
    def redraw_noise(self) -> bool:
        """``redraw_noise``: the observation model's draws are stored with each transition (False) or drawn anew at
        every sample (True)."""
        return "redraw_noise" in self.items

    @property
    def loss_padding(self) -> dict[str, str]:
        """``loss_padding`` (Rec-MADDPG): how each loss term treats padded steps of episode batches
        (``MADDPG._batch_mean``): excluded (the text) or counted as the code counts them."""
        return self.CODE_LOSS_PADDING if "loss_padding" in self.items else self.TEXT_LOSS_PADDING

    @property
    def thesis_code_tasks(self) -> bool:
        """``tasks``: a thesis task given by name is built as the text has it (False) or as the code's fork has it."""
        return "tasks" in self.items

    def update_order(self, critic_step: UpdateStep, actor_step: UpdateStep) -> tuple[UpdateStep, UpdateStep]:
        """``actor_first``: the order of an update round's two steps on its batch. The text: the critic, then the
        actor (Algorithm 2/3); the code: the actor first."""
        if "actor_first" in self.items:
            return actor_step, critic_step
        return critic_step, actor_step

    def sample_transitions(self, buffer: MultiAgentReplayBuffer, batch_size: int) -> MultiAgentSamples:
        """``episode_sampling``: the batch of an update (eq 2.25: ``o, a, r, o' ~ U(R_i)``). The text: transitions
        uniformly. The code: a stored episode uniformly, then one of its steps, so that steps of short (successful)
        episodes and early steps are drawn more often."""
        if "episode_sampling" not in self.items:
            return buffer.sample(batch_size)
        stored = np.flatnonzero(buffer.lengths > 0)
        if len(stored) == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        return _one_step_of_each(buffer, stored[buffer.rng.integers(0, len(stored), size=batch_size)])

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

    def sample_model_batch(self, buffer: MultiAgentReplayBuffer, batch_size: int, window: int) -> MultiAgentSamples:
        """``model_window_episodes``: an agent-model batch (Algorithm 4). The text: uniform over the last ``window``
        stored transitions. The code: an episode of the last ``window`` episodes uniformly, then one of its steps."""
        if "model_window_episodes" not in self.items:
            return buffer.sample_recent(batch_size, window)
        # rows in allocation order, newest first: the running episodes' rows, then the finished ones before them
        back = (buffer.pos - 1 - np.arange(min(int(window), buffer.n_episodes))) % buffer.n_episodes
        recent = back[buffer.lengths[back] > 0]
        if len(recent) == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        return _one_step_of_each(buffer, recent[buffer.rng.integers(0, len(recent), size=batch_size)])

    def sample_model_batches(
        self, buffer: MultiAgentReplayBuffer, n_batches: int, batch_size: int, window: int
    ) -> list[MultiAgentSamples]:
        """``model_window_episodes``: the ``n_batches`` agent-model batches of a round (Algorithm 4), drawn at once
        before its first step (the same draws as :meth:`sample_model_batch` before each step: the steps themselves
        draw nothing)."""
        if "model_window_episodes" not in self.items:
            return buffer.sample_recent_batches(n_batches, batch_size, window)
        return [self.sample_model_batch(buffer, batch_size, window) for _ in range(n_batches)]

    def sample_model_round(
        self, buffer: MultiAgentReplayBuffer, n_batches: int, batch_size: int, window: int
    ) -> MultiAgentSamples:
        """:meth:`sample_model_batches` as one batch (batch k: entries ``k * batch_size`` on), the same draws."""
        if "model_window_episodes" not in self.items:
            return buffer.sample_recent_round(n_batches, batch_size, window)
        return join_batches(self.sample_model_batches(buffer, n_batches, batch_size, window))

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


def _one_step_of_each(buffer: MultiAgentReplayBuffer, rows: np.ndarray) -> MultiAgentSamples:
    """The thesis code's step of each drawn episode, ``randint(max_episode_steps) % length``, as transitions."""
    steps = buffer.rng.integers(0, buffer.max_episode_steps, size=len(rows)) % buffer.lengths[rows]
    return buffer.transitions(rows, steps)


__all__ = ["ThesisSemantics", "UpdateStep"]
