"""Train an agent team with the YAML hyperparameters of rl_zoo3's kind: ``python -m sb3_marl.zoo --task spread``
(the command line: :mod:`sb3_marl.zoo.cli`).

The run goes to ``<log-folder>/<algo>/<task>_<N>/`` (final model ``<task>.zip``, ``best_model.zip``,
``evaluations.npz``, ``monitor.csv``, checkpoints, ``<task>/config.yml``, ``<task>/args.yml``, ``command.txt``)
and TensorBoard to ``<tensorboard-log>/<task>/<ALGO>_<N>``. Every frequency counts env steps (one joint step of
all agents), whatever ``--n-envs`` is.
"""

from __future__ import annotations

import argparse
import os
import shlex
import signal
import sys
import threading
import time
from typing import Any

import numpy as np
import torch as th
import yaml
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger, TensorBoardOutputFormat, configure
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.type_aliases import TrainFreq
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv
from torch.utils.tensorboard import SummaryWriter

from sb3_marl.common.callbacks import (
    EnvStepEvalCallback,
    EpisodeCSVCallback,
    OutputFolderRemovedError,
    OutputFolderUnwritableError,
    atomic_model_save,
    write_in_folder,
)
from sb3_marl.common.observation_model import validate_noise
from sb3_marl.common.off_policy import WrongAlgorithmError
from sb3_marl.common.utils import keep_freed_memory
from sb3_marl.envs import (
    is_known_task,
    make_vec_env,
    task_factory,
    unknown_task_message,
)
from sb3_marl.envs.batched import BatchedParticleVecEnv
from sb3_marl.maddpg.agent_model_steps import worth_compiling
from sb3_marl.zoo import checkpoint as ckpt
from sb3_marl.zoo.common import (
    RUN_FILE,
    UserError,
    check_writable_folder,
    import_gym_packages,
    task_folder_name,
    yaml_safe,
)
from sb3_marl.zoo.config import (
    ALGOS,
    ConfigError,
    algo_label,
    check_algo_hyperparams,
    constructor_types,
    default_config_file,
    parse_key_values,
    resolve_algo,
    schedule_of,
    task_hyperparams,
    validate_hyperparams,
)
from sb3_marl.zoo.console import ConsoleProgress, EnvStepTableOutput
from sb3_marl.zoo.params import RUN_KEYS, SCHEDULE_KEYS, is_schedule_string
from sb3_marl.zoo.run_lock import RunFolderInUse, RunLock

#: the errors a command answers with their message alone and exit code 2 (:func:`sb3_marl.zoo.cli.run_command`)
USER_ERRORS = (UserError, ConfigError, ckpt.CheckpointWriteError, OutputFolderRemovedError)


class Terminated(KeyboardInterrupt):
    """SIGTERM (what SLURM, Ray and ``timeout`` send) handled as Ctrl-C: a checkpoint, then exit 128 + 15."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def _raise_terminated(signum: int, frame: Any) -> None:
    raise Terminated(signum)


class RunFolderGuard(BaseCallback):
    """Stops the run with an error when its folder (its ``run.yml``) disappears mid-run, instead of writing the
    rest of a run into a recreated, half-empty folder."""

    def __init__(self, run_dir: str) -> None:
        super().__init__()
        self.run_file = os.path.join(run_dir, RUN_FILE)

    def _on_step(self) -> bool:
        if not os.path.isfile(self.run_file):
            raise ckpt.CheckpointWriteError(
                f"the run folder {os.path.dirname(self.run_file)} (its {RUN_FILE}) was removed during the run: it "
                "stops here and writes nothing more"
            )
        return True


def check_device(device: str | None) -> None:
    if device is None:
        return
    try:
        th.device(device)
    except (RuntimeError, TypeError):
        raise UserError(f"--device {device!r} is not a torch device; accepted: auto, cpu, cuda, cuda:N, mps") from None


def tensorboard_logger(folder: str, resumed_at: int | None = None) -> Logger:
    """SB3's logger with its TensorBoard output into ``folder``. A run resumed from its checkpoint at env step
    ``resumed_at`` continues the curves from there: what the interrupted process logged after that step (a kill -9
    between two checkpoints) is purged, as ``SummaryWriter(purge_step=...)`` tells TensorBoard to."""
    if resumed_at is None:
        return configure(folder, ["tensorboard"])
    os.makedirs(folder, exist_ok=True)
    output = TensorBoardOutputFormat.__new__(TensorBoardOutputFormat)  # its own writer: one with a purge step
    output.writer = SummaryWriter(log_dir=folder, purge_step=resumed_at + 1)
    output._is_closed = False
    return Logger(folder=folder, output_formats=[output])


def next_run_id(folder: str, task: str) -> int:
    """rl_zoo3's numbering: one more than the largest ``<task>_<N>`` in the folder."""
    best = 0
    if os.path.isdir(folder):
        for name in os.listdir(folder):
            prefix, _, number = name.rpartition("_")
            if prefix == task and number.isdigit():
                best = max(best, int(number))
    return best + 1


