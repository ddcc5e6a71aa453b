"""What the zoo's commands share: the run file's name, the user's-mistake error, folder and task-name helpers.

Only the standard library is imported here, so that every module of the zoo, the command line
(:mod:`sb3_marl.zoo.cli`, checked before torch is imported) included, can import it: the zoo's modules import one
another without a circle (``tests/test_zoo_imports.py``).
"""

from __future__ import annotations

import importlib
import os
import tempfile
from typing import Any

#: marks a folder as a zoo run and records its progress
RUN_FILE = "run.yml"


class UserError(Exception):
    """A mistake on the command line: printed as one message, exit code 2."""


def task_folder_name(task: str) -> str:
    """The task's name in run folders and TensorBoard (rl_zoo3 turns ``/`` of an env id into ``-``; so is ``:``)."""
    return task.replace("/", "-").replace(":", "-")


def import_gym_packages(modules: list[str]) -> None:
    """Import the ``--gym-packages`` modules (rl_zoo3's flag), e.g. ones that register own tasks."""
    for name in modules:
        try:
            importlib.import_module(name)
        except ImportError as err:
            raise UserError(f"--gym-packages {name}: cannot import it ({err})") from None


def check_writable_folder(path: str, flag: str) -> None:
    """``path`` is a folder we can write in, or one we can create: a UserError naming it otherwise. Nothing stays
    written (a temporary file in the nearest existing folder, removed at once)."""
    existing = os.path.abspath(path)
    while not os.path.exists(existing):
        existing = os.path.dirname(existing)
    if not os.path.isdir(existing):
        raise UserError(f"{flag} {path}: {existing} is a file, not a folder")
    check_can_write_in(existing, f"{flag} {path}")


def check_can_write_in(folder: str, what: str) -> None:
    """A temporary file in ``folder``, removed at once; a UserError starting with ``what`` when it cannot be."""
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as err:
        raise UserError(f"{what}: cannot write in {folder} ({err.strerror or err})") from None


def yaml_safe(hyperparams: dict[str, Any]) -> dict[str, Any]:
    """Hyperparameters as YAML (``run.yml``, ``config.yml``, a trial's record) can hold them: the activation class
    of ``policy_kwargs`` by its name, ``nn.ReLU`` (as rl_zoo3 writes it)."""
    out = dict(hyperparams)
    if "policy_kwargs" in out:
        kwargs = dict(out["policy_kwargs"])
        if "activation_fn" in kwargs:
            kwargs["activation_fn"] = f"nn.{kwargs['activation_fn'].__name__}"
        out["policy_kwargs"] = kwargs
    return out
