"""Task registry: the thesis tasks, every mpe2 environment by its module name, and researchers' own tasks.

Own tasks are PettingZoo ``ParallelEnv`` factories, reached by the name they were registered under
(:func:`register_task`, e.g. in a module that ``--gym-packages`` imports) or by an entry point
``"package.module:function"`` (gymnasium's ``"module:Env"`` form), which is imported when it is first built.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable
from typing import Any

import mpe2
from mpe2.all_modules import mpe_environments
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils.conversions import aec_to_parallel

from sb3_marl.envs.particle_tasks import THESIS_SCENARIOS, ParticleTaskEnv

THESIS_TASKS: tuple[str, ...] = tuple(THESIS_SCENARIOS)

#: the installed mpe2's version: 1.1 and 1.2 are supported (1.2 renamed four environments, see MPE2_RENAMED)
MPE2_VERSION: str = mpe2.__version__

#: mpe2 module names of the installed version (e.g. ``simple_spread_v3`` on 1.1, ``simple_spread_v4`` on 1.2),
#: loaded unchanged in continuous-action mode.
MPE2_TASKS: tuple[str, ...] = tuple(sorted(name.split("/", 1)[-1] for name in mpe_environments))

#: mpe2 1.2's new names of 1.1's environments. ``simple_spread_v4`` and ``simple_tag_v4`` end an episode that
#: succeeds on its last cycle by termination (``_v3``: by truncation, the time limit first).
MPE2_RENAMED: dict[str, str] = {
    "simple_formation_v1": "simple_formation_v2",
    "simple_line_v1": "simple_line_v2",
    "simple_spread_v3": "simple_spread_v4",
    "simple_tag_v3": "simple_tag_v4",
}


def mpe2_task(stem: str) -> str:
    """The installed mpe2's module name of an environment, e.g. ``mpe2_task("simple_spread")`` is
    ``simple_spread_v3`` on mpe2 1.1 and ``simple_spread_v4`` on 1.2."""
    names = [name for name in MPE2_TASKS if name.rsplit("_v", 1)[0] == stem]
    if not names:
        raise ValueError(f"mpe2 {MPE2_VERSION} has no environment {stem!r}; mpe2 tasks: {', '.join(MPE2_TASKS)}")
    return names[-1]


#: tasks registered by :func:`register_task`: name -> ParallelEnv factory
_REGISTERED: dict[str, Callable[..., ParallelEnv]] = {}


def register_task(name: str, factory: Callable[..., ParallelEnv]) -> None:
    """Make an own task known by name, to :func:`make_parallel_env`, ``make_vec_env``, the algorithms' ``env``
    argument and the zoo (``--task name``, with ``--gym-packages`` naming the module that registers it).

    :param name: the task's name (not a thesis task's or an mpe2 module's; no ``/`` or ``:``)
    :param factory: a function of the task's keyword arguments (``--env-kwargs``) returning a new PettingZoo
        ``ParallelEnv``; both algorithms need the env to say its episode length (``max_cycles`` or
        ``max_episode_steps``, else their ``max_episode_steps=N``): their replay storage keeps whole episodes
    """
    if not isinstance(name, str) or not name or "/" in name or ":" in name:
        raise ValueError(f"a task name must be a non-empty string without '/' or ':', got {name!r}")
    if name in THESIS_TASKS or name in MPE2_TASKS:
        raise ValueError(f"task {name!r} is a built-in task; register an own task under another name")
    if not callable(factory):
        raise TypeError(f"the factory of task {name!r} must be callable, got {type(factory).__name__}")
    _REGISTERED[name] = factory


def is_entry_point(task: str) -> bool:
    """``"package.module:function"``: an own task given by where its factory lives."""
    module, sep, attr = task.partition(":")
    return bool(sep) and all(part.isidentifier() for part in module.split(".")) and attr.isidentifier()


def task_factory(task: str) -> Callable[..., ParallelEnv] | None:
    """The factory of an own task (registered, or an importable entry point); None for a built-in task. An entry
    point that cannot be imported is a ValueError naming it."""
    if task in _REGISTERED:
        return _REGISTERED[task]
    if not is_entry_point(task):
        return None
    module_name, _, attr = task.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ValueError(f"task {task!r}: cannot import module {module_name!r} ({err})") from None
    factory = getattr(module, attr, None)
    if not callable(factory):
        raise ValueError(f"task {task!r}: module {module_name!r} has no function {attr!r}")
    return factory


def unknown_task_message(task: str) -> str:
    message = (
        f"unknown task {task!r}; known tasks: {', '.join(known_tasks())}, or an own task: a name registered "
        "with sb3_marl.envs.register_task (--gym-packages imports the module that does) or 'package.module:function'"
    )
    renamed = MPE2_RENAMED.get(task) or {new: old for old, new in MPE2_RENAMED.items()}.get(task)
    if renamed in MPE2_TASKS:
        message = (
            f"task {task!r} is not in the installed mpe2 {MPE2_VERSION}, whose name for it is {renamed!r} "
            f"(mpe2 1.2 renamed {min(task, renamed)} to {max(task, renamed)}); known tasks: {', '.join(known_tasks())}"
        )
    return message


_THESIS_KWARGS = ("max_cycles", "render_mode", "dynamic_rescaling", "thesis_code")


def known_tasks() -> tuple[str, ...]:
    """The tasks known by name: the thesis's, mpe2's and the registered ones (entry points are not listed)."""
    return THESIS_TASKS + MPE2_TASKS + tuple(_REGISTERED)


def is_known_task(task: str) -> bool:
    """A task name :func:`make_parallel_env` takes: a known one or an entry point (not imported here)."""
    return isinstance(task, str) and (task in known_tasks() or is_entry_point(task))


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

    :param task: a thesis task (``speaker_listener``, ``reference``, ``spread``), an mpe2 module name
        (e.g. ``simple_spread_v3`` on mpe2 1.1, ``simple_spread_v4`` on 1.2; :data:`MPE2_TASKS`), an own task
        registered with :func:`register_task`, or an own task's entry point ``"package.module:function"``
    :param kwargs: passed to the environment (``max_cycles``, ``render_mode``, ``N`` where mpe2 has it, ...;
        the thesis tasks take ``thesis_code=True`` for the thesis code's version of the task, docs/deviations.md)
    :return: the environment
    """
    if not isinstance(task, str):
        raise TypeError(f"task must be a string, got {type(task).__name__}")
    factory = task_factory(task)
    if factory is not None:
        return _build_own_task(task, factory, kwargs)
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
    raise ValueError(unknown_task_message(task))