def tensorboard_name(algo: str, label: str) -> str:
    """TensorBoard runs take the class name, as SB3's do (``RecMADDPG``), with a variant's suffix
    (``RecMADDPG_lstm_actor``)."""
    name = ALGOS[algo].__name__
    return name if label == algo else f"{name}{label.removeprefix(algo)}"


def display_name(run: dict[str, Any]) -> str:
    """``RecMADDPG``, or for a variant ``RecMADDPG (rec_maddpg_lstm_actor)``."""
    name, label = ALGOS[run["algo"]].__name__, run.get("label", run["algo"])
    return name if label == run["algo"] else f"{name} ({label})"


def next_tensorboard_dir(path: str) -> str:
    """``<ALGO>_<N>`` -> the first free ``<ALGO>_<N>_restart<k>`` beside it."""
    base = path.split("_restart")[0]
    k = 1
    while os.path.exists(f"{base}_restart{k}"):
        k += 1
    return f"{base}_restart{k}"


def _write_yaml(path: str, data: Any) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        yaml.safe_dump(data, f, sort_keys=False)
    os.replace(tmp, path)


def resolve_hyperparams(args: argparse.Namespace) -> tuple[str, dict[str, Any], dict[str, Any], dict[str, Any]]:
    """A new run's algorithm, hyperparameters (the YAML's entry for the task, then ``-params``, the variant's
    settings and the flags), the overrides given on the command line, and the task's arguments; the task checked
    (``--gym-packages`` imported first)."""
    import_gym_packages(args.gym_packages)
    if not is_known_task(args.task):
        raise UserError(unknown_task_message(args.task))
    try:
        task_factory(args.task)  # an own task's module imported: a bad entry point fails before anything is written
    except ValueError as err:
        raise UserError(str(err)) from None
    algo, variant = resolve_algo(args.algo)
    conf_file = args.conf_file or default_config_file(algo)
    hyperparams = task_hyperparams(conf_file, args.task)
    overrides = validate_hyperparams(parse_key_values(args.hyperparams, "-params"), "-params")
    hyperparams.update(overrides)
    # a variant's settings last, its policy_kwargs merged into the others (it adds to them, replacing none)
    for key, value in validate_hyperparams(variant, f"--algo {args.algo}").items():
        hyperparams[key] = {**hyperparams.get(key, {}), **value} if key == "policy_kwargs" else value
    check_algo_hyperparams(algo, hyperparams, "hyperparameters")
    if args.other_obs_sigma is not None:
        hyperparams["other_obs_sigma"] = overrides["other_obs_sigma"] = args.other_obs_sigma
    if args.other_act_tau is not None:
        hyperparams["other_act_tau"] = overrides["other_act_tau"] = args.other_act_tau
    try:
        validate_noise(hyperparams.get("other_obs_sigma", 0.0), hyperparams.get("other_act_tau"))
    except ValueError as err:
        raise UserError(str(err)) from None
    if args.n_envs is not None:
        hyperparams["n_envs"] = args.n_envs
    if args.n_timesteps is not None:
        hyperparams["n_timesteps"] = args.n_timesteps
    hyperparams.setdefault("compile_agent_models", worth_compiling(hyperparams.get("n_timesteps", 1_500_000)))
    try:  # a wrong item name: one message with the accepted ones, before anything is written
        ALGOS[algo].make_semantics(hyperparams.get("thesis_code_compat", False))
    except ValueError as err:
        raise UserError(str(err)) from None
    env_kwargs = dict(hyperparams.pop("env_kwargs", {}) or {})
    env_kwargs.update(parse_key_values(args.env_kwargs, "--env-kwargs"))
    # the thesis code's tasks where the semantics include them (as the library does for a task name; run.yml has it)
    for key, value in ALGOS[algo].task_kwargs_of(hyperparams, args.task).items():
        env_kwargs.setdefault(key, value)
    return algo, hyperparams, overrides, env_kwargs


