"""Task registry: the thesis tasks and every mpe2 environment by its module name."""

from __future__ import annotations

import importlib
import inspect
from typing import Any

from pettingzoo import ParallelEnv

from sb3_marl.envs.particle_tasks import THESIS_SCENARIOS, ParticleTaskEnv

THESIS_TASKS: tuple[str, ...] = tuple(THESIS_SCENARIOS)

#: mpe2 module names (e.g. ``simple_spread_v3``), loaded unchanged in continuous-action mode.
MPE2_TASKS: tuple[str, ...] = (
    "collect_treasure_v1",
    "simple_adversary_v3",
    "simple_crypto_v3",
    "simple_formation_v1",
    "simple_line_v1",
    "simple_push_v3",
    "simple_reference_v3",
    "simple_speaker_listener_v4",
    "simple_spread_v3",
    "simple_tag_v3",
    "simple_v3",
    "simple_world_comm_v3",
)

_THESIS_KWARGS = ("max_cycles", "render_mode", "dynamic_rescaling")


def known_tasks() -> tuple[str, ...]:
    return THESIS_TASKS + MPE2_TASKS


def _check_kwargs(task: str, kwargs: dict[str, Any], accepted: tuple[str, ...]) -> None:
    unknown = sorted(set(kwargs) - set(accepted))
    if unknown:
        raise ValueError(f"unknown argument(s) {unknown} for task {task!r}; accepted: {sorted(accepted)}")
    if "max_cycles" in kwargs:
        value = kwargs["max_cycles"]
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"max_cycles must be a positive integer, got {value!r}")
    if kwargs.get("render_mode") not in (None, "rgb_array", "human"):
        raise ValueError(f"render_mode must be None, 'rgb_array' or 'human', got {kwargs['render_mode']!r}")


def make_parallel_env(task: str, **kwargs: Any) -> ParallelEnv:
    """Create a task as a PettingZoo ``ParallelEnv`` with continuous (soft) actions.

    :param task: a thesis task (``speaker_listener``, ``reference``, ``spread``) or an mpe2 module name
        (e.g. ``simple_spread_v3``)
    :param kwargs: passed to the environment (``max_cycles``, ``render_mode``, ``N`` where mpe2 has it, ...)
    :return: the environment
    """
    if not isinstance(task, str):
        raise TypeError(f"task must be a string, got {type(task).__name__}")
    if task in THESIS_SCENARIOS:
        _check_kwargs(task, kwargs, _THESIS_KWARGS)
        return ParticleTaskEnv(task, **kwargs)
    if task in MPE2_TASKS:
        module = importlib.import_module(f"mpe2.{task}")
        accepted = tuple(p for p in inspect.signature(module.raw_env.__init__).parameters if p != "self")
        if kwargs.get("continuous_actions", True) is not True:
            raise ValueError(
                f"task {task!r} is used in continuous-action mode (soft action vectors); "
                "continuous_actions=False is not supported"
            )
        kwargs = {k: v for k, v in kwargs.items() if k != "continuous_actions"}
        _check_kwargs(task, kwargs, tuple(p for p in accepted if p != "continuous_actions"))
        return module.parallel_env(continuous_actions=True, **kwargs)
    raise ValueError(f"unknown task {task!r}; known tasks: {', '.join(known_tasks())}")
