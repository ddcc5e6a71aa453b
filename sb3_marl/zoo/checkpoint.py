"""Run checkpoints: everything needed to continue a run exactly where it was.

A checkpoint at env step K is ``rl_model_K_steps.zip`` (parameters, optimizers, counters),
``rl_model_K_steps.state.pkl`` (RNG states, the envs' and Monitors' states, the callbacks' state) and the
replay buffer. At most two buffers are kept (``keep_buffers``): ``replay_buffer.pkl`` of the newest checkpoint and
``replay_buffer.prev.pkl`` of the one before; a buffer pickles only the rows written so far, so its size grows with
the run up to the buffer's capacity (docs/zoo.md has the figures), and a finished run deletes them with the
state files (what only a resume reads). Every file is
written to a temporary name and renamed, the buffer last: the buffer names its own step, and the model and state
files of that step are complete when the buffer is, so a crash at any moment leaves a consistent checkpoint; a
failed write (a full disk) removes its temporary file and what it wrote of the new checkpoint, and keeps the
checkpoint before it. On resume every file is
verified by reading it whole; a damaged one is reported and the newest intact checkpoint is taken instead, and a
checkpoint whose buffer was deleted is resumed with an empty buffer, with a warning.
"""

from __future__ import annotations

import copy
import errno
import glob
import os
import pickle
import random
import re
import shutil
import zipfile
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.save_util import load_from_pkl, load_from_zip_file, save_to_pkl
from stable_baselines3.common.vec_env import SubprocVecEnv

from sb3_marl.common.callbacks import (
    OutputFolderRemovedError,
    OutputFolderUnwritableError,
    atomic_model_save,
    write_in_folder,
)
from sb3_marl.envs.batched import BatchedParticleVecEnv

BUFFER_FILE = "replay_buffer.pkl"
PREV_BUFFER_FILE = "replay_buffer.prev.pkl"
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
    if isinstance(vec_env, SubprocVecEnv):  # each copy in its own process: asked through the VecEnv's methods
        inner = vec_env.env_method("state_or_none")
        if any(state is None for state in inner):
            return None
        monitor = {key: vec_env.get_attr(key) for key in MONITOR_KEYS}  # the Monitor is each copy's outer env
        return [
            {"env": state, "monitor": {key: values[k] for key, values in monitor.items()}}
            for k, state in enumerate(inner)
        ]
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
    if isinstance(vec_env, SubprocVecEnv):
        for k, state in enumerate(states):
            vec_env.env_method("set_state", state["env"], indices=[k])
            for key, value in state["monitor"].items():
                vec_env.set_attr(key, value, indices=[k])
        return
    for env, state in zip(vec_env.envs, states):
        env.unwrapped.set_state(state["env"])
        for key, value in state["monitor"].items():
            setattr(env, key, copy.deepcopy(value))


class CheckpointWriteError(Exception):
    """A checkpoint could not be written (e.g. a full disk); the message says what and how much space it needed."""


def _write_failed(err: OSError, run_dir: str, what: str, needed: int) -> CheckpointWriteError:
    for tmp in glob.glob(os.path.join(run_dir, "*.tmp")) + glob.glob(os.path.join(run_dir, "*.tmp.zip")):
        try:
            os.remove(tmp)
        except OSError:  # a folder that can no longer be changed holds no temporary file of ours either
            pass
    if err.errno == errno.ENOSPC:
        free = shutil.disk_usage(run_dir).free
        return CheckpointWriteError(
            f"no space left on the device of {run_dir} while writing {what}: it needs about {needed / 1e6:,.0f} MB, "
            f"{free / 1e6:,.0f} MB are free; the previous checkpoint is kept (free space, then --resume)"
        )
    return CheckpointWriteError(f"cannot write {what} in {run_dir}: {err.strerror or err}")