def resolve_run(args: argparse.Namespace, parser: argparse.ArgumentParser) -> dict[str, Any]:
    """The run's settings from the command line (new run) or from its folder (``--resume``)."""
    if args.resume:
        run_dir = args.resume.rstrip("/")
        run_file = os.path.join(run_dir, RUN_FILE)
        if not os.path.isfile(run_file):
            raise UserError(f"--resume {args.resume}: not a zoo run folder (no {RUN_FILE} in it)")
        with open(run_file) as f:
            run = yaml.safe_load(f)
        run["run_dir"] = run_dir
        import_gym_packages([*run.get("gym_packages", []), *args.gym_packages])
        run["hyperparams"] = validate_hyperparams(run["hyperparams"], os.path.join(run_dir, RUN_FILE))
        if args.device is not None:  # e.g. a run started on a GPU machine, continued on a CPU one
            run["device"] = args.device
        if args.vec_env is not None:  # the same envs in one process or in subprocesses: the same numbers
            run["vec_env"] = args.vec_env
        return run

    algo, hyperparams, overrides, env_kwargs = resolve_hyperparams(args)
    seed = args.seed if args.seed is not None else int(np.random.SeedSequence().entropy % (2**31))
    folder_task = task_folder_name(args.task)

    label = algo_label(algo, hyperparams)
    algo_folder = os.path.join(args.log_folder, label)
    if args.run_name:
        if os.sep in args.run_name or args.run_name in (".", ".."):
            raise UserError(f"--run-name must be a plain folder name, got {args.run_name!r}")
        name, run_id = args.run_name, args.run_name
        if os.path.exists(os.path.join(algo_folder, name)):
            raise UserError(
                f"run folder {os.path.join(algo_folder, name)} exists; continue it with --resume, or pick another name"
            )
    else:
        run_id = next_run_id(algo_folder, folder_task)
        name = f"{folder_task}_{run_id}"
    tb_root = args.tensorboard_log or os.path.join(args.log_folder, "tensorboard")
    check_writable_folder(args.log_folder, "-f/--log-folder")
    check_writable_folder(tb_root, "-tb/--tensorboard-log")
    return {
        "run_dir": os.path.join(algo_folder, name),
        "algo": algo,
        "label": label,
        "task": args.task,
        "gym_packages": list(args.gym_packages),
        "seed": seed,
        "hyperparams": hyperparams,
        "env_kwargs": env_kwargs,
        "eval_freq": args.eval_freq,
        "eval_episodes": args.eval_episodes,
        "save_freq": args.save_freq,
        "tensorboard_dir": os.path.join(tb_root, folder_task, f"{tensorboard_name(algo, label)}_{run_id}"),
        "tensorboard_root": tb_root,
        "trained_agent": args.trained_agent,
        # what -i's saved model takes from the command line (its other hyperparameters are the file's)
        "trained_agent_overrides": yaml_safe(overrides) if args.trained_agent else {},
        "device": args.device or "cpu",
        "backend": args.backend,
        "vec_env": args.vec_env or "dummy",
        "run_name_given": bool(args.run_name),
        "keep_buffers": args.keep_buffers,
        "save_replay_buffer": args.save_replay_buffer,
        "finished": False,
    }


