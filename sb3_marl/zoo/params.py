"""The zoo's hyperparameter keys and the values they take, checked without importing torch or the algorithms.

``-params`` mistakes are answered before the heavy imports (:func:`check_params`, from the command line's check);
:mod:`sb3_marl.zoo.config` reads the YAML files with the same rules and holds :data:`PARAM_TYPES` to the algorithms'
constructors (a test compares them). Only the standard library and PyYAML here.
"""

from __future__ import annotations

import ast
import re
from typing import Any

import yaml

from sb3_marl.common.thesis_code_items import select_items

NONE = type(None)
#: every constructor argument a hyperparameter file or ``-params`` may set, with the YAML types it takes (the
#: defaults' types of ``MADDPG.__init__``, which RecMADDPG shares)
CONSTRUCTOR_TYPES: dict[str, tuple[type, ...]] = {
    "learning_rate": (int, float),
    "critic_learning_rate": (int, float),
    "buffer_size": (int,),
    "learning_starts": (int, NONE),
    "batch_size": (int,),
    "tau": (int, float),
    "gamma": (int, float),
    "train_freq": (int,),
    "gradient_steps": (int,),
    "gumbel_temperature": (int, float),
    "actor_logit_reg": (int, float),
    "max_grad_norm": (int, float),
    "critic_inputs": (str,),
    "other_obs_sigma": (int, float),
    "other_act_tau": (int, float, NONE),
    "use_agent_models": (bool,),
    "model_learning_rate": (int, float),
    "model_gradient_steps": (int,),
    "model_batch_size": (int,),
    "model_window": (int,),
    "model_entropy_coef": (int, float),
    "thesis_code_compat": (bool, str, list),  # all, none, or names of the thesis code's items
    "n_envs": (int,),
    "max_episode_steps": (int, float, NONE),
    "fast_cpu": (bool,),
    "compile_agent_models": (bool,),
    "stats_window_size": (int,),
}
#: keys of a task's entry that are not constructor arguments
RUN_KEYS: dict[str, tuple[type, ...]] = {
    "n_timesteps": (int,),
    "policy": (str,),
    "n_envs": (int,),
    "env_kwargs": (dict,),
    "env_wrapper": (str, dict, list, NONE),
    "policy_kwargs": (dict, str),
}
PARAM_TYPES: dict[str, tuple[type, ...]] = {**CONSTRUCTOR_TYPES, **RUN_KEYS}
POLICY_KWARGS: dict[str, tuple[type, ...]] = {
    "net_arch": (list,),
    "activation_fn": (str,),
    "box_noise_std": (int, float),
    "lstm_hidden_size": (int,),
    "recurrent_actor": (bool,),
    "recurrent_agent_models": (bool,),
}
#: the activation functions ``policy_kwargs`` may name (``nn.<name>``)
ACTIVATION_NAMES = ("ReLU", "Tanh", "ELU", "LeakyReLU", "SiLU")
#: hyperparameters that take rl_zoo3's schedule strings, ``lin_<initial value>`` (linear from it to 0)
SCHEDULE_KEYS = ("learning_rate", "critic_learning_rate", "model_learning_rate")
_SCHEDULE = re.compile(r"lin_([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)")


class ParamError(ValueError):
    """A bad hyperparameter; the message names where it came from, the key and what it accepts."""


def is_schedule_string(value: Any) -> bool:
    return isinstance(value, str) and _SCHEDULE.fullmatch(value) is not None


def schedule_start(value: str) -> float:
    """The initial value of a ``lin_X`` string."""
    return float(_SCHEDULE.fullmatch(value).group(1))


def type_ok(value: Any, accepted: tuple[type, ...]) -> bool:
    if isinstance(value, bool) and bool not in accepted:
        return False  # YAML's true/false is not a number
    return isinstance(value, accepted)


def type_names(accepted: tuple[type, ...]) -> str:
    return " or ".join("null" if t is NONE else t.__name__ for t in accepted)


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
            raise ParamError(f"{what} expects key:value items, got {item!r}")
        out[key] = parse_value(value)
    return out


def policy_kwargs_of(value: Any, where: str) -> dict[str, Any]:
    """A ``policy_kwargs`` mapping or rl_zoo3 string, checked; activations stay names (``"ReLU"``)."""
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
            message = f"{where}: policy_kwargs {value!r} is not a dict(key=literal, ...) expression ({err})"
            raise ParamError(message) from None
        value = parsed
    if not isinstance(value, dict):
        raise ParamError(f"{where}: policy_kwargs must be a mapping, got {value!r}")
    out: dict[str, Any] = {}
    for key, item in value.items():
        if key not in POLICY_KWARGS:
            raise ParamError(f"{where}: unknown policy_kwargs key {key!r}; accepted: {sorted(POLICY_KWARGS)}")
        if not type_ok(item, POLICY_KWARGS[key]):
            raise ParamError(f"{where}: policy_kwargs {key} must be {type_names(POLICY_KWARGS[key])}, got {item!r}")
        if key == "net_arch" and not all(isinstance(w, int) and not isinstance(w, bool) and w > 0 for w in item):
            raise ParamError(f"{where}: policy_kwargs net_arch must be a list of positive integers, got {item!r}")
        if key == "activation_fn":
            item = item.removeprefix("nn.")
            if item not in ACTIVATION_NAMES:
                raise ParamError(f"{where}: unknown activation_fn {value[key]!r}; accepted: {sorted(ACTIVATION_NAMES)}")
        out[key] = item
    return out


def check_value(key: str, value: Any, where: str) -> None:
    """One hyperparameter's key and type (schedules, ``n_timesteps`` / ``n_envs`` >= 1)."""
    if key not in PARAM_TYPES:
        raise ParamError(f"{where}: unknown key {key!r}; accepted: {', '.join(sorted(PARAM_TYPES))}")
    if key == "policy_kwargs":
        policy_kwargs_of(value, where)
        return
    if key in SCHEDULE_KEYS and is_schedule_string(value):
        return
    if not type_ok(value, PARAM_TYPES[key]):
        accepted = type_names(PARAM_TYPES[key])
        if key in SCHEDULE_KEYS:
            accepted += " or 'lin_<value>' (a linear schedule)"
        raise ParamError(f"{where}: {key} must be {accepted}, got {value!r}")
    if key in ("n_timesteps", "n_envs") and value < 1:
        raise ParamError(f"{where}: {key} must be >= 1, got {value!r}")


def check_params(items: list[str] | None, algo: str, where: str = "-params") -> dict[str, Any]:
    """The ``-params`` of a command line, parsed and checked for ``algo`` (a zoo name: ``maddpg`` or a Rec-MADDPG
    one); what needs the algorithms (an env wrapper's name, the constructors' own checks) is checked later.

    :raise ParamError: the first bad item, named with what it accepts
    """
    params = parse_key_values(items, where)
    for key, value in params.items():
        check_value(key, value, where)
    try:  # the names of the thesis code's items (none given: False, nothing to check)
        select_items(params.get("thesis_code_compat", False), recurrent=algo != "maddpg")
    except ValueError as err:
        raise ParamError(f"{where}: {err}") from None
    return params


__all__ = ["PARAM_TYPES", "ParamError", "check_params", "parse_key_values", "parse_value"]