def save_checkpoint(model: Any, run_dir: str, extra: dict[str, Any], exact: bool = True, keep_buffers: int = 2) -> int:
    """Write a checkpoint of ``model`` at its current step; ``exact=False`` (e.g. after Ctrl-C, when the envs
    may be mid-step) drops the env states, and the resumed run starts new episodes.

    :param keep_buffers: replay buffers kept, 1 (the newest) or 2 (also the previous checkpoint's)
    :raise CheckpointWriteError: a file could not be written; its temporary file is removed, the previous
        checkpoint is intact
    """
    step = int(model.num_timesteps)
    rewritten = os.path.exists(model_path(run_dir, step))  # a second checkpoint at this step (Ctrl-C at a chunk end)
    try:
        write_in_folder(
            run_dir,
            lambda: _save_checkpoint_files(model, run_dir, step, extra, exact, keep_buffers),
            f"the run folder {run_dir} was removed; the run stops here and writes nothing more",
        )
    except OutputFolderRemovedError as err:
        raise CheckpointWriteError(str(err)) from None
    except OutputFolderUnwritableError:
        raise
    except OSError as err:
        needed = model.replay_buffer.stored_nbytes()
        if not rewritten:
            _remove_unfinished_checkpoint(run_dir, step)
        raise _write_failed(err, run_dir, f"the checkpoint at {step:,} env steps", needed) from None
    return step


def _remove_unfinished_checkpoint(run_dir: str, step: int) -> None:
    """The model and state files of a checkpoint whose write failed before its buffer (the buffer is written last):
    nothing of it stays, so that no resume passes over them."""
    for path in (model_path(run_dir, step), state_path(run_dir, step)):
        try:
            os.remove(path)
        except OSError:
            pass


def remove_resume_files(run_dir: str) -> None:
    """Delete what only a resume reads: the replay buffers and the checkpoints' state files (a finished run keeps
    its models, as rl_zoo3 keeps no buffer). The state files hold the evaluations so far and grow with the run."""
    paths = [os.path.join(run_dir, name) for name in (BUFFER_FILE, PREV_BUFFER_FILE)]
    paths += glob.glob(os.path.join(run_dir, "rl_model_*_steps.state.pkl"))
    for path in paths:
        if os.path.exists(path):
            os.remove(path)


def _save_checkpoint_files(
    model: Any, run_dir: str, step: int, extra: dict[str, Any], exact: bool, keep_buffers: int
) -> None:
    atomic_model_save(model, model_path(run_dir, step))
    state = {
        "step": step,
        "torch_rng": th.get_rng_state(),
        # exploration noise on a GPU draws from the CUDA generators (None: no CUDA, or it was never used)
        "cuda_rng": th.cuda.get_rng_state_all() if th.cuda.is_available() and th.cuda.is_initialized() else None,
        "numpy_rng": np.random.get_state(),  # noqa: NPY002 (SB3 seeds the legacy global RNG)
        "python_rng": random.getstate(),
        "envs": env_states(model.get_env()) if exact else None,
        "exact": exact,
        **extra,
    }
    _atomic_pickle(state, state_path(run_dir, step))
    model.replay_buffer.checkpoint_step = step
    tmp = os.path.join(run_dir, BUFFER_FILE + ".tmp")
    with open(tmp, "wb") as f:  # opened here: SB3's save of a path would recreate a removed folder
        save_to_pkl(f, model.replay_buffer)
    current, prev = os.path.join(run_dir, BUFFER_FILE), os.path.join(run_dir, PREV_BUFFER_FILE)
    if os.path.exists(current):
        if keep_buffers >= 2:
            os.replace(current, prev)
        else:
            os.remove(current)
    if keep_buffers < 2 and os.path.exists(prev):
        os.remove(prev)
    os.replace(tmp, current)


class DamagedCheckpoint(Exception):
    """A checkpoint file that exists but cannot be read; the message names it."""


#: what reading a truncated or overwritten pickle or zip raises
READ_ERRORS = (pickle.UnpicklingError, EOFError, OSError, ValueError, AttributeError, ImportError, IndexError, KeyError)


def checkpoint_steps(run_dir: str) -> list[int]:
    """The env steps of the checkpoint models in a run folder, newest first."""
    steps = []
    for path in glob.glob(os.path.join(run_dir, "rl_model_*_steps.zip")):
        match = re.fullmatch(r"rl_model_(\d+)_steps\.zip", os.path.basename(path))
        if match:
            steps.append(int(match.group(1)))
    return sorted(steps, reverse=True)


def verify_model_file(path: str) -> None:
    """Read a saved model whole (data, parameters, optimizer states); DamagedCheckpoint when it cannot be read.

    A zip's own check (``testzip``) passes some truncated files; loading every entry does not.
    """
    try:
        data, params, _ = load_from_zip_file(path, device="cpu", print_system_info=False)
    except (zipfile.BadZipFile, AssertionError, RuntimeError, *READ_ERRORS) as err:
        raise DamagedCheckpoint(f"{path} is damaged ({type(err).__name__}: {err})") from None
    if not data or not params:
        raise DamagedCheckpoint(f"{path} is damaged (no parameters in it)")


