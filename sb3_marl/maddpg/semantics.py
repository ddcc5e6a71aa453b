"""The thesis text's semantics and the thesis code's (``thesis_code_compat=True``), each one object.

An algorithm picks its object once, when it is set up (``MADDPG.semantics``, from its ``semantics_classes``), and
asks it at every place where the text and the code differ; no other module tests ``thesis_code_compat``.
:class:`ThesisText` is the default; :class:`ThesisCode` changes the numbered items below, which
[docs/deviations.md](../../docs/deviations.md) explains one by one (``tests/test_method.py`` checks the ones that change
numbers). Rec-MADDPG adds its items 9-11 in
:mod:`sb3_marl.rec_maddpg.semantics`.

1. :meth:`~ThesisText.update_order`: the actor step before the critic step (Algorithm 2/3: critic first).
2. :meth:`~ThesisText.sample_transitions`: an episode uniformly, then one of its steps (the text: transitions
   uniformly).
3. :attr:`~ThesisText.loss_padding`: padded steps of the episode batches count in the losses (the text: excluded).
4. :meth:`~ThesisText.model_pairs`: only the first modelled agent of every agent learns (a bug of the code, kept).
5. :meth:`~ThesisText.sample_model_batches`: the agent models' recent window counts episodes, and an episode of it
   is drawn uniformly, then a step.
6. :meth:`~ThesisText.model_temperature`: the agent-model density at temperature 1 (the text: the exploration
   temperature).
7. :meth:`~ThesisText.model_loss_scale`: the agent-model loss averaged over an action's sub-spaces (the text: summed).
8. :attr:`~ThesisText.action_noise_per_subspace`, :attr:`~ThesisText.redraw_noise`: the observation model resamples
   another agent's whole action vector as one simplex, with new draws at every sample (the text: each sub-space, one
   draw per stored transition).

And the tasks: a thesis task given by name is built as the code's env fork has it
(:attr:`~ThesisText.thesis_code_tasks`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from sb3_marl.common.buffers import MultiAgentReplayBuffer, MultiAgentSamples, join_batches
from sb3_marl.envs.agents import BOX, AgentSpec

#: one update step of all agents on a batch (the critic step or the actor step), returning its statistics
UpdateStep = Callable[[MultiAgentSamples], dict[str, Any]]


class ThesisText:
    """The method as the thesis text writes it (the default)."""

    #: whether ``thesis_code_compat`` asked for this object
    thesis_code_compat = False
    #: 8. the observation model draws each action sub-space of another agent separately
    action_noise_per_subspace = True
    #: 8. the observation model's draws are stored with each transition (False) or drawn anew at every sample
    redraw_noise = False
    #: 3. how each loss term treats padded steps of episode batches (``MADDPG._batch_mean``): excluded
    loss_padding: dict[str, str] = {"critic": "exclude", "actor_q": "exclude", "actor_reg": "exclude"}
    #: a thesis task given by name is built as the text has it (False) or as the code's env fork has it (True)
    thesis_code_tasks = False

    def update_order(self, critic_step: UpdateStep, actor_step: UpdateStep) -> tuple[UpdateStep, UpdateStep]:
        """1. The order of an update round's two steps on its batch: the critic, then the actor (Algorithm 2/3)."""
        return critic_step, actor_step

    def sample_transitions(self, buffer: MultiAgentReplayBuffer, batch_size: int) -> MultiAgentSamples:
        """2. The batch of an update (eq 2.25: ``o, a, r, o' ~ U(R_i)``): transitions uniformly."""
        return buffer.sample(batch_size)

    def model_pairs(self, n_agents: int) -> list[tuple[int, int]]:
        """4. The agent models (i, j) that learn: every agent's model of every other agent."""
        return [(i, j) for i in range(n_agents) for j in range(n_agents) if i != j]

    def sample_model_batch(self, buffer: MultiAgentReplayBuffer, batch_size: int, window: int) -> MultiAgentSamples:
        """5. An agent-model batch (Algorithm 4): uniform over the last ``window`` stored transitions."""
        return buffer.sample_recent(batch_size, window)

    def sample_model_batches(
        self, buffer: MultiAgentReplayBuffer, n_batches: int, batch_size: int, window: int
    ) -> list[MultiAgentSamples]:
        """5. The ``n_batches`` agent-model batches of a round (Algorithm 4), drawn at once before its first step (the
        same draws as :meth:`sample_model_batch` before each step: the steps themselves draw nothing)."""
        return buffer.sample_recent_batches(n_batches, batch_size, window)

    def sample_model_round(
        self, buffer: MultiAgentReplayBuffer, n_batches: int, batch_size: int, window: int
    ) -> MultiAgentSamples:
        """:meth:`sample_model_batches` as one batch (batch k: entries ``k * batch_size`` on), the same draws."""
        return buffer.sample_recent_round(n_batches, batch_size, window)

    def model_temperature(self, exploration_temperature: float) -> float:
        """6. Temperature of the agent-model density: that of the exploration samples the models learn from."""
        return exploration_temperature

    def model_loss_scale(self, spec: AgentSpec, j: int) -> float:
        """7. Factor of the loss of a model of agent j: its sum over j's action sub-spaces (1)."""
        return 1.0

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class ThesisCode(ThesisText):
    """The method as the thesis code runs it (``thesis_code_compat=True``): items 1-8 and its tasks."""

    thesis_code_compat = True
    action_noise_per_subspace = False
    redraw_noise = True
    #: the code's MSE over all steps of the padded batch, its masked Q averaged over all steps, its logit
    #: regularizer unmasked
    loss_padding = {"critic": "include", "actor_q": "zero", "actor_reg": "include"}
    thesis_code_tasks = True

    def update_order(self, critic_step: UpdateStep, actor_step: UpdateStep) -> tuple[UpdateStep, UpdateStep]:
        """1. The actor step first."""
        return actor_step, critic_step

    def sample_transitions(self, buffer: MultiAgentReplayBuffer, batch_size: int) -> MultiAgentSamples:
        """2. A stored episode uniformly, then one of its steps: steps of short (successful) episodes and early steps
        are drawn more often than under the text's rule."""
        stored = np.flatnonzero(buffer.lengths > 0)
        if len(stored) == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        return _one_step_of_each(buffer, stored[buffer.rng.integers(0, len(stored), size=batch_size)])

    def model_pairs(self, n_agents: int) -> list[tuple[int, int]]:
        """4. Of every agent i's models (i, j), only the first learns."""
        firsts: dict[int, int] = {}
        for i, j in super().model_pairs(n_agents):
            firsts.setdefault(i, j)
        return list(firsts.items())

    def sample_model_batch(self, buffer: MultiAgentReplayBuffer, batch_size: int, window: int) -> MultiAgentSamples:
        """5. An episode of the last ``window`` episodes uniformly, then one of its steps."""
        # rows in allocation order, newest first: the running episodes' rows, then the finished ones before them
        back = (buffer.pos - 1 - np.arange(min(int(window), buffer.n_episodes))) % buffer.n_episodes
        recent = back[buffer.lengths[back] > 0]
        if len(recent) == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        return _one_step_of_each(buffer, recent[buffer.rng.integers(0, len(recent), size=batch_size)])

    def sample_model_batches(
        self, buffer: MultiAgentReplayBuffer, n_batches: int, batch_size: int, window: int
    ) -> list[MultiAgentSamples]:
        """5. :meth:`sample_model_batch` ``n_batches`` times."""
        return [self.sample_model_batch(buffer, batch_size, window) for _ in range(n_batches)]

    def sample_model_round(
        self, buffer: MultiAgentReplayBuffer, n_batches: int, batch_size: int, window: int
    ) -> MultiAgentSamples:
        return join_batches(self.sample_model_batches(buffer, n_batches, batch_size, window))

    def model_temperature(self, exploration_temperature: float) -> float:
        """6. Always 1 (equal to the text's in the thesis's settings, where the exploration temperature is 1)."""
        return 1.0

    def model_loss_scale(self, spec: AgentSpec, j: int) -> float:
        """7. The mean over j's action sub-spaces."""
        return 1.0 / len(spec.action_splits[j]) if spec.action_kinds[j] != BOX else 1.0


def _one_step_of_each(buffer: MultiAgentReplayBuffer, rows: np.ndarray) -> MultiAgentSamples:
    """The thesis code's step of each drawn episode, ``randint(max_episode_steps) % length``, as transitions."""
    steps = buffer.rng.integers(0, buffer.max_episode_steps, size=len(rows)) % buffer.lengths[rows]
    return buffer.transitions(rows, steps)


__all__ = ["ThesisCode", "ThesisText", "UpdateStep"]
