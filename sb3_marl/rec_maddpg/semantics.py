"""Rec-MADDPG's items of the thesis text's and the thesis code's semantics (:mod:`sb3_marl.maddpg.semantics` has
items 1-8, which Rec-MADDPG shares):

9. :meth:`~RecThesisText.sample_episodes`: episodes zero-padded to the full episode length (the text: to the longest
   of the batch; the padding is masked out either way, except where the code's losses count it, item 3).
10. :meth:`~RecThesisText.target_q_next`: the target critic rerun from its initial state over the next steps only
    (the text: its state carried along the real episode, one step branched off it).
11. :meth:`~RecThesisText.q_own_action`: the critic rerun along the episode with the agent's action replaced at every
    step, its states detached between steps (the text: one step branched from the real-episode state).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch as th

from sb3_marl.common.buffers import MultiAgentReplayBuffer, MultiAgentSamples
from sb3_marl.maddpg.semantics import ThesisCode, ThesisText
from sb3_marl.rec_maddpg.policies import RecurrentNet, StackedRecurrent


class RecThesisText(ThesisText):
    """Rec-MADDPG as the thesis text writes it (the default)."""

    #: recurrent actors (the thesis's future work, §5) can run with these semantics
    recurrent_actors = True

    def sample_episodes(self, buffer: MultiAgentReplayBuffer, batch_size: int) -> MultiAgentSamples:
        """9. The batch of an update (eq 3.2): whole episodes uniformly, zero-padded to the longest, with a mask."""
        return buffer.sample_episodes(batch_size)

    def target_q_next(
        self, critics_target: Sequence[RecurrentNet], stored_inputs: th.Tensor, next_inputs: th.Tensor
    ) -> th.Tensor:
        """10. ``Q'_i(o_{t+1}, a', h_t)`` of eq 3.3 for every step t: the target critic's state ``h_t`` carried
        along the stored episode (``o_1..o_t`` with the stored actions), then one step with ``(o_{t+1}, a')``
        branched off it, for all (b, t) and all agents at once.

        :param stored_inputs: each critic's input of the stored steps ``(n, B, L, in)``
        :param next_inputs: its input of the next steps with the target actions ``(n, B, L, in)``
        :return: ``(n, B, L, 1)``
        """
        critics = StackedRecurrent(critics_target)
        h, c = critics.states(stored_inputs)
        return critics.step(next_inputs, h[:, :, 1:], c[:, :, 1:])

    def q_own_action(
        self, critics: Sequence[RecurrentNet], stored_inputs: th.Tensor, branch_inputs: th.Tensor
    ) -> th.Tensor:
        """11. ``Q_i(o_t, a_-i, mu_i(o_t), h_{t-1})`` of eq 3.6 for every step t: one step with agent i's action
        replaced, branched from the critic's state ``h_{t-1}`` along the stored episode, for all (b, t) at once.

        :param stored_inputs: each critic's input of the stored steps ``(n, B, L, in)``
        :param branch_inputs: the same with agent i's own action replaced by its actor's
        :return: ``(n, B, L, 1)``, differentiable in ``branch_inputs``
        """
        stacked = StackedRecurrent(critics)
        h, c = stacked.states(stored_inputs)
        return stacked.step(branch_inputs, h[:, :, :-1], c[:, :, :-1])


class RecThesisCode(ThesisCode):
    """Rec-MADDPG as the thesis code runs it (``thesis_code_compat=True``): items 1-11."""

    #: the thesis code has no recurrent actors
    recurrent_actors = False

    def sample_episodes(self, buffer: MultiAgentReplayBuffer, batch_size: int) -> MultiAgentSamples:
        """9. Whole episodes, zero-padded to the full episode length."""
        return buffer.sample_episodes(batch_size, pad_to_max=True)

    def target_q_next(
        self, critics_target: Sequence[RecurrentNet], stored_inputs: th.Tensor, next_inputs: th.Tensor
    ) -> th.Tensor:
        """10. ``Q'_i`` of each target critic rerun from its learned initial state over the next steps."""
        return th.stack([critic.sequence(x)[0] for critic, x in zip(critics_target, next_inputs)])

    def q_own_action(
        self, critics: Sequence[RecurrentNet], stored_inputs: th.Tensor, branch_inputs: th.Tensor
    ) -> th.Tensor:
        """11. ``Q_i`` of each critic rerun along the episode with ``a_i := mu_i(o_s)`` at every step, its states
        detached between steps."""
        q_all = []
        for critic, x in zip(critics, branch_inputs):
            h, c = critic.initial_state((x.shape[0],))
            steps = []
            for t in range(x.shape[1]):
                q_t, h, c = critic.step(x[:, t], h.detach(), c.detach())
                steps.append(q_t)
            q_all.append(th.stack(steps, dim=1))
        return th.stack(q_all)


__all__ = ["RecThesisCode", "RecThesisText"]
