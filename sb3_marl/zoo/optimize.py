"""Hyperparameter tuning with Optuna: ``python -m sb3_marl.zoo --task spread --algo maddpg -optimize``.

As rl_zoo3's ``-optimize``: every trial trains the task's hyperparameters (its YAML entry, then ``-params``) with
the values its search space (:mod:`sb3_marl.zoo.hyperparams_opt`) draws over them, for ``-n`` env steps, and is
evaluated ``--n-evaluations`` times on ``--eval-episodes`` deterministic episodes; each evaluation's mean return
(or success rate, ``--optimize-metric success``) is reported to the pruner, the last one is the trial's value.

The study lives in its storage: by default a journal file ``<log-folder>/<algo>/optimize/<study>/study.log``, so
that the same command continues it (``--n-trials`` more; ``--max-total-trials`` caps all calls together).
``--n-jobs J`` runs J trials at a time, each in a process of its own with one torch thread, all on that storage.
Across machines, start the same command on each with a ``--storage`` they all reach (an RDB URL such as
``postgresql://...``, or a journal file on shared storage): Optuna's own way, which needs no Ray; the sweep's Ray
backend runs a fixed grid, a study picks its next trial from the finished ones.

Written into the study's folder after every call: ``trials.csv`` (every trial: state, value, duration, drawn
values) and ``best.yml``, the best trial's whole entry keyed by the task, which ``-conf`` (or ``zoo_configs/``)
takes as it is.
"""

from __future__ import annotations

import argparse
import csv
import math
import multiprocessing
import os
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
import yaml
from stable_baselines3.common.logger import configure

from sb3_marl.common.callbacks import EnvStepEvalCallback
from sb3_marl.envs import make_vec_env
from sb3_marl.zoo.common import UserError, check_writable_folder, import_gym_packages, task_folder_name, yaml_safe
from sb3_marl.zoo.config import algo_label
from sb3_marl.zoo.hyperparams_opt import HYPERPARAMS_SAMPLER
from sb3_marl.zoo.train import build_model, default_threads, resolve_hyperparams


@dataclass
class Tuning:
    """What every trial of one call needs (picklable: the ``--n-jobs`` processes get a copy)."""

    task: str
    algo: str
    label: str
    base: dict[str, Any]
    env_kwargs: dict[str, Any]
    gym_packages: list[str]
    n_timesteps: int
    n_evaluations: int
    eval_episodes: int
    metric: str
    seed: int
    device: str
    backend: str
    storage: str
    study_name: str
    sampler: str
    pruner: str
    n_startup_trials: int
    max_total_trials: int | None
    tensorboard_dir: str | None
    verbose: int


class TrialEvalCallback(EnvStepEvalCallback):
    """The periodic evaluation, reported to the trial after each; stops the run when the pruner says so."""

    def __init__(self, eval_env: Any, trial: Any, eval_freq: int, metric: str, seed: int) -> None:
        super().__init__(eval_env, eval_freq, seed=seed)
        self.trial, self.metric = trial, metric
        self.is_pruned = False

    @property
    def value(self) -> float:
        return self.last_success_rate if self.metric == "success" else self.last_mean_reward

    def _on_step(self) -> bool:
        evals = self._evals_done
        super()._on_step()
        if self._evals_done == evals:
            return True
        self.trial.report(self.value, self._evals_done)
        if self.trial.should_prune():
            self.is_pruned = True
            return False
        return True


def _import_optuna() -> Any:
    try:
        import optuna
    except ImportError:
        raise UserError("-optimize needs Optuna: pip install 'sb3-marl[tune]'") from None
    return optuna


def _storage(optuna: Any, storage: str) -> Any:
    """An RDB URL as Optuna takes it; any other string is a journal file (safe for several processes)."""
    if "://" in storage:
        return storage
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    return JournalStorage(JournalFileBackend(storage))


def _sampler(optuna: Any, tuning: Tuning, seed: int) -> Any:
    if tuning.sampler == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    return optuna.samplers.TPESampler(n_startup_trials=tuning.n_startup_trials, seed=seed)