def resolved_hyperparams(model: Any, given: dict[str, Any]) -> dict[str, Any]:
    """Every hyperparameter the model runs with, the defaults included (rl_zoo3's ``config.yml``): the run keys
    given, then each constructor argument's value on the model."""
    out = {k: v for k, v in given.items() if k in RUN_KEYS}
    for name in constructor_types():
        value = getattr(model, name, getattr(model, f"_{name}", given.get(name)))
        if name in SCHEDULE_KEYS and is_schedule_string(given.get(name)):
            value = given[name]  # the schedule as given (rl_zoo3 records lin_X)
        if isinstance(value, TrainFreq):
            value = int(value.frequency)
        elif isinstance(value, np.generic):
            value = value.item()
        if value is None or isinstance(value, (bool, int, float, str)):
            out[name] = value
        elif isinstance(value, list) and all(isinstance(v, str) for v in value):  # names (thesis_code_compat)
            out[name] = list(value)
    out["policy_kwargs"] = given.get("policy_kwargs", {})
    return out


def claim_run_dir(run: dict[str, Any]) -> None:
    """Create the run folder and its TensorBoard folder exclusively (``mkdir``), taking the next free ``<task>_<N>``
    when another run started at the same moment took this one: runs started together never share a folder."""
    algo_folder, task = os.path.dirname(run["run_dir"]), task_folder_name(run["task"])
    os.makedirs(algo_folder, exist_ok=True)
    while True:
        try:
            os.mkdir(run["run_dir"])
            break
        except FileExistsError:
            if run.get("run_name_given"):
                message = f"run folder {run['run_dir']} exists; continue it with --resume, or pick another name"
                raise UserError(message) from None
            run_id = next_run_id(algo_folder, task)
            run["run_dir"] = os.path.join(algo_folder, f"{task}_{run_id}")
            tb_parent, tb_name = os.path.split(run["tensorboard_dir"])
            run["tensorboard_dir"] = os.path.join(tb_parent, f"{tb_name.rsplit('_', 1)[0]}_{run_id}")
    os.makedirs(os.path.dirname(run["tensorboard_dir"]), exist_ok=True)
    base, k = run["tensorboard_dir"], 1
    while True:
        try:
            os.mkdir(run["tensorboard_dir"])
            return
        except FileExistsError:  # a run of another log folder with the same TensorBoard folder and number
            run["tensorboard_dir"] = f"{base}_{k}"
            k += 1


def write_run_files(
    run: dict[str, Any], args: argparse.Namespace, argv: list[str], hyperparams: dict[str, Any], locks: list[RunLock]
) -> None:
    claim_run_dir(run)
    hold_run_folder(run["run_dir"], locks, argv)
    run_dir, task = run["run_dir"], task_folder_name(run["task"])
    os.makedirs(os.path.join(run_dir, task), exist_ok=True)
    _write_yaml(os.path.join(run_dir, task, "config.yml"), yaml_safe(hyperparams))
    _write_yaml(os.path.join(run_dir, task, "args.yml"), {k: v for k, v in vars(args).items()})
    with open(os.path.join(run_dir, "command.txt"), "w") as f:
        f.write("python -m sb3_marl.zoo " + " ".join(shlex.quote(a) for a in argv) + "\n")
    save_run_file(run)


def save_run_file(run: dict[str, Any]) -> None:
    data = {k: v for k, v in run.items() if k != "run_dir"}
    data["hyperparams"] = yaml_safe(run["hyperparams"])
    _write_yaml(os.path.join(run["run_dir"], RUN_FILE), data)


def env_backend_line(env: Any, requested: str, env_wrapper: Any, task: str = "") -> str:
    """Which simulation a run uses, and why it is not the batched one where it was not asked for."""
    if isinstance(env, BatchedParticleVecEnv):
        return "batched backend (NumPy, all copies at once)"
    if isinstance(env, SubprocVecEnv):
        return (
            f"{'the own task' if task and task_factory(task) is not None else 'mpe2'}, one process per env copy "
            "(SubprocVecEnv, --vec-env subproc)"
        )
    if task and task_factory(task) is not None:
        return "the own task's ParallelEnv, one per env copy (DummyVecEnv)"
    if requested == "mpe2":
        return "mpe2 backend (--backend mpe2)"
    if env_wrapper is not None:
        return "mpe2 backend (the batched backend cannot apply env_wrapper)"
    return "mpe2 backend (the batched backend does not implement this task or its env_kwargs)"


