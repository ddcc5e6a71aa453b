"""The thesis report's numbers, computed from its committed runs: the tables that ``campaign.py report`` writes
between markers into ``README.md`` and ``docs/results/thesis/README.md``, ``progress.md``, and the checks of
``campaign.py report --check``.

A table is a block between ``<!-- generated: NAME -->`` and ``<!-- end: NAME -->``; everything outside the blocks is
written by hand and says what the numbers mean. Run folders are the zoo's (``run.yml``, ``evaluations.npz``); "final"
is a run's last evaluation (50 deterministic episodes), "last 10" the mean of its last 10 evaluations.
"""

from __future__ import annotations

import glob
import os
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import yaml
from scipy import optimize, stats

START, END = "<!-- generated: {} -->", "<!-- end: {} -->"


class StaleBlock(Exception):
    """A file whose generated block differs from what its runs give now."""


# -- runs ----------------------------------------------------------------------------------------------------------
@dataclass
class Run:
    """One finished (or unfinished) run folder's evaluations and settings."""

    path: str
    algo: str
    name: str
    seed: int
    steps: np.ndarray
    success: np.ndarray
    returns: np.ndarray
    finished: bool
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def final_success(self) -> float:
        return float(self.success[-1])

    @property
    def final_return(self) -> float:
        return float(self.returns[-1])

    @property
    def last10_success(self) -> float:
        return float(self.success[-10:].mean())

    def success_at(self, step: int) -> float | None:
        """The latest evaluation at or before ``step`` env steps (None before the first)."""
        k = np.searchsorted(self.steps, step, side="right") - 1
        return None if k < 0 else float(self.success[k])

    @property
    def best(self) -> tuple[float, int]:
        k = int(np.argmax(self.success))
        return float(self.success[k]), int(self.steps[k])


def load_run(path: str) -> Run | None:
    """The run folder at ``path`` (None where it has no evaluation yet)."""
    evaluations = os.path.join(path, "evaluations.npz")
    if not os.path.exists(evaluations):
        return None
    with np.load(evaluations) as data:
        if len(data["timesteps"]) == 0:
            return None
        steps = data["timesteps"].astype(np.int64)
        success = data["successes"].mean(axis=1)
        returns = data["results"].mean(axis=1)
    settings: dict[str, Any] = {}
    run_file = os.path.join(path, "run.yml")
    if os.path.exists(run_file):
        with open(run_file) as f:
            settings = yaml.safe_load(f) or {}
    name = os.path.basename(os.path.normpath(path))
    algo = os.path.basename(os.path.dirname(os.path.normpath(path)))
    seed = int(name.rsplit("_s", 1)[1])
    return Run(path, algo, name, seed, steps, success, returns, bool(settings.get("finished")), settings)


def cell_runs(folder: str, algo: str, cell: str, finished_only: bool = True) -> list[Run]:
    """The runs ``folder/algo/<cell>_s<seed>`` (``cell``: e.g. ``reference_act5``), by seed."""
    runs = []
    for path in glob.glob(os.path.join(folder, algo, f"{glob.escape(cell)}_s*")):
        if not re.fullmatch(rf"{re.escape(cell)}_s\d+", os.path.basename(path)):
            continue
        run = load_run(path)
        if run is not None and (run.finished or not finished_only):
            runs.append(run)
    return sorted(runs, key=lambda r: r.seed)


# -- statistics ----------------------------------------------------------------------------------------------------
def welch_p(a: list[float], b: list[float]) -> float:
    """Welch's two-sided p; NaN with fewer than 2 runs a side or no variance at all."""
    if len(a) < 2 or len(b) < 2 or (np.var(a) == 0 and np.var(b) == 0):
        return float("nan")
    return float(stats.ttest_ind(a, b, equal_var=False).pvalue)


def fmt_p(p: float) -> str:
    return "-" if np.isnan(p) else (f"{p:.3f}" if p >= 0.001 else f"{p:.1e}")


def seeds_text(values: list[float]) -> str:
    return " / ".join(f"{v:.2f}" for v in values)


def max_sd(mean: float, n: int) -> float:
    """The largest sample standard deviation of ``n`` values in [0, 1] with this mean: as many at 1 as the mean
    allows, one value between, the rest at 0."""
    total = mean * n
    ones = int(np.floor(total + 1e-12))
    values = np.zeros(n)
    values[:ones] = 1.0
    if ones < n:
        values[ones] = total - ones
    return float(np.std(values, ddof=1))


def success_bound(p: float, n: int, other_mean: float = 0.0, other_sd: float = 0.0, n_other: int = 10) -> float:
    """The largest mean final success of ``n`` runs (each in [0, 1]) whose Welch test against ``n_other`` runs of
    mean ``other_mean`` and standard deviation ``other_sd`` gives a two-sided p of ``p`` or more. For a mean above
    the other side's, p falls as the standard deviation falls, so the runs at the bound have the largest spread the
    mean allows (:func:`max_sd`)."""

    def p_at(mean: float) -> float:
        sd = max_sd(mean, n)
        se2 = sd**2 / n + other_sd**2 / n_other
        if se2 == 0:
            return 0.0
        t = (mean - other_mean) / np.sqrt(se2)
        df = se2**2 / ((sd**2 / n) ** 2 / (n - 1) + (other_sd**2 / n_other) ** 2 / (n_other - 1))
        return float(2 * stats.t.sf(abs(t), df))

    grid = np.linspace(other_mean + 1e-6, 1.0, 20001)
    ok = [m for m in grid if p_at(m) >= p]
    best = max(ok)
    upper = min(1.0, best + 1e-4)
    return float(optimize.brentq(lambda m: p_at(m) - p, best, upper)) if p_at(upper) < p else best


# -- blocks --------------------------------------------------------------------------------------------------------
def replace_block(text: str, name: str, content: str) -> str:
    """``text`` with its block ``name`` replaced by ``content``; a ValueError names a missing marker."""
    start, end = START.format(name), END.format(name)
    if start not in text or end not in text:
        raise ValueError(f"no block {name!r} (markers {start} ... {end})")
    head, rest = text.split(start, 1)
    _, tail = rest.split(end, 1)
    return f"{head}{start}\n{content.rstrip()}\n{end}{tail}"


def write_blocks(path: str, blocks: dict[str, str], check: bool) -> list[str]:
    """Write ``blocks`` into the file (or, with ``check``, compare): the names of the stale blocks."""
    with open(path) as f:
        text = f.read()
    new = text
    for name, content in blocks.items():
        new = replace_block(new, name, content)
    stale = [name for name in blocks if replace_block(text, name, blocks[name]) != text]
    if not check and new != text:
        with open(path, "w") as f:
            f.write(new)
    return stale


def markdown_table(header: list[str], rows: list[list[str]], align: str | None = None) -> str:
    align = align or "|" + "|".join("---" for _ in header) + "|"
    lines = ["| " + " | ".join(header) + " |", align]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


__all__ = [
    "Run",
    "StaleBlock",
    "cell_runs",
    "fmt_p",
    "load_run",
    "markdown_table",
    "max_sd",
    "replace_block",
    "seeds_text",
    "success_bound",
    "welch_p",
    "write_blocks",
]