def load_study(tuning: Tuning, worker: int = 0) -> Any:
    """The study of the storage (created on the first call); a study of another task or algorithm is refused."""
    optuna = _import_optuna()
    optuna.logging.set_verbosity(optuna.logging.ERROR)  # the trials' own lines say what happened
    seed = tuning.seed + 1000 * worker  # each process its own draws
    sampler = _sampler(optuna, tuning, seed)
    if tuning.pruner == "median":
        warmup = tuning.n_evaluations // 3  # rl_zoo3's: the first third of a trial's evaluations is never pruned
        pruner = optuna.pruners.MedianPruner(n_startup_trials=tuning.n_startup_trials, n_warmup_steps=warmup)
    else:
        pruner = optuna.pruners.NopPruner()
    try:
        study = optuna.create_study(
            study_name=tuning.study_name,
            storage=_storage(optuna, tuning.storage),
            sampler=sampler,
            pruner=pruner,
            direction="maximize",
            load_if_exists=True,
        )
    except (ValueError, ImportError, OSError) as err:  # a malformed URL, a missing database driver, ...
        raise UserError(f"--storage {tuning.storage}: {err}") from None
    except Exception as err:  # SQLAlchemy's errors (a database that cannot be opened) are none of the above
        raise UserError(f"--storage {tuning.storage}: {type(err).__name__}: {err}") from None
    earlier = len(study.get_trials(deepcopy=False))
    if earlier:  # a continued study: the same seed would draw its first trials' hyperparameters again
        study.sampler = _sampler(optuna, tuning, seed + 1_000_003 * earlier)
    setup = {"task": tuning.task, "algo": tuning.label, "n_timesteps": tuning.n_timesteps, "metric": tuning.metric}
    recorded = {k: study.user_attrs[k] for k in setup if k in study.user_attrs}
    if not recorded:
        for key, value in setup.items():
            study.set_user_attr(key, value)
    elif recorded != setup:
        raise UserError(
            f"study {tuning.study_name!r} in {tuning.storage} tunes {recorded}, not {setup}: continue it with its own "
            "settings, or start another with --study-name"
        )
    return study


def _finished_trials(study: Any) -> int:
    from optuna.trial import TrialState

    return len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED)))