class OwnTaskBuilder:
    """An own task's factory with its name, as a function of the task's arguments: what a subprocess VecEnv pickles
    (a task registered by name in this process is unknown to a fresh subprocess; its factory is not)."""

    def __init__(self, task: str, factory: Callable[..., ParallelEnv]) -> None:
        self.task, self.factory = task, factory

    def __call__(self, **kwargs: Any) -> ParallelEnv:
        return _build_own_task(self.task, self.factory, kwargs)


def _build_own_task(task: str, factory: Callable[..., ParallelEnv], kwargs: dict[str, Any]) -> ParallelEnv:
    try:
        signature = inspect.signature(factory)
    except ValueError:  # no signature to check (a builtin): the call says
        signature = None
    if signature is not None:
        try:
            signature.bind(**kwargs)
        except TypeError as err:
            params = signature.parameters
            takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
            missing = [k for k in kwargs if k not in params and not takes_any]
            if not missing:
                raise ValueError(f"task {task!r}: {err}") from None
            hint = (
                "; to render it (enjoy --gif), give the factory a render_mode=None argument and pass it on to the env "
                "(PettingZoo's convention)"
                if "render_mode" in missing
                else ""
            )
            raise ValueError(
                f"task {task!r}: its factory {getattr(factory, '__name__', factory)}{signature} does not take "
                f"{', '.join(map(repr, missing))}{hint}"
            ) from None
    env = factory(**kwargs)
    if isinstance(env, AECEnv):  # PettingZoo's turn-based API: the same env, stepped in parallel
        env = aec_to_parallel(env)
    if not isinstance(env, ParallelEnv):
        raise TypeError(
            f"task {task!r}: its factory returned {type(env).__name__}, expected a PettingZoo ParallelEnv (or an "
            "AECEnv, which pettingzoo.utils.conversions.aec_to_parallel turns into one)"
        )
    return env
