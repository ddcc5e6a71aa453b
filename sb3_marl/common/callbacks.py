"""Callbacks whose frequencies count environment steps (one joint step of all agents = 1), whatever n_envs is.

SB3's ``EvalCallback`` counts callback calls (vector steps); these fire when ``num_timesteps`` crosses a
multiple of the frequency, so results keep their meaning when ``n_envs`` changes.
"""

from __future__ import annotations

import csv
import errno
import json
import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv


class OutputFolderRemovedError(FileNotFoundError):
    """A folder a callback writes into was removed during the run; writing there again would recreate it."""


class OutputFolderUnwritableError(PermissionError):
    """A folder a run writes into can no longer be written (made read-only or immutable during the run)."""


#: what a write into a folder that can no longer be written raises
UNWRITABLE = (errno.EACCES, errno.EPERM, errno.EROFS)


def unwritable(folder: str, err: OSError) -> OutputFolderUnwritableError:
    """The one message of a folder that cannot be written, as the zoo gives it at the start."""
    return OutputFolderUnwritableError(f"cannot write in {folder} ({err.strerror or err})")


def atomic_savez(path: str, **arrays: Any) -> None:
    """``np.savez`` to a temporary file, then rename: a reader never sees a half-written file."""
    tmp = f"{path}.tmp.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def write_in_folder(folder: str, write: Callable[[], None], removed_message: str) -> None:
    """Run ``write``, which writes into ``folder``, unless the folder was removed during the run; our writes open
    their files in place, so nothing recreates it.

    :raise OutputFolderRemovedError: (with ``removed_message``) the folder is gone before the write, or a file
        vanishes under it (``rm -rf`` deletes the files first)
    :raise OutputFolderUnwritableError: the folder can no longer be written (read-only, immutable)
    """
    if os.path.isdir(folder):
        try:
            write()
            return
        except FileNotFoundError:
            pass
        except OSError as err:
            if err.errno in UNWRITABLE:
                raise unwritable(folder, err) from None
            raise
    raise OutputFolderRemovedError(removed_message)


def atomic_model_save(model: Any, path: str) -> None:
    """``model.save`` to a temporary file, then rename (``path`` ends with ``.zip``). The file is opened here:
    SB3's save of a path would recreate a folder removed meanwhile."""
    tmp = path[: -len(".zip")] + ".tmp.zip"
    with open(tmp, "wb") as f:
        model.save(f)
    os.replace(tmp, path)


def evaluate_batch(model: Any, env: VecEnv, seed: int | None = None) -> dict[str, np.ndarray]:
    """Run one deterministic episode in every copy of ``env`` at once (the copies are the episodes).

    :param seed: reseed the copies (``seed + k``) first, so that every evaluation sees the same episodes
    :return: per episode ``returns`` (mean-agent), ``lengths``, ``successes``, ``agent_returns`` ``(n, agents)``
    """
    if seed is not None:
        env.seed(seed)
    obs = env.reset()
    n = env.num_envs
    finished = np.zeros(n, dtype=bool)
    returns, lengths, successes = np.zeros(n), np.zeros(n, dtype=np.int64), np.zeros(n)
    agent_returns: list[np.ndarray | None] = [None] * n
    state, episode_start = None, np.ones(n, dtype=bool)  # a recurrent policy's state (sb3-contrib's contract)
    while not finished.all():
        actions, state = model.predict(obs, state=state, episode_start=episode_start, deterministic=True)
        obs, rewards, dones, infos = env.step(actions)
        episode_start = dones
        running = ~finished
        returns[running] += rewards[running]
        lengths[running] += 1
        for k in np.flatnonzero(dones & running):
            successes[k] = float(infos[k].get("is_success", False))
            agent_returns[k] = infos[k].get("agent_returns")
        finished |= dones
    result = {"returns": returns, "lengths": lengths, "successes": successes}
    if all(r is not None for r in agent_returns):
        result["agent_returns"] = np.stack(agent_returns)
    return result


