"""Search spaces of ``-optimize``, one function per algorithm (rl_zoo3's ``hyperparams_opt.py``).

Each function draws hyperparameters from an Optuna trial and returns them as the YAML keys of ``zoo_configs/``
(``policy_kwargs`` a mapping). They replace the task's entry (after ``-params``) in the trial's run; anything not
drawn keeps its value there.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

NET_ARCHS = {"small": [64, 64], "medium": [128, 128], "big": [256, 256]}


def _shared(trial: Any) -> dict[str, Any]:
    """What MADDPG and Rec-MADDPG share: the rates, targets, networks, Gumbel-Softmax and agent models."""
    params: dict[str, Any] = {
        "learning_rate": trial.suggest_float("learning_rate", 1e-4, 1e-2, log=True),
        "critic_learning_rate": trial.suggest_float("critic_learning_rate", 1e-4, 3e-2, log=True),
        "gamma": trial.suggest_categorical("gamma", [0.9, 0.95, 0.98, 0.99]),
        "tau": trial.suggest_categorical("tau", [0.001, 0.005, 0.01, 0.02, 0.05]),
        "train_freq": trial.suggest_categorical("train_freq", [25, 50, 100, 200]),
        "gumbel_temperature": trial.suggest_categorical("gumbel_temperature", [0.5, 0.75, 1.0, 1.5, 2.0]),
        "policy_kwargs": {"net_arch": NET_ARCHS[trial.suggest_categorical("net_arch", list(NET_ARCHS))]},
    }
    params["use_agent_models"] = trial.suggest_categorical("use_agent_models", [True, False])
    if params["use_agent_models"]:  # their settings only where they are used
        params["model_learning_rate"] = trial.suggest_float("model_learning_rate", 1e-5, 1e-3, log=True)
        params["model_gradient_steps"] = trial.suggest_categorical("model_gradient_steps", [1, 5, 10, 20])
    return params


def sample_maddpg_params(trial: Any) -> dict[str, Any]:
    """MADDPG: ``batch_size`` counts transitions."""
    params = _shared(trial)
    params["batch_size"] = trial.suggest_categorical("batch_size", [256, 512, 1024, 2048])
    return params


def sample_rec_maddpg_params(trial: Any) -> dict[str, Any]:
    """Rec-MADDPG: ``batch_size`` counts whole episodes; the LSTM critic's width too."""
    params = _shared(trial)
    params["batch_size"] = trial.suggest_categorical("batch_size", [32, 64, 128, 256, 512])
    params["policy_kwargs"]["lstm_hidden_size"] = trial.suggest_categorical("lstm_hidden_size", [32, 64, 128])
    return params


#: ``--algo`` name -> its search space (a variant searches its algorithm's; its own settings stay fixed)
HYPERPARAMS_SAMPLER: dict[str, Callable[[Any], dict[str, Any]]] = {
    "maddpg": sample_maddpg_params,
    "rec_maddpg": sample_rec_maddpg_params,
    "rec_maddpg_lstm_actor": sample_rec_maddpg_params,
}
