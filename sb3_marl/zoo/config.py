"""Hyperparameter files (``zoo_configs/<algo>.yml``, package data as rl_zoo3's), ``-params key:value``
overrides and their validation.

Like rl_zoo3, a file maps task names (and ``default`` for any other task) to hyperparameters. Nothing is
``eval``-ed: YAML is read with ``safe_load``, and ``policy_kwargs`` may be a mapping or rl_zoo3's
``"dict(net_arch=[64, 64], activation_fn=nn.ReLU)"`` string, parsed as literals.
"""

from __future__ import annotations

import inspect
import os
from typing import Any

import yaml
from torch import nn

from sb3_marl.envs.wrappers import parallel_env_wrapper
from sb3_marl.maddpg import MADDPG
from sb3_marl.rec_maddpg import RecMADDPG
from sb3_marl.zoo.params import (
    ACTIVATION_NAMES,
    ParamError,
    check_value,
    is_schedule_string,
    policy_kwargs_of,
    schedule_start,
)
from sb3_marl.zoo.params import parse_key_values as params_parse_key_values

# zoo_configs/ at the repository root, reached from the package through the link sb3_marl/zoo/hyperparams (as
# rl_zoo3 links its hyperparams/), so that editable and wheel installs (package data) read the same files
CONFIG_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "hyperparams")
#: the one algorithm registry (rl_zoo3's ``ALGOS``): zoo name -> class; TensorBoard runs take the class name
ALGOS: dict[str, type[MADDPG]] = {"rec_maddpg": RecMADDPG, "maddpg": MADDPG}
#: variants: a name of their own for an algorithm of ALGOS with some hyperparameters set (``--algo`` and sweeps
#: take the name; the runs sit under it in log folders, sweeps and reports, beside the algorithms)
VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "rec_maddpg_lstm_actor": ("rec_maddpg", {"policy_kwargs": {"recurrent_actor": True}}),
}
#: every name ``--algo`` accepts
ALGO_NAMES = (*ALGOS, *VARIANTS)
#: policy_kwargs only Rec-MADDPG's policy takes
RECURRENT_POLICY_KWARGS = ("lstm_hidden_size", "recurrent_actor", "recurrent_agent_models")

#: constructor arguments the command line sets itself
CLI_OWNED = ("policy", "env", "_init_setup_model", "tensorboard_log", "verbose", "seed", "device")
ACTIVATIONS = {name: getattr(nn, name) for name in ACTIVATION_NAMES}


class ConfigError(ValueError):
    """A bad hyperparameter file or override; the message names the file, the task and the key."""


def resolve_algo(name: str) -> tuple[str, dict[str, Any]]:
    """An ``--algo`` name -> the algorithm of :data:`ALGOS` and the hyperparameters its variant sets."""
    if name in VARIANTS:
        algo, params = VARIANTS[name]
        return algo, {k: dict(v) if isinstance(v, dict) else v for k, v in params.items()}
    if name in ALGOS:
        return name, {}
    raise ConfigError(f"unknown algo {name!r}; accepted: {', '.join(ALGO_NAMES)}")


def algo_label(algo: str, hyperparams: dict[str, Any]) -> str:
    """The name a run goes by (its log folder, sweep and report rows): the variant whose hyperparameters it has,
    else the algorithm's."""
    policy_kwargs = hyperparams.get("policy_kwargs") or {}
    for name, (base, params) in VARIANTS.items():
        wanted = params.get("policy_kwargs", {})
        if base == algo and all(policy_kwargs.get(k) == v for k, v in wanted.items()):
            return name
    return algo


def check_algo_hyperparams(algo: str, hyperparams: dict[str, Any], where: str) -> None:
    """Hyperparameters that the algorithm's policy does not take, named with the one that does."""
    if algo == "rec_maddpg":
        return
    given = [k for k in RECURRENT_POLICY_KWARGS if k in (hyperparams.get("policy_kwargs") or {})]
    if given:
        raise ConfigError(
            f"{where}: policy_kwargs {', '.join(given)} belong to rec_maddpg's recurrent policy; {algo} has none"
        )