def build_envs(run: dict[str, Any], seed: int | None, envs: list[Any]) -> tuple[Any, Any]:
    """The run's training envs and its evaluation envs (None for a run without evaluations, ``--eval-freq 0``).

    :param run: the run's settings (:func:`resolve_run`)
    :param seed: the training envs' seed; None for a resumed run, whose env states its checkpoint holds
    :param envs: each env is appended as soon as it is made, so that the caller closes it when the next one fails
    :return: ``(env, eval_env)``
    :raise UserError: the task does not take these arguments
    """
    hp = run["hyperparams"]
    try:
        backend = run.get("backend", "mpe2")  # runs written before the batched backend used mpe2
        env_options = dict(backend=backend, env_wrapper=hp.get("env_wrapper"), **run["env_kwargs"])
        vec_env_cls = SubprocVecEnv if run.get("vec_env") == "subproc" else DummyVecEnv
        n_envs = int(hp.get("n_envs", 1))
        env = make_vec_env(run["task"], n_envs=n_envs, seed=seed, vec_env_cls=vec_env_cls, **env_options)
        envs.append(env)
        eval_env = None
        if run["eval_freq"] > 0:
            eval_env = make_vec_env(run["task"], n_envs=run["eval_episodes"], **env_options)
            envs.append(eval_env)
    except (ValueError, TypeError) as err:
        raise UserError(str(err)) from None
    return env, eval_env


def build_model(run: dict[str, Any], env: Any, verbose: int, cls: type | None = None) -> Any:
    """The run's model on ``env``: its algorithm with its hyperparameters, or its ``--trained-agent`` loaded.

    :param run: the run's settings (:func:`resolve_run`)
    :param env: the training envs (:func:`build_envs`)
    :param verbose: the model's verbosity
    :param cls: the class to build, a subclass of the run's algorithm (default: the algorithm itself)
    :raise UserError: hyperparameters the algorithm refuses, or a trained agent that does not fit
    """
    cls = cls or ALGOS[run["algo"]]
    hp = {k: schedule_of(v) for k, v in run["hyperparams"].items() if k not in ("n_timesteps", "n_envs", "env_wrapper")}
    policy = hp.pop("policy", next(iter(cls.policy_aliases)))
    if run.get("trained_agent"):
        path = run["trained_agent"]
        if not os.path.isfile(path):
            raise UserError(f"--trained-agent {path}: no such file")
        try:
            data, _, _ = load_from_zip_file(path, device="cpu")
            spec = data.get("agent_spec") if data else None
            if spec is not None and spec != env.get_attr("agent_spec", indices=[0])[0]:
                raise UserError(
                    f"--trained-agent {path} does not fit task {run['task']!r}: its agents {spec.to_dict()} are not "
                    "the task's"
                )
            # the hyperparameters given on the command line (-params, the noise flags) replace the saved ones, as
            # rl_zoo3 applies its overrides; the rest, the networks included, is the file's. config.yml and run.yml
            # then record what the model runs with.
            given = {k: v for k, v in run.get("trained_agent_overrides", {}).items() if k not in RUN_KEYS}
            given = {k: schedule_of(v) for k, v in validate_hyperparams(given, "-params").items()}
            model = cls.load(path, env=env, device=run["device"], **given)
        except WrongAlgorithmError as err:
            name = next((n for n, c in ALGOS.items() if c is err.owner), err.owner.__name__)
            raise UserError(
                f"--trained-agent {path} holds a {err.owner.__name__} model, not a {cls.__name__} one: train it "
                f"further with --algo {name}"
            ) from None
        except (ValueError, KeyError, TypeError) as err:
            raise UserError(f"--trained-agent {path}: {err}") from None
        except RuntimeError as err:  # a parameter that changes the networks (use_agent_models, net_arch, ...)
            raise UserError(f"--trained-agent {path}: its networks cannot take these -params ({err})") from None
        run["hyperparams"] = {**resolved_hyperparams(model, run["hyperparams"]), **_keep_run_keys(run)}
        run["hyperparams"]["policy_kwargs"] = dict(model.policy_kwargs)  # the file's networks
        return model
    try:
        return cls(policy, env, seed=run["seed"], device=run["device"], verbose=verbose, **hp)
    except (ValueError, TypeError) as err:
        raise UserError(f"hyperparameters for {run['algo']} on {run['task']}: {err}") from None