def _buffer_of(run_dir: str, name: str, problems: list[str]) -> tuple[int, Any] | None:
    """``(step, buffer)`` of a buffer file, None when it is absent or damaged (then ``problems`` says why)."""
    path = os.path.join(run_dir, name)
    if not os.path.exists(path):
        return None
    try:
        buffer = load_from_pkl(path)
    except READ_ERRORS as err:
        problems.append(f"{path} is damaged ({type(err).__name__}: {err})")
        return None
    step = getattr(buffer, "checkpoint_step", None)
    if step is None:
        problems.append(f"{path} is not a checkpoint's replay buffer (it names no step)")
        return None
    return int(step), buffer


def _intact_model_and_state(run_dir: str, step: int, problems: list[str]) -> bool:
    try:
        verify_model_file(model_path(run_dir, step))
        if not os.path.exists(state_path(run_dir, step)):
            raise DamagedCheckpoint(f"{state_path(run_dir, step)} is missing")
        try:
            load_state(run_dir, step)
        except READ_ERRORS as err:
            raise DamagedCheckpoint(f"{state_path(run_dir, step)} is damaged ({type(err).__name__}: {err})") from None
    except DamagedCheckpoint as err:
        problems.append(f"the checkpoint at {step:,} env steps: {err}")
        return False
    return True


def latest_checkpoint(run_dir: str, damaged: list[str] | None = None) -> tuple[int, Any] | None:
    """``(step, replay buffer or None)`` to resume from, or None when the run folder holds no checkpoint model.

    The newest checkpoint whose model, state and buffer are intact; when no buffer file is left (deleted to free
    space), the newest intact model and state with ``None`` for the buffer (the caller warns: training goes on from
    an empty buffer). A checkpoint is never taken for absent when its files exist: every file is read whole, and
    damaged buffers with no intact one are an error (deleting them is the user's choice).

    :param damaged: where to append a message for each damaged file passed over
    :raise DamagedCheckpoint: checkpoint models exist but none of them is intact
    """
    problems: list[str] = []
    steps = checkpoint_steps(run_dir)
    buffers = dict(found for name in (BUFFER_FILE, PREV_BUFFER_FILE) if (found := _buffer_of(run_dir, name, problems)))
    intact = [step for step in steps if _intact_model_and_state(run_dir, step, problems)]
    if damaged is not None:
        damaged.extend(problems)
    for step in intact:
        if step in buffers:
            newer = [s for s in intact if s > step]
            if damaged is not None and newer:  # their write stopped before the buffer (a crash, a full disk)
                damaged.append(
                    f"the checkpoint{'s' if len(newer) > 1 else ''} at {', '.join(f'{s:,}' for s in newer)} env steps "
                    f"{'have' if len(newer) > 1 else 'has'} no replay buffer (the write did not finish)"
                )
            return step, buffers[step]
    buffer_files = [name for name in (BUFFER_FILE, PREV_BUFFER_FILE) if os.path.exists(os.path.join(run_dir, name))]
    if intact and not buffer_files:
        return intact[0], None
    if steps:
        hint = ""
        if intact:
            hint = (
                f" (delete {' and '.join(buffer_files)} to resume from the model at {intact[0]:,} env steps with an "
                "empty replay buffer)"
            )
        raise DamagedCheckpoint("; ".join(problems) + "; no intact checkpoint is left to resume from" + hint)
    return None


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
    if buffer is not None:  # else the empty buffer load() made (the caller has warned)
        buffer.device = model.device
        model.replay_buffer = buffer
    state = load_state(run_dir, step)
    if buffer is not None and state["exact"] and state["envs"] is not None:
        set_env_states(env, state["envs"])
    else:
        model._last_obs = None  # start new episodes (the envs were interrupted mid-step)
        if buffer is not None:
            buffer.start_new_episodes()  # the episodes they were in end where the buffer has them
    restore_rng(state)
    return model, state


def restore_rng(state: dict[str, Any]) -> None:
    th.set_rng_state(state["torch_rng"])
    if state.get("cuda_rng") is not None and th.cuda.is_available():  # checkpoints before this key have none
        th.cuda.set_rng_state_all(state["cuda_rng"])
    np.random.set_state(state["numpy_rng"])  # noqa: NPY002
    random.setstate(state["python_rng"])