def default_config_file(algo: str) -> str:
    return os.path.join(CONFIG_DIR, f"{algo}.yml")


def constructor_types() -> dict[str, tuple[type, ...]]:
    """Accepted YAML types of every constructor argument, from the defaults of MADDPG's (RecMADDPG takes the same)."""
    types: dict[str, tuple[type, ...]] = {}
    for name, param in inspect.signature(MADDPG.__init__).parameters.items():
        if name in ("self", *CLI_OWNED) or name == "policy_kwargs":
            continue
        default = param.default
        if isinstance(default, bool):
            types[name] = (bool,)
        elif isinstance(default, int):
            types[name] = (int,)
        elif name == "learning_starts":
            types[name] = (int, type(None))
        elif isinstance(default, float) or default is None:
            types[name] = (int, float, type(None)) if default is None else (int, float)
        elif isinstance(default, str):
            types[name] = (str,)
        else:
            types[name] = (object,)
    types["thesis_code_compat"] = (bool, str, list)  # all, none, or names of the thesis code's items
    return types


def schedule_of(value: Any) -> Any:
    """``lin_X`` as SB3's linear schedule from X to 0 over the run (rl_zoo3's ``linear_schedule``); other values
    unchanged."""
    if not is_schedule_string(value):
        return value
    from stable_baselines3.common.utils import LinearSchedule

    return LinearSchedule(schedule_start(value), 0.0, 1.0)


def parse_policy_kwargs(value: Any, where: str) -> dict[str, Any]:
    """A ``policy_kwargs`` mapping or rl_zoo3 string into constructor kwargs (activation names -> classes)."""
    try:
        out = policy_kwargs_of(value, where)
    except ParamError as err:
        raise ConfigError(str(err)) from None
    if "activation_fn" in out:
        out["activation_fn"] = ACTIVATIONS[out["activation_fn"]]
    return out


def validate_hyperparams(params: dict[str, Any], where: str) -> dict[str, Any]:
    """Check every key and type; returns a copy with ``policy_kwargs`` parsed."""
    out: dict[str, Any] = {}
    for key, value in params.items():
        try:
            check_value(key, value, where)
        except ParamError as err:
            raise ConfigError(str(err)) from None
        if key == "policy_kwargs":
            out[key] = parse_policy_kwargs(value, where)
            continue
        if key == "env_wrapper":
            try:
                parallel_env_wrapper(value)  # imports every wrapper: a bad name fails before anything is written
            except ValueError as err:
                raise ConfigError(f"{where}: {err}") from None
        out[key] = value
    return out


def load_config_file(path: str) -> dict[str, Any]:
    """Read a hyperparameter file; a syntax error names the file and line."""
    if not os.path.isfile(path):
        raise ConfigError(f"hyperparameter file {path} does not exist")
    try:
        with open(path) as f:
            data = yaml.safe_load(f)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        line = f", line {mark.line + 1}" if mark is not None else ""
        problem = getattr(err, "problem", None) or str(err)
        raise ConfigError(f"{path}{line}: malformed YAML ({problem})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of task names to hyperparameters, got {type(data).__name__}")
    for task, entry in data.items():
        if not isinstance(entry, dict):
            raise ConfigError(f"{path}, task {task}: expected a mapping of hyperparameters, got {entry!r}")
    return data


def task_hyperparams(path: str, task: str) -> dict[str, Any]:
    """The entry for ``task`` (or ``default``) of a file, validated."""
    data = load_config_file(path)
    key = task if task in data else "default"
    if key not in data:
        raise ConfigError(f"{path}: no entry for task {task!r} and no 'default' entry")
    return validate_hyperparams(dict(data[key]), f"{path}, task {key}")


def parse_key_values(items: list[str] | None, what: str) -> dict[str, Any]:
    """``["key:value", ...]`` into a dict (:func:`sb3_marl.zoo.params.parse_key_values`), a ConfigError on a
    missing colon."""
    try:
        return params_parse_key_values(items, what)
    except ParamError as err:
        raise ConfigError(str(err)) from None