def objective(tuning: Tuning, trial: Any) -> float:
    """Train one trial's hyperparameters and return its last evaluation's value (or prune it)."""
    import optuna

    sampled = HYPERPARAMS_SAMPLER[tuning.label](trial)
    hyperparams = {**tuning.base, **sampled}
    hyperparams["policy_kwargs"] = {**tuning.base.get("policy_kwargs", {}), **sampled.get("policy_kwargs", {})}
    trial.set_user_attr("hyperparams", yaml_safe(hyperparams))
    seed = tuning.seed + trial.number
    options = dict(backend=tuning.backend, env_wrapper=hyperparams.get("env_wrapper"), **tuning.env_kwargs)
    env = make_vec_env(tuning.task, n_envs=int(hyperparams.get("n_envs", 1)), seed=seed, **options)
    eval_env = make_vec_env(tuning.task, n_envs=tuning.eval_episodes, **options)
    run = {"algo": tuning.algo, "task": tuning.task, "hyperparams": hyperparams, "seed": seed, "device": tuning.device}
    start = time.time()
    try:
        model = build_model(run, env, verbose=0)
        if model.learning_starts >= tuning.n_timesteps:
            raise UserError(
                f"learning_starts = {model.learning_starts:,} (with batch_size "
                f"{model.batch_size}) is at or after the trial's {tuning.n_timesteps:,} env steps: it would make no "
                "update; set -params learning_starts:N below -n"
            )
        if tuning.tensorboard_dir is not None:
            model.set_logger(configure(os.path.join(tuning.tensorboard_dir, f"trial_{trial.number}"), ["tensorboard"]))
        else:
            model.set_logger(configure(None, []))
        callback = TrialEvalCallback(
            eval_env, trial, max(1, tuning.n_timesteps // tuning.n_evaluations), tuning.metric, seed + 10_000
        )
        model.learn(tuning.n_timesteps, callback=callback)
    finally:
        env.close()
        eval_env.close()
    drawn = ", ".join(f"{k}={_short(v)}" for k, v in trial.params.items())
    if callback.is_pruned:
        if tuning.verbose >= 1:
            print(
                f"trial {trial.number}: pruned at evaluation {callback._evals_done} ({time.time() - start:.0f} s; "
                f"{tuning.metric} {callback.value:.3f}); {drawn}",
                flush=True,
            )
        raise optuna.TrialPruned()
    if tuning.verbose >= 1:
        print(
            f"trial {trial.number}: {tuning.metric} {callback.value:.3f} ({time.time() - start:.0f} s); {drawn}",
            flush=True,
        )
    return float(callback.value)


def _short(value: Any) -> str:
    return f"{value:.3g}" if isinstance(value, float) else str(value)


def run_trials(tuning: Tuning, n_trials: int, worker: int = 0, threads: int = 1) -> None:
    """``n_trials`` trials of the study (one process's share), stopping early at ``max_total_trials``."""
    from optuna.study import MaxTrialsCallback
    from optuna.trial import TrialState

    th.set_num_threads(threads)
    import_gym_packages(tuning.gym_packages)  # a --n-jobs process starts afresh
    study = load_study(tuning, worker)
    callbacks = []
    if tuning.max_total_trials is not None:
        callbacks.append(MaxTrialsCallback(tuning.max_total_trials, states=(TrialState.COMPLETE, TrialState.PRUNED)))
    study.optimize(lambda trial: _trial_value(tuning, trial), n_trials=n_trials, callbacks=callbacks)


def _trial_value(tuning: Tuning, trial: Any) -> float:
    """The objective, a trial whose hyperparameters cannot run marked failed (NaN) with one line saying why."""
    try:
        return objective(tuning, trial)
    except UserError as err:
        print(f"trial {trial.number}: failed: {err}", flush=True)
        return float("nan")


def _worker(tuning: Tuning, n_trials: int, worker: int) -> None:
    try:
        run_trials(tuning, n_trials, worker, threads=1)
    except KeyboardInterrupt:
        pass  # the parent reports it


def train_command(tuning: Tuning, best_path: str) -> str:
    """The zoo command that trains the best trial's hyperparameters (``-n`` for a longer run than the trials')."""
    packages = f"--gym-packages {' '.join(tuning.gym_packages)} " if tuning.gym_packages else ""
    return f"python -m sb3_marl.zoo {packages}--task {tuning.task} --algo {tuning.label} -conf {best_path}"


def write_reports(study: Any, tuning: Tuning, folder: str) -> tuple[str, str | None]:
    """``trials.csv`` (every trial) and ``best.yml`` (the best one's entry, keyed by the task) in ``folder``."""
    trials = study.get_trials(deepcopy=False)
    names = sorted({name for t in trials for name in t.params})
    rows = []
    for t in trials:
        duration = (t.datetime_complete - t.datetime_start).total_seconds() if t.datetime_complete else None
        row = {"number": t.number, "state": t.state.name, "value": t.value, "duration_s": duration}
        row["evaluations"] = len(t.intermediate_values)
        rows.append({**row, **{name: t.params.get(name) for name in names}})
    trials_path = os.path.join(folder, "trials.csv")
    with open(f"{trials_path}.tmp", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["number", "state", "value", "duration_s", "evaluations", *names])
        writer.writeheader()
        writer.writerows(rows)
    os.replace(f"{trials_path}.tmp", trials_path)
    try:
        best = study.best_trial
    except ValueError:  # no trial completed yet
        return trials_path, None
    best_path = os.path.join(folder, "best.yml")
    entry = dict(best.user_attrs["hyperparams"])
    entry.pop("compile_agent_models", None)  # the zoo decides it from the length of the run that uses the entry
    if tuning.env_kwargs:
        entry["env_kwargs"] = dict(tuning.env_kwargs)
    header = (
        f"# best trial {best.number} of study {tuning.study_name} ({len(trials)} trials): {tuning.metric} "
        f"{best.value:.4g} after {tuning.n_timesteps:,} env steps\n# train with: {train_command(tuning, best_path)}\n"
    )
    with open(f"{best_path}.tmp", "w") as f:
        f.write(header)
        yaml.safe_dump({tuning.task: entry}, f, sort_keys=False)
    os.replace(f"{best_path}.tmp", best_path)
    return trials_path, best_path


def optimize(args: argparse.Namespace, argv: list[str]) -> int:
    """``-optimize``: run ``--n-trials`` trials of the study, then write its reports."""
    _import_optuna()
    algo, base, _, env_kwargs = resolve_hyperparams(args)
    label = algo_label(algo, base)
    n_timesteps = int(base.get("n_timesteps", 1_500_000))
    n_evaluations = args.n_evaluations or max(2, n_timesteps // 100_000)
    if n_evaluations > n_timesteps:
        raise UserError(f"--n-evaluations {n_evaluations} is more than the trial's {n_timesteps} env steps")
    study_name = args.study_name or f"{label}_{task_folder_name(args.task)}"
    if os.sep in study_name or study_name in (".", ".."):
        raise UserError(f"--study-name must be a plain name, got {study_name!r}")
    check_writable_folder(args.log_folder, "-f/--log-folder")
    folder = os.path.join(args.log_folder, label, "optimize", study_name)
    os.makedirs(folder, exist_ok=True)
    tuning = Tuning(
        task=args.task,
        algo=algo,
        label=label,
        base=base,
        env_kwargs=env_kwargs,
        gym_packages=list(args.gym_packages),
        n_timesteps=n_timesteps,
        n_evaluations=n_evaluations,
        eval_episodes=args.eval_episodes,
        metric=args.optimize_metric,
        seed=args.seed if args.seed is not None else int(np.random.SeedSequence().entropy % (2**31)),
        device=args.device or "cpu",
        backend=args.backend,
        storage=args.storage or os.path.join(folder, "study.log"),
        study_name=study_name,
        sampler=args.sampler,
        pruner=args.pruner,
        n_startup_trials=args.n_startup_trials,
        max_total_trials=args.max_total_trials,
        tensorboard_dir=(
            os.path.join(args.tensorboard_log, task_folder_name(args.task), f"optimize_{study_name}")
            if args.tensorboard_log
            else None
        ),
        verbose=args.verbose,
    )
    study = load_study(tuning)  # created, or its setup checked, before any trial
    done = _finished_trials(study)
    n_trials = args.n_trials
    if args.max_total_trials is not None:
        n_trials = max(0, min(n_trials, args.max_total_trials - done))
    if args.verbose >= 0:
        print(
            f"Tuning {label} on {args.task}: {n_trials} trial(s) of {n_timesteps:,} env steps ({n_evaluations} "
            f"evaluations of {args.eval_episodes} episodes each, {args.sampler} sampler, {args.pruner} pruner, "
            f"{args.n_jobs} at a time); the study {study_name} holds {done} finished trial(s)\nStudy: {folder} "
            f"(storage {tuning.storage})",
            flush=True,
        )
    with open(os.path.join(folder, "command.txt"), "a") as f:
        f.write("python -m sb3_marl.zoo " + " ".join(argv) + "\n")
    interrupted = False
    try:
        if args.n_jobs == 1:
            run_trials(tuning, n_trials, threads=args.threads or default_threads(algo))
        else:
            shares = [n_trials // args.n_jobs + (i < n_trials % args.n_jobs) for i in range(args.n_jobs)]
            context = multiprocessing.get_context("spawn")  # fresh interpreters: no forked torch threads
            workers = [context.Process(target=_worker, args=(tuning, k, i)) for i, k in enumerate(shares) if k > 0]
            for process in workers:
                process.start()
            for process in workers:
                process.join()
    except KeyboardInterrupt:
        interrupted = True
    study = load_study(tuning)
    trials_path, best_path = write_reports(study, tuning, folder)
    if args.verbose >= 0:
        if interrupted:
            print(
                "Interrupted: the running trials are marked failed; the same command continues the study",
                file=sys.stderr,
            )
        print(f"{len(study.trials)} trial(s) in the study; report: {trials_path}")
        if best_path is not None:
            best = study.best_trial
            value = "nan" if best.value is None or math.isnan(best.value) else f"{best.value:.4g}"
            print(f"Best trial {best.number}: {args.optimize_metric} {value}; its hyperparameters: {best_path}")
            print(f"  train with: {train_command(tuning, best_path)}")
    return 130 if interrupted else 0