def _keep_run_keys(run: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in run["hyperparams"].items() if k in ("n_timesteps", "n_envs", "env_wrapper")}


def default_threads(algo: str) -> int:
    """Torch threads of a single run without ``--threads``: on 2 cores a second thread speeds Rec-MADDPG's update
    rounds up 1.4-1.6x and MADDPG's not at all (docs/benchmarks.md, "Threads")."""
    return 1 if algo == "maddpg" else min(2, os.cpu_count() or 1)


def train(args: argparse.Namespace, parser: argparse.ArgumentParser, argv: list[str]) -> int:
    """A run, new or resumed, with its folder held by this process for as long as it writes it (:mod:`run_lock`)."""
    locks: list[RunLock] = []
    envs: list[Any] = []
    try:
        return _train(args, parser, argv, locks, envs)
    finally:
        for env in envs:  # subprocess envs end with their workers, on every way out
            env.close()
        for lock in locks:
            lock.release()


def hold_run_folder(run_dir: str, locks: list[RunLock], argv: list[str]) -> None:
    """Lock ``run_dir`` for this process (a UserError naming the holder when another one has it)."""
    lock = RunLock(run_dir, command="python -m sb3_marl.zoo " + " ".join(shlex.quote(a) for a in argv))
    try:
        note = lock.acquire()
    except RunFolderInUse as err:
        raise UserError(str(err)) from None
    locks.append(lock)
    if note:
        print(note, file=sys.stderr)


