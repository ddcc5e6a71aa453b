"""The names of the thesis code's items: what ``thesis_code_compat`` may select, one at a time or in groups.

``thesis_code_compat`` takes ``False`` (the thesis text, the default), ``True`` (every item: the thesis code), one
name, a comma-separated string of names, or a list of names. A name is an item (one row of docs/deviations.md) or a
group of items. Rec-MADDPG has two items of its own. Only the standard library here: the zoo checks a selection
before torch is imported.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

#: every item of MADDPG (and Rec-MADDPG), in the order of docs/deviations.md's rows, with the row it switches
ITEMS: dict[str, str] = {
    "actor_first": "update order: the actor step before the critic step",
    "redraw_noise": "noise on the others' data redrawn at every sample; next observations exact",
    "whole_action_noise": "action noise: another agent's whole action vector resampled as one simplex",
    "episode_sampling": "transition sampling: a stored episode uniformly, then its step randint(25) % length",
    "model_window_episodes": "agent-model window: the most recent 5000 episodes, one uniformly, then a step",
    "model_temperature_one": "agent-model likelihood: the Gumbel-Softmax density at temperature 1",
    "model_loss_mean": "agent-model loss averaged over the action sub-spaces",
    "first_model_only": "agent models trained: only the first modelled agent of each agent",
    "tasks": "the tasks as the code's env fork has them (a thesis task given by name)",
}
#: Rec-MADDPG's own items
REC_ITEMS: dict[str, str] = {
    "loss_padding": "loss normalisation: episode batches padded to 25 steps, the padding counted in the losses",
    "target_from_h0": "target hidden state (eq 3.3): the target critic rerun from h0 over the next steps only",
    "actor_rerun_detached": "actor-loss hidden state (eq 3.6): the critic rerun with a_i := mu_i(o_s), states detached",
}
#: groups of items: ``tasks`` (the env fork), ``noise`` (the observation model's layout and draws), ``algorithm``
#: (every other item of the update)
GROUPS: dict[str, tuple[str, ...]] = {
    "tasks": ("tasks",),
    "noise": ("whole_action_noise", "redraw_noise"),
    "algorithm": (
        "actor_first",
        "episode_sampling",
        "loss_padding",
        "first_model_only",
        "model_window_episodes",
        "model_temperature_one",
        "model_loss_mean",
        "target_from_h0",
        "actor_rerun_detached",
    ),
}


def algorithm_items(recurrent: bool) -> tuple[str, ...]:
    """Every item of MADDPG (``recurrent=False``) or of Rec-MADDPG, in the order of :data:`ITEMS`."""
    return (*ITEMS, *REC_ITEMS) if recurrent else tuple(ITEMS)


def _names(selection: object) -> list[str] | None:
    """The names of a selection that is not a bool; None when it is of no accepted type."""
    if isinstance(selection, str):
        return [name.strip() for name in selection.split(",") if name.strip()]
    if isinstance(selection, (list, tuple, set, frozenset)) and all(isinstance(n, str) for n in selection):
        return [name.strip() for name in selection]
    return None


def accepted_line(recurrent: bool) -> str:
    """What ``thesis_code_compat`` accepts, in one line."""
    items = algorithm_items(recurrent)
    groups = [g for g, members in GROUPS.items() if any(m in items for m in members)]
    return (
        f"True (all of them), False (none), or a name or list of names of groups ({', '.join(groups)}) and "
        f"items ({', '.join(items)})"
    )


def select_items(selection: object, recurrent: bool) -> frozenset[str]:
    """The items a ``thesis_code_compat`` value selects for MADDPG (``recurrent=False``) or Rec-MADDPG.

    :raises ValueError: a value of another type, or an unknown name (the message lists the accepted ones)
    """
    items = algorithm_items(recurrent)
    if isinstance(selection, bool) or type(selection).__name__ == "bool_":  # numpy's bool of a loaded model
        return frozenset(items) if bool(selection) else frozenset()
    names = _names(selection)
    if names is None:
        raise ValueError(f"thesis_code_compat must be {accepted_line(recurrent)}; got {selection!r}")
    chosen: set[str] = set()
    for name in names:
        if name in GROUPS:
            chosen.update(m for m in GROUPS[name] if m in items)
        elif name in items:
            chosen.add(name)
        else:
            other = " (an item of Rec-MADDPG only)" if name in REC_ITEMS else ""
            raise ValueError(f"thesis_code_compat: unknown name {name!r}{other}; accepted: {accepted_line(recurrent)}")
    return frozenset(chosen)


def canonical(items: Iterable[str], recurrent: bool) -> bool | list[str]:
    """A selection as a model records it: ``False`` (none), ``True`` (all) or its items in :data:`ITEMS` order."""
    chosen = set(items)
    everything = algorithm_items(recurrent)
    if not chosen:
        return False
    if chosen == set(everything):
        return True
    return [name for name in everything if name in chosen]


def selection_label(selection: object) -> str:
    """A selection as a short name for run folders and reports: ``all``, ``none``, or its names joined by ``+``
    (``["noise", "algorithm"]`` -> ``noise+algorithm``)."""
    if isinstance(selection, bool) or type(selection).__name__ == "bool_":
        return "all" if bool(selection) else "none"
    names: Sequence[str] = _names(selection) or []
    return "+".join(names) if names else "none"


__all__ = ["GROUPS", "ITEMS", "REC_ITEMS", "accepted_line", "algorithm_items", "canonical", "select_items"]
