"""Rec-MADDPG's items of the thesis code (:mod:`sb3_marl.maddpg.semantics` has MADDPG's, which Rec-MADDPG shares):

- ``loss_padding``: :meth:`~RecThesisSemantics.sample_episodes` pads episodes to the full episode length (the
  text: to the longest of the batch), and the losses count the padding as the code does
  (:attr:`~sb3_marl.maddpg.semantics.ThesisSemantics.loss_padding`; the text: masked out).
- ``target_from_h0``: :meth:`~RecThesisSemantics.target_q_next`, the target critic rerun from its initial state
  over the next steps only (the text: its state carried along the real episode, one step branched off it).
- ``actor_rerun_detached``: :meth:`~RecThesisSemantics.q_own_action`, the critic rerun along the episode with the
  agent's action replaced at every step, its states detached between steps (the text: one step branched from the
  real-episode state).
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th

from sb3_marl.common.buffers import MultiAgentReplayBuffer, MultiAgentSamples
from sb3_marl.common.thesis_code_items import algorithm_items
from sb3_marl.maddpg.semantics import ThesisSemantics
from sb3_marl.rec_maddpg.recurrent import RecurrentCritics


class RecThesisSemantics(ThesisSemantics):
    """Rec-MADDPG's choices: the thesis text's, except for the thesis code's ``items``."""

    recurrent: ClassVar[bool] = True

    def check_policy_kwargs(self, policy_kwargs: dict[str, Any] | None) -> None:
        """Recurrent actors and recurrent agent models (the thesis's future work, §5) run with any selection but the
        whole thesis code (``thesis_code_compat=True``), which has neither: a ValueError says so."""
        whole_code = self.items == frozenset(algorithm_items(recurrent=True))
        for key, what in (
            ("recurrent_actor", "recurrent actors"),
            ("recurrent_agent_models", "recurrent agent models"),
        ):
            if (policy_kwargs or {}).get(key) and whole_code:
                raise ValueError(
                    f"{key}=True cannot run with thesis_code_compat=True: the thesis code has no {what} (a list of its "
                    "items can)"
                )

    def sample_episodes(self, buffer: MultiAgentReplayBuffer, batch_size: int) -> MultiAgentSamples:
        """``loss_padding``: the batch of an update (eq 3.2), whole episodes uniformly with a mask, zero-padded to
        the longest of the batch (the text) or to the full episode length (the code)."""
        return buffer.sample_episodes(batch_size, pad_to_max="loss_padding" in self.items)

    def target_q_next(
        self, critics_target: RecurrentCritics, stored_inputs: th.Tensor, next_inputs: th.Tensor
    ) -> th.Tensor:
        """``target_from_h0``: ``Q'_i(o_{t+1}, a', h_t)`` of eq 3.3 for every step t: the target critic's state
        ``h_t`` carried along the stored episode, then one step with ``(o_{t+1}, a')`` branched off it (the text,
        :meth:`~RecurrentCritics.branched_after`), or each target critic rerun from its learned initial state over the
        next steps (the code, :meth:`~RecurrentCritics.from_initial_state`).

        :param stored_inputs: each critic's input of the stored steps ``(n, B, L, in)``
        :param next_inputs: its input of the next steps with the target actions ``(n, B, L, in)``
        :return: ``(n, B, L, 1)``
        """
        if "target_from_h0" in self.items:
            return critics_target.from_initial_state(next_inputs)
        return critics_target.branched_after(stored_inputs, next_inputs)

    def q_own_action(self, critics: RecurrentCritics, stored_inputs: th.Tensor, branch_inputs: th.Tensor) -> th.Tensor:
        """``actor_rerun_detached``: ``Q_i(o_t, a_-i, mu_i(o_t), h_{t-1})`` of eq 3.6 for every step t: one step with
        agent i's action replaced, branched from the critic's state ``h_{t-1}`` along the stored episode (the text,
        :meth:`~RecurrentCritics.branched_before`), or each critic rerun along the episode with ``a_i := mu_i(o_s)``
        at every step, its states detached between steps (the code, :meth:`~RecurrentCritics.rerun_detached`).

        :param stored_inputs: each critic's input of the stored steps ``(n, B, L, in)``
        :param branch_inputs: the same with agent i's own action replaced by its actor's
        :return: ``(n, B, L, 1)``, differentiable in ``branch_inputs``
        """
        if "actor_rerun_detached" in self.items:
            return critics.rerun_detached(branch_inputs)
        return critics.branched_before(stored_inputs, branch_inputs)


__all__ = ["RecThesisSemantics"]
