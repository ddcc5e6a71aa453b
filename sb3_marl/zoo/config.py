"""Hyperparameter files (``zoo_configs/<algo>.yml``, package data as rl_zoo3's), ``-params key:value``
overrides and their validation.

Like rl_zoo3, a file maps task names (and ``default`` for any other task) to hyperparameters. Nothing is
``eval``-ed: YAML is read with ``safe_load``, and ``policy_kwargs`` may be a mapping or rl_zoo3's
``"dict(net_arch=[64, 64], activation_fn=nn.ReLU)"`` string, parsed as literals.
"""

from __future__ import annotations

import ast
import inspect
import os
import re
from typing import Any

import yaml
from torch import nn

from sb3_marl.envs.wrappers import parallel_env_wrapper
from sb3_marl.maddpg import MADDPG
from sb3_marl.rec_maddpg import RecMADDPG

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
RECURRENT_POLICY_KWARGS = ("lstm_hidden_size", "recurrent_actor")

#: keys of a task's entry that are not constructor arguments
RUN_KEYS: dict[str, tuple[type, ...]] = {
    "n_timesteps": (int,),
    "policy": (str,),
    "n_envs": (int,),
    "env_kwargs": (dict,),
    "env_wrapper": (str, dict, list, type(None)),
    "policy_kwargs": (dict, str),
}
#: constructor arguments the command line sets itself
CLI_OWNED = ("policy", "env", "_init_setup_model", "tensorboard_log", "verbose", "seed", "device")
ACTIVATIONS = {"ReLU": nn.ReLU, "Tanh": nn.Tanh, "ELU": nn.ELU, "LeakyReLU": nn.LeakyReLU, "SiLU": nn.SiLU}
POLICY_KWARGS: dict[str, tuple[type, ...]] = {
    "net_arch": (list,),
    "activation_fn": (str,),
    "box_noise_std": (int, float),
    "lstm_hidden_size": (int,),
    "recurrent_actor": (bool,),
}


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


#: hyperparameters that take rl_zoo3's schedule strings, ``lin_<initial value>`` (linear from it to 0)
SCHEDULE_KEYS = ("learning_rate", "critic_learning_rate", "model_learning_rate")
_SCHEDULE = re.compile(r"lin_([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)")


def is_schedule_string(value: Any) -> bool:
    return isinstance(value, str) and _SCHEDULE.fullmatch(value) is not None


def schedule_of(value: Any) -> Any:
    """``lin_X`` as SB3's linear schedule from X to 0 over the run (rl_zoo3's ``linear_schedule``); other values
    unchanged."""
    if not is_schedule_string(value):
        return value
    from stable_baselines3.common.utils import LinearSchedule

    return LinearSchedule(float(_SCHEDULE.fullmatch(value).group(1)), 0.0, 1.0)


def _type_ok(value: Any, accepted: tuple[type, ...]) -> bool:
    if isinstance(value, bool) and bool not in accepted:
        return False  # YAML's true/false is not a number
    return isinstance(value, accepted)


def _type_names(accepted: tuple[type, ...]) -> str:
    return " or ".join("null" if t is type(None) else t.__name__ for t in accepted)


def parse_policy_kwargs(value: Any, where: str) -> dict[str, Any]:
    """A ``policy_kwargs`` mapping or rl_zoo3 string into constructor kwargs (activation names -> classes)."""
    if isinstance(value, str):
        try:
            tree = ast.parse(value.strip(), mode="eval").body
            if not (isinstance(tree, ast.Call) and isinstance(tree.func, ast.Name) and tree.func.id == "dict"):
                raise ValueError("not a dict(...) expression")
            if tree.args:
                raise ValueError("positional arguments")
            parsed: dict[str, Any] = {}
            for kw in tree.keywords:
                node = kw.value
                if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "nn":
                    parsed[kw.arg] = node.attr
                else:
                    parsed[kw.arg] = ast.literal_eval(node)
        except (SyntaxError, ValueError) as err:
            raise ConfigError(
                f"{where}: policy_kwargs {value!r} is not a dict(key=literal, ...) expression ({err})"
            ) from None
        value = parsed
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: policy_kwargs must be a mapping, got {value!r}")
    out: dict[str, Any] = {}
    for key, item in value.items():
        if key not in POLICY_KWARGS:
            raise ConfigError(f"{where}: unknown policy_kwargs key {key!r}; accepted: {sorted(POLICY_KWARGS)}")
        if not _type_ok(item, POLICY_KWARGS[key]):
            raise ConfigError(f"{where}: policy_kwargs {key} must be {_type_names(POLICY_KWARGS[key])}, got {item!r}")
        if key == "net_arch" and not all(isinstance(w, int) and not isinstance(w, bool) and w > 0 for w in item):
            raise ConfigError(f"{where}: policy_kwargs net_arch must be a list of positive integers, got {item!r}")
        if key == "activation_fn":
            name = item.removeprefix("nn.")
            if name not in ACTIVATIONS:
                raise ConfigError(f"{where}: unknown activation_fn {item!r}; accepted: {sorted(ACTIVATIONS)}")
            item = ACTIVATIONS[name]
        out[key] = item
    return out


def validate_hyperparams(params: dict[str, Any], where: str) -> dict[str, Any]:
    """Check every key and type; returns a copy with ``policy_kwargs`` parsed."""
    types = {**constructor_types(), **RUN_KEYS}
    out: dict[str, Any] = {}
    for key, value in params.items():
        if key not in types:
            raise ConfigError(f"{where}: unknown key {key!r}; accepted: {', '.join(sorted(types))}")
        if key == "policy_kwargs":
            out[key] = parse_policy_kwargs(value, where)
            continue
        if key == "env_wrapper":
            try:
                parallel_env_wrapper(value)  # imports every wrapper: a bad name fails before anything is written
            except ValueError as err:
                raise ConfigError(f"{where}: {err}") from None
        if key in SCHEDULE_KEYS and is_schedule_string(value):
            out[key] = value  # turned into the schedule when the model is built; recorded as given
            continue
        if not _type_ok(value, types[key]):
            accepted = _type_names(types[key])
            if key in SCHEDULE_KEYS:
                accepted += " or 'lin_<value>' (a linear schedule)"
            raise ConfigError(f"{where}: {key} must be {accepted}, got {value!r}")
        if key in ("n_timesteps", "n_envs") and value < 1:
            raise ConfigError(f"{where}: {key} must be >= 1, got {value!r}")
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


def parse_value(text: str) -> Any:
    """A command-line value: int, float, bool, null, a YAML list/mapping, or the string itself."""
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    if text.startswith("dict("):
        return text
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def parse_key_values(items: list[str] | None, what: str) -> dict[str, Any]:
    """``["key:value", ...]`` into a dict; a missing colon is an error naming the item."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition(":")
        if not sep or not key:
            raise ConfigError(f"{what} expects key:value items, got {item!r}")
        out[key] = parse_value(value)
    return out
