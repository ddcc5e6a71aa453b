"""The machine a benchmark ran on: speeds differ several-fold between machines, so every result records it."""

from __future__ import annotations

import json
import os
import platform
import subprocess
from typing import Any

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def machine() -> dict[str, Any]:
    """CPU model, cores, OS, Python, torch and numpy versions, and the GPUs' names where CUDA is available."""
    import numpy as np
    import torch as th

    cpu = ""
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), "")
    except OSError:
        pass
    info = {
        "cpu": cpu or platform.processor(),
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": th.__version__,
        "numpy": np.__version__,
    }
    if th.cuda.is_available():  # the GPUs a --device cuda figure ran on
        info["gpus"] = [th.cuda.get_device_name(i) for i in range(th.cuda.device_count())]
    return info


def machine_line() -> str:
    """:func:`machine` as one line."""
    m = machine()
    return f"{m['cpu']}, {m['cores']} cores, {m['platform']}, Python {m['python']}, torch {m['torch']}"


def code_commit() -> str | None:
    """The git commit of the code a benchmark ran, ``+changes`` appended when the package or the benchmarks differ
    from it (edited or new files); ``None`` outside a git checkout or without git, so that a finished benchmark
    never fails on it. A results file gathers sections from several commits, so each section records its own."""

    def git(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["git", "-C", REPO, *args], capture_output=True, text=True, check=False)

    try:
        head = git("rev-parse", "--short", "HEAD")
    except OSError:  # no git executable
        return None
    if head.returncode != 0:
        return None
    changed = git("status", "--porcelain", "--", "sb3_marl", "benchmarks/*.py").stdout.strip() != ""
    return head.stdout.strip() + ("+changes" if changed else "")


def atomic_write_json(path: str, data: Any) -> None:
    """A results file written whole or not at all (a run cut short leaves the previous one)."""
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1)
    os.replace(tmp, path)


def save_section(name: str, data: Any, path: str, per_section: bool = False) -> None:
    """Write one section of a results file, keeping its others, with the machine and the commit it ran on.

    :param name: the section's key
    :param data: the section
    :param path: the results file (its folder is made where missing)
    :param per_section: the machine and the commit go into the section itself (``card_line.json``: each section its
        own); otherwise the file's ``machine`` is the last section's and ``commits`` maps each section to its
        commit (``throughput.json``)
    """
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    results = {}
    if os.path.exists(path):
        with open(path) as f:
            results = json.load(f)
    if per_section:
        results[name] = {**data, "machine": machine(), "commit": code_commit()}
    else:
        results[name] = data
        results["machine"] = machine()
        results.setdefault("commits", {})[name] = code_commit()
    atomic_write_json(path, results)