def _train(
    args: argparse.Namespace, parser: argparse.ArgumentParser, argv: list[str], locks: list[RunLock], envs: list[Any]
) -> int:
    check_device(args.device)
    if args.threads is not None:
        th.set_num_threads(args.threads)
    keep_freed_memory()
    run = resolve_run(args, parser)
    if args.threads is None:
        th.set_num_threads(default_threads(run["algo"]))
    run_dir, task, algo = run["run_dir"], run["task"], run["algo"]
    if run.get("finished"):
        more = f" (-n {args.n_timesteps:,} is not added to a finished run)" if args.n_timesteps is not None else ""
        model_path = os.path.join(run_dir, f"{task_folder_name(task)}.zip")
        print(
            f"run {run_dir} is already finished; nothing to do{more}. To train it further, start a run from its "
            f"model: python -m sb3_marl.zoo{''.join(' --gym-packages ' + m for m in run.get('gym_packages') or [])} "
            f"--algo {run.get('label', algo)} --task {task} -i {model_path} -n N (with the run's other flags)"
        )
        return 0
    if args.resume is not None:  # before anything of the run is read or written
        hold_run_folder(run_dir, locks, argv)
    hp = run["hyperparams"]
    total = int(hp.get("n_timesteps", 1_500_000))
    n_envs = int(hp.get("n_envs", 1))
    resuming = args.resume is not None
    damaged: list[str] = []
    try:
        found = ckpt.latest_checkpoint(run_dir, damaged) if resuming else None
    except ckpt.DamagedCheckpoint as err:
        raise UserError(f"--resume {run_dir}: {err}") from None
    for message in damaged:
        print(f"warning: {message}; resuming from the checkpoint before it", file=sys.stderr)
    if resuming and found is None:
        # nothing to continue: the run starts over, into a TensorBoard run of its own
        run["tensorboard_dir"] = next_tensorboard_dir(run["tensorboard_dir"])
        print(
            f"{run_dir} has no checkpoint yet: starting it over from env step 0 "
            f"(TensorBoard: {run['tensorboard_dir']})",
            file=sys.stderr,
        )
    env, eval_env = build_envs(run, None if found else run["seed"], envs)
    backend = run.get("backend", "mpe2")  # as build_envs reads it

    state = None
    if found:
        step, buffer = found
        if buffer is None:
            print(
                f"warning: no replay buffer of the checkpoint at {step:,} env steps is left in {run_dir} (deleted?): "
                "resuming from its model with an EMPTY replay buffer, in new episodes. Updates go on at once, "
                "sampling only from the transitions collected from here on (as SB3's load without "
                "load_replay_buffer), so the run no longer computes what an uninterrupted one would.",
                file=sys.stderr,
            )
        model, state = ckpt.load_checkpoint(ALGOS[algo], run_dir, step, buffer, env, run["device"])
        run["device_used"] = str(model.device)
        save_run_file(run)
    else:
        model = build_model(run, env, verbose=0)  # every value checked before anything is written
        # A trained agent (-i) trains n_timesteps more, as in rl_zoo3.
        run["total_timesteps"] = int(model.num_timesteps) + total
        run["device_used"] = str(model.device)  # what "auto" (or a missing GPU) resolved to
        if not resuming:
            write_run_files(run, args, argv, resolved_hyperparams(model, run["hyperparams"]), locks)
            run_dir = run["run_dir"]  # the folder it claimed (the next <task>_<N> if another run took this one)
        save_run_file(run)
    total = int(run.get("total_timesteps", total))
    if str(run["device"]).startswith("cuda") and model.device.type != "cuda" and args.verbose >= 0:
        print(
            f"warning: --device {run['device']}: torch sees no CUDA device here, so the run goes on on the CPU "
            "(SB3's fallback)",
            file=sys.stderr,
        )
    if model.learning_starts >= total and args.verbose >= 0:
        print(
            f"warning: the run ends at {total:,} env steps, at or before learning_starts = {model.learning_starts:,} "
            "(the first update): it will not train. Set it lower with -params learning_starts:N, or run longer "
            "with -n.",
            file=sys.stderr,
        )

    logger = tensorboard_logger(run["tensorboard_dir"], resumed_at=found[0] if found else None)
    table = EnvStepTableOutput(args.log_interval)
    if args.verbose >= 1:  # the console: one table per --log-interval env steps; TensorBoard gets everything
        logger.output_formats.append(table)
    model.set_logger(logger)
    callbacks: list[BaseCallback] = [RunFolderGuard(run_dir)]
    eval_cb = None
    if eval_env is not None:
        eval_cb = EnvStepEvalCallback(
            eval_env,
            run["eval_freq"],
            log_path=run_dir,
            best_model_save_path=run_dir,
            seed=run["seed"] + 10_000,
            verbose=max(0, args.verbose - 1),
        )
        callbacks.append(eval_cb)
    monitor_path = os.path.join(run_dir, "monitor.csv")
    if state is not None:
        EpisodeCSVCallback.truncate(monitor_path, state["monitor_csv_bytes"])
        if eval_cb is not None and state.get("eval") is not None:
            eval_cb.set_state(state["eval"])
    csv_cb = EpisodeCSVCallback(monitor_path, model.agent_spec.names, append=state is not None, env_id=task)
    callbacks.append(csv_cb)
    progress = None
    if args.verbose >= 1:  # after the evaluation, whose result it prints
        progress = ConsoleProgress(total, args.log_interval, eval_cb, bar=True if args.progress else None)
        callbacks.append(progress)

    if args.verbose >= 1:
        print(f"{display_name(run)} on {task}: {total:,} env steps, {n_envs} env copies, seed {run['seed']}")
        print(f"Logs: {run_dir}")
        print(f"TensorBoard: tensorboard --logdir {run['tensorboard_root']}")
        print(f"Env: {env_backend_line(env, backend, hp.get('env_wrapper'), task)}; device: {model.device}")
        if getattr(model, "compile_agent_models", False) and model._compile_fallback is None:
            print(
                "Agent models: compiled update rounds (torch.compile); the first round compiles them, up to a "
                "minute on a machine that has not compiled them before (-params compile_agent_models:False: eager)"
            )
        if found:
            print(f"Resuming from the checkpoint at {found[0]:,} env steps")
    if found and not (state["exact"] and state["envs"] is not None) and args.verbose >= 0:
        print(
            f"note: the checkpoint at {found[0]:,} env steps holds no env states (an interrupted run, or envs that "
            "cannot save theirs, e.g. under SuperSuit wrappers): the resumed run starts new episodes. An own env "
            "resumes exactly, mid-episode, where its ParallelEnv has get_state() and set_state(state) methods "
            "(docs/api.md, own tasks)",
            file=sys.stderr,
        )

    def checkpoint(exact: bool) -> int:
        extra = {"eval": eval_cb.get_state() if eval_cb is not None else None, "monitor_csv_bytes": csv_cb.size()}
        return ckpt.save_checkpoint(model, run_dir, extra, exact=exact, keep_buffers=run.get("keep_buffers", 2))

    save_freq = run["save_freq"]
    start = time.time()
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous_handler = signal.signal(signal.SIGTERM, _raise_terminated) if in_main_thread else None
    try:
        while model.num_timesteps < total:
            target = total
            if save_freq > 0:
                target = min(total, (model.num_timesteps // save_freq + 1) * save_freq)
            # Chunks end at the same env steps in a straight and in a resumed run, so both compute the same.
            model.learn(target - model.num_timesteps, callback=callbacks, reset_num_timesteps=False, log_interval=4)
            if save_freq > 0 and model.num_timesteps < total:
                checkpoint(exact=True)
    except OutputFolderUnwritableError as err:  # made read-only or immutable during the run
        kept = ckpt.checkpoint_steps(run_dir)
        raise UserError(
            f"{err}: the run stops at {model.num_timesteps:,} env steps"
            + (f"; its checkpoint at {kept[0]:,} env steps is kept" if kept else "")
            + f". Make the folder writable, then continue with: python -m sb3_marl.zoo --resume {run_dir}"
        ) from None
    except KeyboardInterrupt as err:
        if in_main_thread:  # a second SIGTERM during the checkpoint would cut it short
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
        step = checkpoint(exact=False)
        what = "Terminated (SIGTERM)" if isinstance(err, Terminated) else "Interrupted"
        print(
            f"\n{what}: checkpoint at {step:,} env steps written. Continue with:\n"
            f"  python -m sb3_marl.zoo --resume {run_dir}",
            file=sys.stderr,
        )
        return 128 + err.signum if isinstance(err, Terminated) else 130
    finally:
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous_handler)
        csv_cb.close()
        if progress is not None:
            progress.close()

    if args.verbose >= 1:
        table.finish(model.num_timesteps)
    model_path = os.path.join(run_dir, f"{task_folder_name(task)}.zip")
    try:
        write_in_folder(
            run_dir,
            lambda: atomic_model_save(model, model_path),
            f"the run folder {run_dir} was removed during the run; the final model is not written",
        )
    except OutputFolderUnwritableError as err:
        raise UserError(
            f"{err}: the final model is not written; make the folder writable and --resume {run_dir}"
        ) from None
    if not run.get("save_replay_buffer"):
        ckpt.remove_resume_files(run_dir)
    run["finished"] = True
    run["n_updates"] = int(model._n_updates)  # what a sweep's report checks: a run that never trained says so
    save_run_file(run)
    wall = time.time() - start
    if args.verbose >= 0:
        print(f"Finished {display_name(run)} on {task} after {model.num_timesteps:,} env steps in {wall:.0f} s")
        if eval_cb is not None and eval_cb.evaluations_timesteps:
            print(
                f"  final evaluation: success rate {eval_cb.last_success_rate:.2f}, "
                f"mean return {eval_cb.last_mean_reward:.2f} ({run['eval_episodes']} episodes)"
            )
        print(f"  model: {model_path}")
    return 0


if __name__ == "__main__":  # the command is the package's; importing cli here would close a circle
    sys.exit("the zoo's command is python -m sb3_marl.zoo (this module holds its training)")
