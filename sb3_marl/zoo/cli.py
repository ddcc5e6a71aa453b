"""The zoo's command line, parsed and checked before anything heavy is imported: a mistake costs no torch import.

Only the standard library (and :mod:`sb3_marl.zoo.params`, PyYAML; :mod:`sb3_marl.zoo.common`) is imported here at
module level; the checks that need the algorithms or the tasks run in :mod:`sb3_marl.zoo.train`, which :func:`main`
imports after its own checks (and :mod:`sb3_marl.zoo.optimize` for ``-optimize``); neither imports this module
back, so that the zoo's imports form no circle (``tests/test_zoo_imports.py``).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import re
import sys

from sb3_marl.zoo.common import UserError
from sb3_marl.zoo.params import ParamError, check_params

#: every ``--algo`` name: the algorithms of :data:`sb3_marl.zoo.config.ALGOS` and their variants (``VARIANTS``)
ALGO_NAMES = ("rec_maddpg", "maddpg", "rec_maddpg_lstm_actor")
#: env simulations (:data:`sb3_marl.envs.BACKENDS`)
BACKENDS = ("auto", "batched", "mpe2")
#: ``--vec-env`` (rl_zoo3's): SB3's DummyVecEnv or SubprocVecEnv for the training envs
VEC_ENVS = ("dummy", "subproc")
#: the ``--device`` values (torch's device strings the zoo runs on)
DEVICE = re.compile(r"auto|cpu|mps|cuda(:\d+)?")
DEVICE_NAMES = "auto, cpu, cuda, cuda:N, mps"
#: the thesis tasks (:data:`sb3_marl.envs.THESIS_TASKS`)
THESIS_TASKS = ("speaker_listener", "reference", "spread")
SAMPLERS = ("tpe", "random")
PRUNERS = ("median", "none")
DESCRIPTION = """Train an agent team with the YAML hyperparameters of rl_zoo3's kind:
python -m sb3_marl.zoo --task spread. The run goes to <log-folder>/<algo>/<task>_<N>/ (final model <task>.zip,
best_model.zip, evaluations.npz, monitor.csv, checkpoints, <task>/config.yml, <task>/args.yml, command.txt) and
TensorBoard to <tensorboard-log>/<task>/<ALGO>_<N>. Every frequency counts env steps (one joint step of all
agents), whatever --n-envs is. -optimize tunes the hyperparameters with Optuna instead (docs/zoo.md).
"""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m sb3_marl.zoo", description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--task",
        "--env",
        dest="task",
        help="a thesis task (speaker_listener, reference, spread), an mpe2 module name, an own task registered by a "
        "--gym-packages module, or an own task's factory 'package.module:function' (--env: rl_zoo3's name)",
    )
    parser.add_argument(
        "--algo",
        default="rec_maddpg",
        choices=ALGO_NAMES,
        help="algorithm (default: rec_maddpg); rec_maddpg_lstm_actor: rec_maddpg with recurrent actors",
    )
    parser.add_argument("-n", "--n-timesteps", type=int, default=None, help="env steps (default: the YAML's)")
    parser.add_argument("--seed", type=int, default=None, help="random seed (default: drawn and recorded)")
    parser.add_argument("--other-obs-sigma", type=float, default=None, help="std of the noise on others' obs")
    parser.add_argument("--other-act-tau", type=float, default=None, help="Gumbel-Softmax tau on others' actions")
    parser.add_argument("--n-envs", type=int, default=None, help="env copies (default: the YAML's)")
    parser.add_argument(
        "-params", "--hyperparams", nargs="+", action="extend", metavar="KEY:VALUE", help="override hyperparameters"
    )
    parser.add_argument("-conf", "--conf-file", default=None, help="own YAML file (default: zoo_configs/<algo>.yml)")
    parser.add_argument(
        "--env-kwargs",
        nargs="+",
        action="extend",
        metavar="KEY:VALUE",
        help="task arguments (an own task's factory's), e.g. N:4",
    )
    parser.add_argument(
        "--gym-packages",
        nargs="+",
        default=[],
        metavar="MODULE",
        help="modules imported first, e.g. ones that register own tasks with sb3_marl.envs.register_task (rl_zoo3's "
        "flag; recorded, and imported again by --resume, enjoy and sweeps)",
    )
    parser.add_argument("--eval-freq", type=int, default=1000, help="env steps between evaluations (<= 0: none)")
    parser.add_argument("--eval-episodes", type=int, default=50, help="deterministic episodes per evaluation")
    parser.add_argument("--save-freq", type=int, default=100_000, help="env steps between checkpoints (<= 0: none)")
    parser.add_argument("-f", "--log-folder", default="logs", help="log folder (default: logs)")
    parser.add_argument(
        "-tb", "--tensorboard-log", default=None, help="TensorBoard folder (default: <log-folder>/tensorboard)"
    )
    parser.add_argument("--run-name", default=None, help="run folder name instead of <task>_<N>")
    parser.add_argument("-i", "--trained-agent", default=None, help="continue training this model (.zip)")
    parser.add_argument(
        "--device", default=None, help="torch device (default: cpu; with --resume, the run's own unless given)"
    )
    parser.add_argument(
        "-P", "--progress", action="store_true", help="a progress bar even when the output is not a terminal"
    )
    parser.add_argument(
        "--log-interval",
        type=int,
        default=25_000,
        help="env steps between two log tables (and progress lines when piped) on the console (default: 25,000)",
    )
    parser.add_argument("--resume", metavar="RUN_DIR", default=None, help="continue an interrupted run")
    parser.add_argument(
        "--keep-buffers",
        type=int,
        default=2,
        choices=(1, 2),
        help="replay buffers kept beside the checkpoints: 2 (default: the newest and the previous one) or 1",
    )
    parser.add_argument(
        "--save-replay-buffer",
        action="store_true",
        help="keep the checkpoints' replay buffers (and state files) when the run finishes (rl_zoo3's flag; by "
        "default a finished run deletes what only a resume reads and keeps its models)",
    )
    parser.add_argument(
        "--backend",
        default="auto",
        choices=BACKENDS,
        help="env simulation: batched NumPy (auto: where the task has it) or mpe2 (the reference path)",
    )
    parser.add_argument(
        "--vec-env",
        default=None,
        choices=VEC_ENVS,
        help="the training envs' VecEnv (rl_zoo3's flag): dummy (all copies in this process, the default) or "
        "subproc (each copy in a process of its own, for a slow simulator; the mpe2 path); with --resume, the "
        "run's own unless given",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads (default: 1 for MADDPG, whose small updates a second thread does not speed up; 2 for "
        "Rec-MADDPG, or the cores if fewer; run parallel jobs with 1 each)",
    )
    parser.add_argument("-v", "--verbose", type=int, default=1, help="0: quiet, 1: info, 2: debug")
    tuning = parser.add_argument_group("hyperparameter tuning (rl_zoo3's flags; pip install 'sb3-marl[tune]')")
    tuning.add_argument(
        "-optimize", "--optimize-hyperparameters", action="store_true", help="tune the hyperparameters with Optuna"
    )
    tuning.add_argument("--n-trials", type=int, default=20, help="trials this call runs (default: 20)")
    tuning.add_argument(
        "--max-total-trials", type=int, default=None, help="stop when the study holds this many trials (all calls)"
    )
    tuning.add_argument("--n-jobs", type=int, default=1, help="trials at a time, each in its own process (1 thread)")
    tuning.add_argument("--sampler", default="tpe", choices=SAMPLERS, help="Optuna sampler (default: tpe)")
    tuning.add_argument("--pruner", default="median", choices=PRUNERS, help="Optuna pruner (default: median)")
    tuning.add_argument(
        "--n-startup-trials", type=int, default=5, help="trials sampled at random and never pruned (default: 5)"
    )
    tuning.add_argument(
        "--n-evaluations",
        type=int,
        default=None,
        help="evaluations per trial, each reported to the pruner (default: one per 100,000 env steps, at least 2)",
    )
    tuning.add_argument(
        "--optimize-metric",
        default="return",
        choices=("return", "success"),
        help="what a trial maximises: its evaluations' mean return or success rate (default: return)",
    )
    tuning.add_argument(
        "--storage",
        default=None,
        help="Optuna storage, e.g. sqlite:///study.db or a .log journal file (default: a journal file in the "
        "study's folder, so that the same command continues the study)",
    )
    tuning.add_argument("--study-name", default=None, help="study name (default: <algo>_<task>)")
    return parser


def mpe2_module_names() -> tuple[str, ...]:
    """mpe2's environment modules (``simple_spread_v4``, ...) read from its package folder, without importing it."""
    spec = importlib.util.find_spec("mpe2")
    folders = list(spec.submodule_search_locations or []) if spec is not None else []
    names = {f[:-3] for folder in folders for f in os.listdir(folder) if re.fullmatch(r"[a-z_]+_v\d+\.py", f)}
    return tuple(sorted(names))


