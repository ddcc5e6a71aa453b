"""``make_vec_env``: a task as an SB3 VecEnv, on the batched NumPy simulator or on mpe2 (the reference path)."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import gymnasium as gym
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils.conversions import aec_to_parallel
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from sb3_marl.envs.adapter import MultiAgentEnv
from sb3_marl.envs.batched import BatchedParticleVecEnv, batched_unsupported
from sb3_marl.envs.registry import OwnTaskBuilder, make_parallel_env, task_factory
from sb3_marl.envs.wrappers import EnvWrapperSpec, parallel_env_wrapper

EnvSource = str | ParallelEnv | Callable[[], ParallelEnv]
BACKENDS = ("auto", "batched", "mpe2")


def _make_parallel(
    source: EnvSource, env_kwargs: dict[str, Any], wrap: Callable[[ParallelEnv], ParallelEnv] | None = None
) -> ParallelEnv:
    if isinstance(source, str):
        env = make_parallel_env(source, **env_kwargs)
    elif isinstance(source, ParallelEnv):
        env = source
    elif callable(source):
        env = source(**env_kwargs)
        if isinstance(env, AECEnv):  # PettingZoo's turn-based API: the same env, stepped in parallel
            env = aec_to_parallel(env)
        if not isinstance(env, ParallelEnv):
            raise TypeError(f"the env factory returned {type(env).__name__}, expected a PettingZoo ParallelEnv")
    else:
        env = None
    if env is not None:
        return env if wrap is None else wrap(env)
    raise TypeError(
        f"cannot build an environment from {type(source).__name__}; give a task name, a PettingZoo ParallelEnv "
        "or a function returning one"
    )


def make_vec_env(
    task_or_env: EnvSource,
    n_envs: int = 1,
    seed: int | None = None,
    vec_env_cls: type[VecEnv] = DummyVecEnv,
    monitor_dir: str | None = None,
    vec_env_kwargs: dict[str, Any] | None = None,
    backend: str = "auto",
    env_wrapper: EnvWrapperSpec | None = None,
    **env_kwargs: Any,
) -> VecEnv:
    """An SB3 VecEnv of ``n_envs`` copies of a task.

    ``backend="mpe2"`` builds a ``vec_env_cls`` of ``Monitor(MultiAgentEnv(parallel_env))``: the Monitor's
    episode return is the mean-agent return; ``is_success`` is recorded at episode end. ``backend="batched"``
    builds a :class:`~sb3_marl.envs.batched.BatchedParticleVecEnv`, which simulates all copies at once in NumPy
    with the same spaces, rewards and ``info`` contract (the thesis tasks and their three mpe2 originals).
    ``"auto"`` (default) takes the batched backend where it implements the task and the arguments (no
    ``monitor_dir``, ``render_mode``, ``env_wrapper``, ``vec_env_cls`` other than ``DummyVecEnv``, or a ParallelEnv
    source), else mpe2.

    :param task_or_env: a task name, a function returning a ParallelEnv, or one ParallelEnv (``n_envs=1``)
    :param n_envs: number of copies
    :param seed: copy ``k`` is seeded with ``seed + k`` at its first reset
    :param vec_env_cls: ``DummyVecEnv`` (every copy in this process) or ``SubprocVecEnv`` (each copy in a process
        of its own, for slow simulators; an own task's factory is sent to them, so a task registered by name works)
    :param monitor_dir: where Monitor writes its CSV files (none when ``None``)
    :param vec_env_kwargs: passed to ``vec_env_cls``
    :param backend: ``"auto"``, ``"batched"`` or ``"mpe2"``
    :param env_wrapper: wrappers applied to each ``ParallelEnv`` before the adapter, in rl_zoo3's ``env_wrapper``
        format (e.g. ``{"supersuit.frame_stack_v1": {"stack_size": 3}}``, see :mod:`sb3_marl.envs.wrappers`) or a
        function of a ParallelEnv; the batched backend applies none, so a wrapped task uses the mpe2 path
    :param env_kwargs: passed to the task (``max_cycles``, ``render_mode``, ...)
    """
    if isinstance(n_envs, bool) or not isinstance(n_envs, int) or n_envs < 1:
        raise ValueError(f"n_envs must be a positive integer, got {n_envs!r}")
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; accepted: {', '.join(BACKENDS)}")
    wrap = parallel_env_wrapper(env_wrapper)
    if isinstance(task_or_env, str):
        # Fail here, with the registry's message, rather than inside a subprocess or the batched backend.
        _make_parallel(task_or_env, env_kwargs, wrap).close()
    if backend != "mpe2":
        reason = _batched_unavailable(task_or_env, env_kwargs, vec_env_cls, monitor_dir, vec_env_kwargs)
        if reason is None and wrap is not None:
            reason = "it applies no ParallelEnv wrappers (env_wrapper)"
        if reason is None:
            vec_env = BatchedParticleVecEnv(task_or_env, n_envs=n_envs, seed=seed, **env_kwargs)
            if seed is not None:
                vec_env.action_space.seed(seed)
            return vec_env
        if backend == "batched":
            raise ValueError(f"backend='batched' is not available: {reason}; use backend='mpe2' or 'auto'")
    if isinstance(task_or_env, ParallelEnv) and n_envs > 1:
        raise ValueError(
            "one ParallelEnv instance cannot be copied into n_envs > 1 environments; pass a task name or a "
            "function that returns a new ParallelEnv"
        )

    if isinstance(task_or_env, str) and vec_env_cls is not DummyVecEnv and task_factory(task_or_env) is not None:
        # subprocesses start afresh (forkserver, spawn): they get the own task's factory, not its registered name
        task_or_env = OwnTaskBuilder(task_or_env, task_factory(task_or_env))

    def make_one(rank: int) -> Callable[[], gym.Env]:
        def _init() -> gym.Env:
            env = MultiAgentEnv(_make_parallel(task_or_env, env_kwargs, wrap))
            filename = None
            if monitor_dir is not None:
                os.makedirs(monitor_dir, exist_ok=True)
                filename = os.path.join(monitor_dir, str(rank))
            return Monitor(env, filename=filename, info_keywords=_monitor_keywords(env))

        return _init

    vec_env = vec_env_cls([make_one(rank) for rank in range(n_envs)], **(vec_env_kwargs or {}))
    if seed is not None:
        vec_env.seed(seed)
        vec_env.action_space.seed(seed)
    return vec_env


def _batched_unavailable(
    source: EnvSource,
    env_kwargs: dict[str, Any],
    vec_env_cls: type[VecEnv],
    monitor_dir: str | None,
    vec_env_kwargs: dict[str, Any] | None,
) -> str | None:
    """Why the batched backend cannot build this VecEnv (``None`` when it can)."""
    if not isinstance(source, str):
        return "it simulates tasks given by name, not a ParallelEnv or a factory"
    if vec_env_cls is not DummyVecEnv or vec_env_kwargs:
        return f"it is its own VecEnv (got vec_env_cls={vec_env_cls.__name__})"
    if monitor_dir is not None:
        return "it writes no Monitor files (monitor_dir)"
    return batched_unsupported(source, env_kwargs)


def _monitor_keywords(env: MultiAgentEnv) -> tuple[str, ...]:
    """Monitor columns: success where the task reports it."""
    unwrapped = getattr(env.parallel_env, "unwrapped", env.parallel_env)
    return ("is_success",) if hasattr(getattr(unwrapped, "scenario", None), "is_success") else ()
