"""Run checkpoints: everything needed to continue a run exactly where it was.

A checkpoint at env step K is ``rl_model_K_steps.zip`` (parameters, optimizers, counters),
``rl_model_K_steps.state.pkl`` (RNG states, the envs' and Monitors' states, the callbacks' state) and ONE
``replay_buffer.pkl`` that every checkpoint overwrites. Every file is written to a temporary name and renamed,
the buffer last: the buffer names its own step, and the model and state files of that step are always
complete when the buffer is, so a crash at any moment leaves a consistent checkpoint.
"""

from __future__ import annotations

import copy
import os
import pickle
import random
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.save_util import load_from_pkl, save_to_pkl

from sb3_marl.common.callbacks import atomic_model_save
from sb3_marl.envs.batched import BatchedParticleVecEnv

BUFFER_FILE = "replay_buffer.pkl"
MONITOR_KEYS = (
    "t_start",
    "rewards",
    "needs_reset",
    "episode_returns",
    "episode_lengths",
    "episode_times",
    "total_steps",
)


def model_path(run_dir: str, step: int) -> str:
    return os.path.join(run_dir, f"rl_model_{step}_steps.zip")


def state_path(run_dir: str, step: int) -> str:
    return os.path.join(run_dir, f"rl_model_{step}_steps.state.pkl")


def _atomic_pickle(obj: Any, path: str) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as f:
        pickle.dump(obj, f)
    os.replace(tmp, path)


def env_states(vec_env: Any) -> list[dict[str, Any]] | dict[str, Any] | None:
    """The batched env's own state, or per env copy the adapter's and its Monitor's state; None when an env
    cannot save its state."""
    if isinstance(vec_env, BatchedParticleVecEnv):
        return vec_env.get_state()
    states = []
    for env in getattr(vec_env, "envs", []):
        if not isinstance(env, Monitor):
            return None
        try:
            inner = env.unwrapped.get_state()
        except (AttributeError, NotImplementedError):
            return None
        states.append({"env": inner, "monitor": {k: copy.deepcopy(getattr(env, k)) for k in MONITOR_KEYS}})
    return states or None


def set_env_states(vec_env: Any, states: list[dict[str, Any]] | dict[str, Any]) -> None:
    if isinstance(vec_env, BatchedParticleVecEnv):
        if not isinstance(states, dict):
            raise ValueError("the checkpoint holds per-copy mpe2 env states; resume it with --backend mpe2")
        vec_env.set_state(states)
        return
    if isinstance(states, dict):
        raise ValueError("the checkpoint holds a batched env state; resume it with --backend batched")
    for env, state in zip(vec_env.envs, states):
        env.unwrapped.set_state(state["env"])
        for key, value in state["monitor"].items():
            setattr(env, key, copy.deepcopy(value))


def save_checkpoint(model: Any, run_dir: str, extra: dict[str, Any], exact: bool = True) -> int:
    """Write a checkpoint of ``model`` at its current step; ``exact=False`` (e.g. after Ctrl-C, when the envs
    may be mid-step) drops the env states, and the resumed run starts new episodes."""
    step = int(model.num_timesteps)
    atomic_model_save(model, model_path(run_dir, step))
    state = {
        "step": step,
        "torch_rng": th.get_rng_state(),
        "numpy_rng": np.random.get_state(),  # noqa: NPY002 (SB3 seeds the legacy global RNG)
        "python_rng": random.getstate(),
        "envs": env_states(model.get_env()) if exact else None,
        "exact": exact,
        **extra,
    }
    _atomic_pickle(state, state_path(run_dir, step))
    model.replay_buffer.checkpoint_step = step
    tmp = os.path.join(run_dir, BUFFER_FILE + ".tmp")
    save_to_pkl(tmp, model.replay_buffer)
    os.replace(tmp, os.path.join(run_dir, BUFFER_FILE))
    return step


def latest_checkpoint(run_dir: str) -> tuple[int, Any] | None:
    """``(step, replay buffer)`` of the newest complete checkpoint, or None."""
    path = os.path.join(run_dir, BUFFER_FILE)
    if not os.path.exists(path):
        return None
    buffer = load_from_pkl(path)
    step = getattr(buffer, "checkpoint_step", None)
    if step is None or not (os.path.exists(model_path(run_dir, step)) and os.path.exists(state_path(run_dir, step))):
        return None
    return step, buffer


def load_state(run_dir: str, step: int) -> dict[str, Any]:
    with open(state_path(run_dir, step), "rb") as f:
        return pickle.load(f)


def load_checkpoint(cls: type, run_dir: str, step: int, buffer: Any, env: Any, device: str) -> tuple[Any, dict]:
    """The model of the checkpoint at ``step`` on ``env``, with its replay ``buffer``, the global RNG states and,
    when the checkpoint was exact, the envs' states (otherwise the model starts new episodes).

    :return: the model and the checkpoint's state (with the ``extra`` entries it was saved with)
    """
    # force_reset=False keeps the observation the envs are at (their states are restored below)
    model = cls.load(model_path(run_dir, step), env=env, device=device, force_reset=False)
    buffer.device = model.device
    model.replay_buffer = buffer
    state = load_state(run_dir, step)
    if state["exact"] and state["envs"] is not None:
        set_env_states(env, state["envs"])
    else:
        model._last_obs = None  # start new episodes (the envs were interrupted mid-step)
    restore_rng(state)
    return model, state


def restore_rng(state: dict[str, Any]) -> None:
    th.set_rng_state(state["torch_rng"])
    np.random.set_state(state["numpy_rng"])  # noqa: NPY002
    random.setstate(state["python_rng"])