def plausible_task(task: str, gym_packages: list[str]) -> bool:
    """Whether ``task`` can be a task before the registry is imported: a built-in name, an entry point, or any
    name when ``--gym-packages`` may register it."""
    if task in THESIS_TASKS or task in mpe2_module_names() or gym_packages:
        return True
    module, sep, attr = task.partition(":")
    return bool(sep) and all(part.isidentifier() for part in module.split(".")) and attr.isidentifier()


def unknown_task_line(task: str) -> str:
    """The message for a task that is none of the built-in ones nor an entry point (the registry's, without it)."""
    return (
        f"unknown task {task!r}; known tasks: {', '.join(THESIS_TASKS + mpe2_module_names())}, or an own task: a "
        "name registered with sb3_marl.envs.register_task (--gym-packages imports the module that does) or "
        "'package.module:function'"
    )


def task_problem(task: str, gym_packages: list[str]) -> str | None:
    """What is wrong with a task name, None when nothing: once ``--gym-packages`` are imported, checked against the
    registry they filled; without them, without importing the tasks."""
    if gym_packages:
        from sb3_marl.envs import is_known_task, unknown_task_message

        return None if is_known_task(task) else unknown_task_message(task)
    return None if plausible_task(task, []) else unknown_task_line(task)


def check_arguments(args: argparse.Namespace, parser: argparse.ArgumentParser) -> None:
    """The checks that need no heavy import; a UserError (or ``parser.error``) names the bad value."""
    if args.resume is None and args.task is None:
        parser.error("--task is required (or --resume RUN_DIR)")
    for flag, value in (("--n-envs", args.n_envs), ("--n-timesteps", args.n_timesteps), ("--threads", args.threads)):
        if value is not None and value < 1:
            raise UserError(f"{flag} must be >= 1, got {value}")
    if args.eval_episodes < 1:
        raise UserError(f"--eval-episodes must be >= 1, got {args.eval_episodes}")
    if args.log_interval < 1:
        raise UserError(f"--log-interval must be >= 1 env step, got {args.log_interval}")
    for flag, items in (("-params", args.hyperparams), ("--env-kwargs", args.env_kwargs)):
        for item in items or []:
            key, sep, _ = item.partition(":")
            if not sep or not key:
                raise UserError(f"{flag} expects key:value items, got {item!r}")
    try:  # keys, types, schedules, policy_kwargs and the thesis code's item names, before torch is imported
        check_params(args.hyperparams, args.algo if args.resume is None else "rec_maddpg")
    except ParamError as err:
        raise UserError(str(err)) from None
    if args.device is not None and not DEVICE.fullmatch(args.device):
        raise UserError(f"--device {args.device!r} is not a torch device; accepted: {DEVICE_NAMES}")
    if args.task is not None and args.resume is None and not plausible_task(args.task, args.gym_packages):
        raise UserError(unknown_task_line(args.task))
    if args.optimize_hyperparameters:
        if args.resume or args.trained_agent:
            raise UserError("-optimize starts its own trials: it takes no --resume or --trained-agent")
        for flag, value in (
            ("--n-trials", args.n_trials),
            ("--n-jobs", args.n_jobs),
            ("--max-total-trials", args.max_total_trials),
            ("--n-evaluations", args.n_evaluations),
        ):
            if value is not None and value < 1:
                raise UserError(f"{flag} must be >= 1, got {value}")
        if args.n_startup_trials < 0:
            raise UserError(f"--n-startup-trials must be >= 0, got {args.n_startup_trials}")


def main(argv: list[str] | None = None) -> int:
    """``python -m sb3_marl.zoo``: parse and check the command line, then train (or tune)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        check_arguments(args, parser)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return run_command(args, parser, argv)


def run_command(args: argparse.Namespace, parser: argparse.ArgumentParser, argv: list[str]) -> int:
    """Train, or with ``-optimize`` tune, a checked command line; a user's mistake is one message and exit code 2.

    :param args: the parsed command line, checked by :func:`check_arguments`
    :param parser: its parser (for ``parser.error``)
    :param argv: the command line as given (recorded in the run folder)
    :return: the exit code
    """
    # torch, SB3 and the tasks: after the cheap checks
    from sb3_marl.zoo.train import USER_ERRORS, train

    try:
        if args.optimize_hyperparameters:
            from sb3_marl.zoo.optimize import optimize

            return optimize(args, argv)
        return train(args, parser, argv)
    except USER_ERRORS as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
