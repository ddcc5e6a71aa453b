"""The machine a benchmark ran on: speeds differ several-fold between machines, so every result records it."""

from __future__ import annotations

import os
import platform
from typing import Any


def machine() -> dict[str, Any]:
    """CPU model, cores, OS, Python, torch and numpy versions."""
    import numpy as np
    import torch as th

    cpu = ""
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), "")
    except OSError:
        pass
    return {
        "cpu": cpu or platform.processor(),
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": th.__version__,
        "numpy": np.__version__,
    }


def machine_line() -> str:
    """:func:`machine` as one line."""
    m = machine()
    return f"{m['cpu']}, {m['cores']} cores, {m['platform']}, Python {m['python']}, torch {m['torch']}"