class EnvStepEvalCallback(BaseCallback):
    """Evaluate every ``eval_freq`` env steps on ``n`` deterministic episodes run as one batch of envs.

    Writes ``evaluations.npz`` with SB3's keys (``timesteps``, ``results``, ``ep_lengths``, ``successes``),
    saves ``best_model.zip`` on a new best mean return, and logs ``eval/mean_reward``, ``eval/success_rate``,
    ``eval/mean_ep_length`` and ``eval/<agent>/mean_reward``. Its state (:meth:`get_state`) travels with
    checkpoints so a resumed run writes the same file.

    :param eval_env: a VecEnv of ``n_eval_episodes`` copies
    :param eval_freq: env steps between evaluations
    :param log_path: folder of ``evaluations.npz`` (none when ``None``)
    :param best_model_save_path: folder of ``best_model.zip`` (none when ``None``)
    :param seed: seed of the evaluation episodes (the same episodes at every evaluation)
    :param on_eval: called with the callback after every evaluation
    :raise OutputFolderRemovedError: from an evaluation whose output folder was removed since the first ``learn``
    """

    def __init__(
        self,
        eval_env: VecEnv,
        eval_freq: int,
        log_path: str | None = None,
        best_model_save_path: str | None = None,
        seed: int | None = 0,
        on_eval: Callable[[EnvStepEvalCallback], None] | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        if isinstance(eval_freq, bool) or not isinstance(eval_freq, int) or eval_freq < 1:
            raise ValueError(f"eval_freq must be a positive number of env steps, got {eval_freq!r}")
        self.eval_env = eval_env
        self.eval_freq = eval_freq
        self.log_path = log_path
        self.best_model_save_path = best_model_save_path
        self.seed = seed
        self.on_eval = on_eval
        self.evaluations_timesteps: list[int] = []
        self.evaluations_results: list[np.ndarray] = []
        self.evaluations_length: list[np.ndarray] = []
        self.evaluations_successes: list[np.ndarray] = []
        #: each episode's per-agent returns, kept in mixed and competitive tasks (``agent_results`` of the file)
        self.evaluations_agent_results: list[np.ndarray] = []
        self.best_mean_reward = -np.inf
        self.last_mean_reward = -np.inf
        self.last_success_rate = float("nan")
        self._evals_done = 0
        self._folders_made = False

    def _init_callback(self) -> None:
        # once (learn() may be called chunk by chunk): a folder that goes missing later is not recreated
        if not self._folders_made:
            for folder in (self.log_path, self.best_model_save_path):
                if folder is not None:
                    os.makedirs(folder, exist_ok=True)
            self._folders_made = True

    def _removed(self, folder: str) -> str:
        return (
            f"the folder {folder} was removed during the run: the evaluation at {self.num_timesteps:,} env "
            "steps is not written there, and the run stops"
        )

    #: what a checkpoint keeps of the evaluations
    STATE_KEYS = (
        "evaluations_timesteps",
        "evaluations_results",
        "evaluations_length",
        "evaluations_successes",
        "evaluations_agent_results",
    )

    def get_state(self) -> dict[str, Any]:
        keys = self.STATE_KEYS
        state = {k: list(getattr(self, k)) for k in keys}
        state.update(
            best=self.best_mean_reward,
            last=self.last_mean_reward,
            evals_done=self._evals_done,
            last_success=self.last_success_rate,
        )
        return state

    def set_state(self, state: dict[str, Any]) -> None:
        for key in self.STATE_KEYS:
            setattr(self, key, list(state.get(key, [])))  # checkpoints before agent_results have none
        self.best_mean_reward, self.last_mean_reward = state["best"], state["last"]
        self._evals_done, self.last_success_rate = state["evals_done"], state["last_success"]

    def _on_step(self) -> bool:
        due = self.num_timesteps // self.eval_freq
        if due > self._evals_done:
            self._evals_done = due
            self.evaluate()
        return True

    def evaluate(self) -> None:
        start = time.time()
        result = evaluate_batch(self.model, self.eval_env, self.seed)
        self.evaluations_timesteps.append(self.num_timesteps)
        self.evaluations_results.append(result["returns"])
        self.evaluations_length.append(result["lengths"])
        self.evaluations_successes.append(result["successes"])
        teams = self.model.agent_spec.teams
        if len(teams) > 1 and "agent_returns" in result:
            self.evaluations_agent_results.append(result["agent_returns"])
        mean_reward = float(result["returns"].mean())
        self.last_mean_reward = mean_reward
        self.last_success_rate = float(result["successes"].mean())
        self._init_callback()  # where evaluate() is called before any learn()
        if self.log_path is not None:
            arrays = dict(
                timesteps=np.array(self.evaluations_timesteps),
                results=np.array(self.evaluations_results),
                ep_lengths=np.array(self.evaluations_length),
                successes=np.array(self.evaluations_successes),
            )
            if self.evaluations_agent_results:  # (evaluations, episodes, agents) and each agent's team
                arrays["agent_results"] = np.array(self.evaluations_agent_results)
                arrays["agent_teams"] = np.array(self.model.agent_spec.team_of)
            write_in_folder(
                self.log_path,
                lambda: atomic_savez(os.path.join(self.log_path, "evaluations.npz"), **arrays),
                self._removed(self.log_path),
            )
        self.logger.record("eval/mean_reward", mean_reward)
        self.logger.record("eval/mean_ep_length", float(result["lengths"].mean()))
        self.logger.record("eval/success_rate", self.last_success_rate)
        if "agent_returns" in result:
            for i, name in enumerate(self.model.agent_spec.names):
                self.logger.record(f"eval/{name}/mean_reward", float(result["agent_returns"][:, i].mean()))
            teams = self.model.agent_spec.teams
            if len(teams) > 1:  # mixed and competitive tasks: each team's mean return
                for team, members in teams.items():
                    value = float(result["agent_returns"][:, list(members)].mean())
                    self.logger.record(f"eval/team_{team}/mean_reward", value)
        self.logger.record("time/eval_seconds", time.time() - start, exclude="stdout")
        if self.verbose:
            print(
                f"Eval num_timesteps={self.num_timesteps}, "
                f"return={mean_reward:.2f}, success={self.last_success_rate:.2f}"
            )
        if mean_reward > self.best_mean_reward:
            self.best_mean_reward = mean_reward
            if self.best_model_save_path is not None:
                best_model = os.path.join(self.best_model_save_path, "best_model.zip")
                write_in_folder(
                    self.best_model_save_path,
                    lambda: atomic_model_save(self.model, best_model),
                    self._removed(self.best_model_save_path),
                )
        self.logger.dump(self.num_timesteps)
        if self.on_eval is not None:
            self.on_eval(self)


class EpisodeCSVCallback(BaseCallback):
    """``monitor.csv`` of every finished training episode of every env copy, with per-agent returns, in SB3's
    Monitor format (``stable_baselines3.common.monitor.load_results`` and rl_zoo3's ``plot_train`` read it).

    First line ``#{"t_start": ..., "env_id": ...}``, then the columns ``r`` (mean-agent return), ``l``, ``t``
    (seconds since ``t_start``), and ours after them: ``env`` (the copy), ``is_success`` and one
    ``return_<agent>`` per agent. Rows are flushed at once; :meth:`truncate` cuts a file back to a checkpoint,
    and a resumed run appends, its ``t`` still counted from the first ``t_start``.
    """

    def __init__(self, path: str, agent_names: tuple[str, ...], append: bool = False, env_id: str = "") -> None:
        super().__init__()
        self.path = path
        self.columns = ["r", "l", "t", "env", "is_success", *[f"return_{n}" for n in agent_names]]
        self.env_id = env_id
        self._append = append
        self._file = None
        self._writer = None
        self._t0 = time.time()

    def _on_training_start(self) -> None:
        if self._file is None:
            exists = self._append and os.path.exists(self.path)
            if exists:
                with open(self.path) as f:
                    first = f.readline()
                if first.startswith("#"):
                    try:
                        self._t0 = float(json.loads(first[1:])["t_start"])
                    except (ValueError, KeyError, TypeError):
                        pass  # a damaged header: times count from now
            self._file = open(self.path, "a" if exists else "w", newline="")
            self._writer = csv.writer(self._file)
            if not exists:
                self._file.write("#" + json.dumps({"t_start": self._t0, "env_id": self.env_id}) + "\n")
                self._writer.writerow(self.columns)
                self._file.flush()

    def _on_step(self) -> bool:
        for k, info in enumerate(self.locals.get("infos", [])):
            episode = info.get("episode")
            if episode is None:
                continue
            row = [episode["r"], episode["l"], round(time.time() - self._t0, 3), k, info.get("is_success", "")]
            row += [float(x) for x in info.get("agent_returns", [])]
            self._writer.writerow(row)
        self._flush()
        return True

    def _flush(self) -> None:
        try:
            self._file.flush()
        except OSError as err:  # e.g. the file system remounted read-only during the run
            if err.errno in UNWRITABLE:
                raise unwritable(os.path.dirname(self.path) or ".", err) from None
            raise

    def size(self) -> int:
        if self._file is not None:
            self._flush()
        return os.path.getsize(self.path) if os.path.exists(self.path) else 0

    @staticmethod
    def truncate(path: str, size: int) -> None:
        if os.path.exists(path) and os.path.getsize(path) > size:
            with open(path, "r+b") as f:
                f.truncate(size)

    def close(self) -> None:
        if self._file is not None:
            try:
                self._file.close()
            except OSError:  # its flush failed already, and said so: closing must not hide that
                pass
            self._file = None
