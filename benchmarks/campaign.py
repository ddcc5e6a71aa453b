"""The thesis campaign (issue 21) and the runs of the thesis code's semantics (issue 52): run, resumed, synced and
reported.

::

    python benchmarks/campaign.py run -f LOG_FOLDER                  # start or resume (hours; run it with nohup)
    python benchmarks/campaign.py status -f LOG_FOLDER               # each run: finished / running, env steps
    python benchmarks/campaign.py sync -f LOG_FOLDER [--grid NAME]   # finished runs -> docs/results/thesis/<folder>
    python benchmarks/campaign.py qerror                             # Q-value errors of the runs with final models
    python benchmarks/campaign.py report [--check]                   # the report's tables, from the committed runs

``run`` is one ``sb3_marl.zoo.sweep`` over a grid of :data:`GRIDS` (default ``campaign``:
``docs/results/thesis/campaign.yml``; 1 torch thread per run, as many runs as cores). Runs checkpoint every 100,000
env steps; rerunning the command resumes them. The log folder may live anywhere (it holds checkpoints and replay
buffers, GBs); ``sync`` copies what the report needs of each finished run (``evaluations.npz`` compressed,
``run.yml``, the configs, and for the grids that keep them the final model) into the grid's folder of the
repository, with paths written relative to the log folder, and ``run`` first copies those back, so that on a new
machine the sweep skips the finished runs instead of repeating them. ``report`` writes the generated tables between
their markers in ``README.md`` and ``docs/results/thesis/README.md``, ``progress.md``, ``comparison.md`` and
``report/``; ``report --check`` only compares and exits 1 naming what is stale.
"""

from __future__ import annotations

import argparse
import csv
import glob
import json
import os
import re
import shutil
import subprocess
import sys
import time
from typing import Any

import numpy as np
import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# this checkout's library before an installed one: a campaign runs the code of the checkout it is started from
sys.path.insert(0, ROOT)

import thesis_tables  # noqa: E402
from machine_info import code_commit  # noqa: E402

from sb3_marl.zoo import report as zoo_report  # noqa: E402
from sb3_marl.zoo.sweep import COLUMNS, RESULTS_FILE, run_status  # noqa: E402

THESIS_DIR = os.path.join(ROOT, "docs", "results", "thesis")
README = os.path.join(ROOT, "README.md")
GRID = os.path.join(THESIS_DIR, "campaign.yml")
RUNS = os.path.join(THESIS_DIR, "runs")
STARTS_FILE = "campaign_starts.txt"
KEPT_FILES = ("run.yml", "command.txt", "*/config.yml", "*/args.yml")
#: earlier benchmarks/learning.py runs with the campaign's settings: (file pattern, task, noise kind, level)
LEARNING_RUNS = [("learning_{algo}_reference_act5_s{seed}.json", "reference", "act", 5.0)]
#: every grid of the report: name -> (grid file, the committed runs' folder, whether their final models are kept)
GRIDS: dict[str, tuple[str, str, bool]] = {
    "campaign": ("campaign.yml", "runs", False),
    "qerror_text": ("qerror_text.yml", "runs", True),  # the campaign's settings: they join its cell
    "code_tasks": ("code_tasks.yml", "code_tasks_runs", False),
    "code_full": ("code_full.yml", "code_full_runs", False),
    "headline_code": ("headline_code.yml", "code_full_runs", True),
    "qerror_code": ("qerror_code.yml", "code_full_runs", True),
    "ablation": ("ablation.yml", "ablation_runs", True),
}

#: the thesis's findings per cell (Section 4, Figures 4.1-4.6, Tables B.1-B.5): which algorithm has the higher
#: final success by the thesis's own test ("rec_maddpg", "maddpg", "none" where its p >= 0.05, or "any" where the
#: thesis compares none), its words, its p-values (10 runs), and the words of the README's short table
THESIS = {
    ("speaker_listener", "obs", 0.6): (
        "rec_maddpg",
        "Rec-MADDPG significantly better at sigma 0.5-0.6 (Figure 4.6)",
        "success p = 0.016 (Table B.5), 0.116 (Table B.1); return p = 0.027 (Table B.3)",
        "Rec-MADDPG better",
    ),
    ("speaker_listener", "obs", 1.0): (
        "maddpg",
        "MADDPG significantly better for sigma >= 0.8 (Figures 4.1, 4.6)",
        "success p = 0.000 (Tables B.1, B.5); return p = 0.014 (Table B.3)",
        "MADDPG better",
    ),
    ("spread", "none", 0.0): (
        "any",
        "neither reaches 100% consistently (Section 4.3.2); no comparison given",
        "-",
        "neither at 100%",
    ),
    ("spread", "obs", 0.6): (
        "maddpg",
        "MADDPG up to ~40%, Rec-MADDPG < 10% (Figure 4.3)",
        "success p = 0.034 (Table B.1); return p = 0.052 (Table B.3)",
        "MADDPG better",
    ),
    ("spread", "act", 5.0): (
        "none",
        "Rec-MADDPG ~20% final (up to ~60%), MADDPG ~0% (Figure 4.4, Section 5); success not significantly apart, "
        "Rec-MADDPG significantly better returns",
        "success p = 0.261 (Table B.2); return p = 0.008 (Table B.4)",
        "success level, Rec-MADDPG better returns",
    ),
    ("speaker_listener", "act", 11.0): (
        "none",
        "both 100% at every tau (Figures 4.5, B.1)",
        "success p = 0.354 (Table B.2); return p = 0.475 (Table B.4)",
        "both 100%",
    ),
    ("reference", "obs", 0.6): (
        "none",
        "both near 0% success; Rec-MADDPG significantly better returns (Figure B.3)",
        "success p = 0.871 (Table B.1); return p = 0.000 (Table B.3)",
        "both ~0%, Rec-MADDPG better returns",
    ),
    ("reference", "act", 5.0): (
        "rec_maddpg",
        "Rec-MADDPG ~70%, MADDPG 0% (Figures 4.2, B.2)",
        "success p = 0.007 (Table B.2); return p = 0.000 (Table B.4)",
        "Rec-MADDPG better (~70% vs ~0%)",
    ),
}
#: the cells where the thesis states which algorithm has the significantly better returns (Section 4.3.3: reference
#: under obs noise, spread under action noise); its other return p-values name no direction in the text, and spread
#: sigma 0.6's "significantly higher returns" of MADDPG has p = 0.052 in Table B.3, so only its table counts there
THESIS_RETURNS = {("reference", "obs", 0.6): "rec_maddpg", ("spread", "act", 5.0): "rec_maddpg"}

#: the thesis's levels of final success where it states them for both algorithms alike: each algorithm's mean
#: final success must lie in the range for the cell to agree (the direction alone decides the other cells)
THESIS_LEVELS = {
    ("spread", "none", 0.0): (0.0, 0.95),  # "never consistently reached a success rate of 100%" (§4.3.2)
    ("speaker_listener", "act", 11.0): (0.9, 1.0),  # "both ... solve the speaker-listener task perfectly" (§4.3.3)
    ("reference", "obs", 0.6): (0.0, 0.1),  # "success rates not much higher than 0%" (§4.3.3)
}


def cell_key(name: str) -> tuple[str, str, float]:
    """``spread_obs0.6_s1`` -> ``("spread", "obs", 0.6)`` (a selection of the thesis code's items in the name,
    ``reference_act5_code-tasks_s0``, is not part of the cell)."""
    task_noise = re.sub(r"_code-[^_]+$", "", name.rsplit("_s", 1)[0])
    task, noise = task_noise.rsplit("_", 1)
    if noise == "none":
        return task, "none", 0.0
    return task, noise[:3], float(noise[3:])


def grid_file(grid: str) -> str:
    return GRID if grid == "campaign" else os.path.join(THESIS_DIR, GRIDS[grid][0])


def runs_folder(grid: str) -> str:
    """Where the grid's finished runs are committed."""
    folder = GRIDS[grid][1]
    return RUNS if folder == "runs" else os.path.join(THESIS_DIR, folder)


def restore(log_folder: str, grid: str = "campaign") -> int:
    """Copy the grid's committed finished runs into ``log_folder`` where it lacks them (the sweep then skips them)."""
    restored = 0
    for algo, name in campaign_runs(log_folder, grid):
        src, dst = os.path.join(runs_folder(grid), algo, name), os.path.join(log_folder, algo, name)
        if run_status(src) == "finished" and run_status(dst) == "new":
            shutil.copytree(src, dst, dirs_exist_ok=True)
            restored += 1
    return restored


def cmd_run(args: argparse.Namespace) -> int:
    os.makedirs(args.log_folder, exist_ok=True)
    with open(os.path.join(args.log_folder, STARTS_FILE), "a") as f:  # which code ran (a start: time, commit)
        f.write(f"{time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())} {code_commit()}\n")
    print(f"restored {restore(args.log_folder, args.grid)} finished runs from {runs_folder(args.grid)}", flush=True)
    command = [sys.executable, "-m", "sb3_marl.zoo.sweep", "--grid", grid_file(args.grid), "-f", args.log_folder]
    command += ["--workers", str(args.workers), "--threads", "1"]
    return subprocess.call(command, cwd=ROOT)


def progress(run_dir: str) -> tuple[str, int, float]:
    """Status, env steps of the last evaluation and its success rate of a run folder."""
    steps, success = 0, float("nan")
    path = os.path.join(run_dir, "evaluations.npz")
    if os.path.exists(path):
        try:
            with np.load(path) as data:
                if len(data["timesteps"]):
                    steps, success = int(data["timesteps"][-1]), float(data["successes"][-1].mean())
        except (OSError, ValueError, KeyError) as err:  # a file being written or damaged: report, go on
            return f"unreadable evaluations.npz ({err})", 0, success
    return run_status(run_dir), steps, success


def campaign_runs(log_folder: str | None = None, grid: str = "campaign") -> list[tuple[str, str]]:
    """``(algo, name)`` of every run of the grid, in the order the sweep runs them."""
    from sb3_marl.zoo import sweep

    parser = sweep.build_parser()
    spec = sweep.grid_from_file(grid_file(grid), parser)
    defaults = {k: parser.get_default(k) for k in sweep.GRID_KEYS}
    out = []
    for group in spec["groups"]:
        for cell in sweep.cells_of(argparse.Namespace(**{**defaults, **group}), parser):
            if (cell.algo, cell.name) not in out:
                out.append((cell.algo, cell.name))
    return out


def statuses(log_folder: str | None, grid: str = "campaign") -> list[tuple[str, str, str, int, float]]:
    """``(algo, name, status, env steps, last success)`` of every run of the grid, from the log folder or, for runs
    it lacks (or without one), from the committed ones."""
    rows = []
    for algo, name in campaign_runs(log_folder, grid):
        status, steps, success = ("new", 0, float("nan"))
        if log_folder is not None:
            status, steps, success = progress(os.path.join(log_folder, algo, name))
        committed = os.path.join(runs_folder(grid), algo, name)
        if status in ("new", "interrupted") and run_status(committed) == "finished":
            status, steps, success = progress(committed)
            status += " (committed)"
        rows.append(
            (algo, name, {"interrupted": "unfinished", "new": "not started"}.get(status, status), steps, success)
        )
    return rows


def cmd_status(args: argparse.Namespace) -> int:
    rows = statuses(args.log_folder, args.grid)
    for algo, name, status, steps, success in rows:
        print(f"{algo:>10} {name:<36} {status:<24} {steps:>9,} env steps  success {success:.2f}")
    print(f"{sum(r[2].startswith('finished') for r in rows)} of {len(rows)} runs finished")
    return 0


def trajectory(run_dir: str) -> list[str]:
    """A run's success at 250k, 500k, 1.0M and 1.25M env steps, its best (and where), its last 10 evaluations'
    mean: the per-run detail the report leaves to this file."""
    run = thesis_tables.load_run(run_dir)
    if run is None:
        return ["-"] * 6
    at = [run.success_at(step) for step in (250_000, 500_000, 1_000_000, 1_250_000)]
    best, where = run.best
    return [
        *("-" if v is None else f"{v:.2f}" for v in at),
        f"{best:.2f} ({where / 1e6:.2f}M)",
        f"{run.last10_success:.2f}",
    ]


def write_progress(live: dict[str, str] | None = None) -> str:
    """``docs/results/thesis/progress.md``: every run of every grid, its status, env steps and trajectory; the
    runs of ``live`` grids (grid -> log folder) as that log folder has them now."""
    live = live or {}
    lines = [
        f"# Progress of the thesis runs ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())})",
        "",
        "Every run of every grid of `benchmarks/campaign.py` (1.5M env steps each; the grids are in this folder), with "
        "its status and, for the finished ones, the success rate of the evaluation at or before 250k, 500k, 1.0M "
        "and 1.25M env steps, the best evaluation and the mean of the last 10. Unfinished runs resume from their "
        "last checkpoint (every 100,000 env steps) with `python benchmarks/campaign.py run -f LOG_FOLDER --grid "
        "NAME`; a run that is not committed is not in the report.",
        "",
    ]
    for grid in GRIDS:
        if not os.path.exists(grid_file(grid)):
            continue
        rows = statuses(live.get(grid), grid)
        done = sum(r[2].startswith("finished") for r in rows)
        lines += [
            f"## {grid} ([`{GRIDS[grid][0]}`]({GRIDS[grid][0]}), runs in `{GRIDS[grid][1]}/`): {done} of {len(rows)} "
            "finished",
            "",
            "| algo | run | status | env steps (last evaluation) | success there | 250k | 500k | 1.0M | 1.25M | best | "
            "last 10 |",
            "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for algo, name, status, steps, success in rows:
            detail = trajectory(os.path.join(runs_folder(grid), algo, name)) if status.startswith("finished") else []
            detail = detail or ["-"] * 6
            ok = "-" if np.isnan(success) else f"{success:.2f}"
            lines.append(f"| {algo} | {name} | {status} | {steps:,} | {ok} | {' | '.join(detail)} |")
        lines.append("")
    path = os.path.join(THESIS_DIR, "progress.md")
    with open(path, "w") as f:
        f.write("\n".join(lines))
    return path


def relative_records(run_dir: str, log_folder: str) -> None:
    """Write the absolute log folder of a run's ``command.txt``, ``run.yml`` and ``args.yml`` as relative to it
    (``-f .``, ``tensorboard/...``): the committed records name no path of the machine that ran them."""
    log_folder = os.path.normpath(log_folder)
    for path in [os.path.join(run_dir, n) for n in ("command.txt", "run.yml")] + glob.glob(f"{run_dir}/*/args.yml"):
        if not os.path.exists(path):
            continue
        with open(path) as f:
            text = f.read()
        new = re.sub(rf"{re.escape(log_folder)}(/|(?=\s)|$)", lambda m: "" if m.group(1) == "/" else ".", text)
        if new != text:
            with open(path, "w") as f:
                f.write(new)


def log_folder_of(run_dir: str) -> str | None:
    """The log folder a committed run ran in, from its ``run.yml`` (``tensorboard_root`` is ``<log>/tensorboard``)."""
    path = os.path.join(run_dir, "run.yml")
    if not os.path.exists(path):
        return None
    with open(path) as f:
        root = (yaml.safe_load(f) or {}).get("tensorboard_root") or ""
    return os.path.dirname(root) if os.path.isabs(root) and os.path.basename(root) == "tensorboard" else None


def cmd_sync(args: argparse.Namespace) -> int:
    """The grid's finished runs of the log folder -> its committed folder (what the report reads)."""
    copied = 0
    dest, keep_model = runs_folder(args.grid), GRIDS[args.grid][2]
    for algo, name in campaign_runs(args.log_folder, args.grid):
        src = os.path.join(args.log_folder, algo, name)
        dst = os.path.join(dest, algo, name)
        if run_status(src) != "finished" or os.path.exists(os.path.join(dst, "evaluations.npz")):
            continue
        os.makedirs(dst, exist_ok=True)
        patterns = [*KEPT_FILES, *(("*.zip",) if keep_model else ())]
        for pattern in patterns:
            for path in glob.glob(os.path.join(src, pattern)):
                if os.path.basename(path).startswith(("rl_model_", "best_model")):
                    continue  # checkpoints and the best evaluation's model stay in the log folder
                target = os.path.join(dst, os.path.relpath(path, src))
                os.makedirs(os.path.dirname(target), exist_ok=True)
                shutil.copy2(path, target)
        with np.load(os.path.join(src, "evaluations.npz")) as data:
            np.savez_compressed(os.path.join(dst, "evaluations.npz"), **{k: data[k] for k in data.files})
        relative_records(dst, args.log_folder)
        copied += 1
    print(f"copied {copied} finished runs to {dest}; {write_progress({args.grid: args.log_folder})}")
    return 0


def import_learning_runs() -> int:
    """The earlier ``benchmarks/learning.py`` runs of campaign cells as run folders of ``runs/`` (their
    evaluations every 25,000 env steps; ``results`` and ``successes`` hold each evaluation's mean)."""
    imported = 0
    for pattern, task, kind, level in LEARNING_RUNS:
        for algo in ("maddpg", "rec_maddpg"):
            for seed in range(3):
                path = os.path.join(ROOT, "benchmarks", "results", pattern.format(algo=algo, seed=seed))
                if not os.path.exists(path):
                    continue
                with open(path) as f:
                    data = json.load(f)
                if not data.get("finished"):
                    continue
                noise = "none" if kind == "none" else f"{kind}{level:g}"
                dst = os.path.join(RUNS, algo, f"{task}_{noise}_s{seed}")
                if run_status(dst) == "finished" and not os.path.exists(os.path.join(dst, "imported_from.txt")):
                    continue  # a campaign run of the cell: it wins
                os.makedirs(dst, exist_ok=True)
                evals = data["evaluations"]
                np.savez_compressed(
                    os.path.join(dst, "evaluations.npz"),
                    timesteps=np.array([e["timesteps"] for e in evals]),
                    results=np.array([[e["mean_return"]] for e in evals]),
                    successes=np.array([[e["success_rate"]] for e in evals]),
                    ep_lengths=np.zeros((len(evals), 1)),
                )
                with open(os.path.join(dst, "run.yml"), "w") as f:
                    yaml.safe_dump({"algo": algo, "task": task, "seed": seed, "finished": True}, f)
                with open(os.path.join(dst, "imported_from.txt"), "w") as f:
                    f.write(f"{os.path.relpath(path, ROOT)} ({data.get('machine', '')})\n")
                imported += 1
    return imported


def write_results_table() -> list[dict[str, str]]:
    """``runs/sweep_results.csv`` over the finished run folders of ``runs/`` (run_dir relative to it)."""
    rows = []
    for run_dir in sorted(glob.glob(os.path.join(RUNS, "*", "*_s*"))):
        if run_status(run_dir) != "finished":
            continue
        algo, name = run_dir.split(os.sep)[-2:]
        task, kind, level = cell_key(name)
        with np.load(os.path.join(run_dir, "evaluations.npz")) as data:
            success, ret = float(data["successes"][-1].mean()), float(data["results"][-1].mean())
        source = os.path.join(run_dir, "imported_from.txt")
        status = "imported: " + open(source).read().strip() if os.path.exists(source) else "finished"
        rows.append(
            dict(
                task=task,
                algo=algo,
                noise_kind=kind,
                noise_level=level,
                seed=int(name.rsplit("_s", 1)[1]),
                run_dir=os.path.join(algo, name),
                status=status,
                final_success=success,
                final_return=ret,
            )
        )
    with open(os.path.join(RUNS, RESULTS_FILE), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    return rows


def direction(diff: float, p: float, tolerance: float) -> str:
    """Which side is higher: ``"none"`` where the means are within ``tolerance`` and not significantly apart."""
    significant = not np.isnan(p) and p < 0.05
    return "none" if (abs(diff) < tolerance and not significant) else ("rec_maddpg" if diff > 0 else "maddpg")


def verdict(
    thesis_side: str,
    row_rec: dict | None,
    row_maddpg: dict | None,
    levels: tuple[float, float] | None = None,
    return_side: str | None = None,
) -> str:
    """Ours against the thesis, by the thesis's own tests: agrees / differs / not yet run (3 seeds a side needed).

    Success: the direction (which algorithm ends higher) must be the thesis's; where the thesis's success test is
    not significant (``"none"``), ours must not be significant either; ``"any"``: the thesis compares none, the
    levels decide. Means within 0.1 of each other and not significantly apart are level. With ``levels`` both
    algorithms' mean final success must lie in that range. Returns (``return_side``, where the thesis states which
    algorithm is significantly better): ours must be significantly better on the same side.
    """
    if row_rec is None or row_maddpg is None or min(row_rec["n_seeds"], row_maddpg["n_seeds"]) < 3:
        return "not yet run"
    diff = row_rec["final_success"] - row_maddpg["final_success"]
    p = row_rec.get("p_final_success_vs_maddpg", float("nan"))
    significant = not np.isnan(p) and p < 0.05
    ours = direction(diff, p, 0.1)
    seeds = f"{row_maddpg['n_seeds']} and {row_rec['n_seeds']} seeds"
    outside = [
        name
        for name, row in (("MADDPG", row_maddpg), ("Rec-MADDPG", row_rec))
        if levels is not None and not levels[0] <= row["final_success"] <= levels[1]
    ]
    if outside:
        return f"differs ({' and '.join(outside)} outside the thesis's {levels[0]:g}-{levels[1]:g})"
    if thesis_side == "any":
        higher = {"none": "neither higher", "rec_maddpg": "Rec-MADDPG higher", "maddpg": "MADDPG higher"}[ours]
        success = f"agrees (levels; the thesis compares the two only under noise; here {higher})"
    elif thesis_side == "none":
        if significant:
            side = "Rec-MADDPG" if diff > 0 else "MADDPG"
            return f"differs ({side} significantly higher: p = {p:.3g} with {seeds}; the thesis: not significant)"
        success = "agrees"
    elif ours == thesis_side:
        success = "agrees" if significant else f"agrees (direction; not significant: p = {p:.3g} with {seeds})"
    elif ours == "none":
        return f"differs (level: p = {p:.3g} with {seeds})"
    else:
        kind = "significant" if significant else "not significant"
        return f"differs (opposite; {kind}: p = {p:.3g} with {seeds})"
    if return_side is None:
        return success
    r_diff = row_rec["final_return"] - row_maddpg["final_return"]
    r_p = row_rec.get("p_final_return_vs_maddpg", float("nan"))
    ours_r = direction(r_diff, r_p, 0.0)
    thesis_words = "Rec-MADDPG's" if return_side == "rec_maddpg" else "MADDPG's"
    if ours_r == return_side and not np.isnan(r_p) and r_p < 0.05:
        return success if success == "agrees" else f"{success}; returns agree"
    if not np.isnan(r_p) and r_p >= 0.05:
        return f"differs (returns level: p = {r_p:.3g} with {seeds}; the thesis: {thesis_words} significantly better)"
    return f"differs (returns opposite: p = {r_p:.3g} with {seeds}; the thesis: {thesis_words} significantly better)"


def summary_row(runs: list[thesis_tables.Run], against: list[thesis_tables.Run] | None = None) -> dict[str, Any]:
    """A cell's row as :func:`verdict` reads it: seeds, mean final success and return, Welch p against ``against``."""
    row: dict[str, Any] = {
        "n_seeds": len(runs),
        "final_success": float(np.mean([r.final_success for r in runs])) if runs else float("nan"),
        "final_return": float(np.mean([r.final_return for r in runs])) if runs else float("nan"),
    }
    if against is not None:
        for metric in ("final_success", "final_return"):
            row[f"p_{metric}_vs_maddpg"] = thesis_tables.welch_p(
                [getattr(r, metric) for r in runs], [getattr(r, metric) for r in against]
            )
    return row


def noise_words(kind: str, level: float) -> str:
    return "none" if kind == "none" else f"{'obs sigma' if kind == 'obs' else 'action tau'} = {level:g}"


def short_verdict(agreement: str) -> str:
    """A verdict's kind in a few words: ``agrees``, ``agrees in direction``, ``differs: returns level``, ..."""
    kind, _, detail = agreement.partition(" (")
    first = re.split(r"[:;]", detail, maxsplit=1)[0].strip(")") if detail else ""
    if kind == "agrees":
        return {"": "agrees", "direction": "agrees in direction", "levels": "agrees in levels"}.get(first, "agrees")
    return f"{kind}: {first}" if first else kind


def seeds_word(n: int) -> str:
    return f"{n} seed{'s' if n != 1 else ''}"


def finals_text(runs: list[thesis_tables.Run]) -> str:
    """``mean (seed, seed, ...)`` of the runs' final success."""
    finals = [r.final_success for r in runs]
    return f"{np.mean(finals):.2f} ({thesis_tables.seeds_text(finals)})"


def cell_name(task: str, kind: str, level: float) -> str:
    return f"{task}_{'none' if kind == 'none' else f'{kind}{level:g}'}"


def ci_text(row: dict[str, Any] | None, runs: list[thesis_tables.Run]) -> str:
    if row is None or not runs:
        return "-"
    return (
        f"{row['final_success']:.2f} [{row['final_success_ci_low']:.2f}, {row['final_success_ci_high']:.2f}] "
        f"({len(runs)} seeds: {', '.join(f'{r.final_success:.2f}' for r in runs)})"
    )


def campaign_blocks(summary: dict[tuple, dict[str, Any]]) -> tuple[dict[str, str], dict[str, str], list[str]]:
    """The campaign's cells: the README's short table, the thesis README's table, and comparison.md's lines."""
    short, long, comparison = [], [], []
    for (task, kind, level), (side, words, pvalues, brief) in THESIS.items():
        rec, mad = (summary.get((task, kind, level, a)) for a in ("rec_maddpg", "maddpg"))
        runs = {a: thesis_tables.cell_runs(RUNS, a, cell_name(task, kind, level)) for a in ("maddpg", "rec_maddpg")}
        agreement = verdict(
            side, rec, mad, THESIS_LEVELS.get((task, kind, level)), THESIS_RETURNS.get((task, kind, level))
        )
        p_s, p_r = (
            thesis_tables.fmt_p(rec.get(f"p_{m}_vs_maddpg", float("nan"))) if rec else "-"
            for m in ("final_success", "final_return")
        )
        returns = (
            f"{mad['final_return']:.1f} / {rec['final_return']:.1f}" if rec is not None and mad is not None else "-"
        )
        noise = noise_words(kind, level)
        long.append(
            [
                task,
                noise,
                words if pvalues == "-" else f"{words}; {pvalues}",
                ci_text(mad, runs["maddpg"]),
                ci_text(rec, runs["rec_maddpg"]),
                p_s,
                returns,
                p_r,
                agreement,
            ]
        )
        n = f"{len(runs['maddpg'])} and {len(runs['rec_maddpg'])} seeds"
        here = short_verdict(agreement)
        short.append(
            [
                task,
                noise,
                f"{mad['final_success']:.2f}" if mad else "-",
                f"{rec['final_success']:.2f}" if rec else "-",
                brief,
                f"{here} (success p = {p_s}, returns p = {p_r}; {n})" if rec and mad else agreement,
            ]
        )
        comparison.append(
            f"| {task} | {noise} | {words} | {pvalues} | {ci_text(mad, runs['maddpg'])} | "
            f"{ci_text(rec, runs['rec_maddpg'])} | {p_s} | {p_r} | {agreement} |"
        )
    readme = thesis_tables.markdown_table(
        ["task", "noise", "MADDPG", "Rec-MADDPG", "thesis", "here"], short, "|---|---|---:|---:|---|---|"
    )
    thesis = thesis_tables.markdown_table(
        [
            "task",
            "noise",
            "thesis (10 runs)",
            "MADDPG final success (ours)",
            "Rec-MADDPG (ours)",
            "p (success)",
            "returns MADDPG / Rec-MADDPG",
            "p (returns)",
            "verdict",
        ],
        long,
    )
    return {"results": readme}, {"cells": thesis}, comparison


def code_blocks() -> dict[str, str]:
    """The thesis code's semantics against the text's: the headline cells, the ablation of MADDPG's ~0%, the code's
    tasks alone."""
    code, text, ablation = runs_folder("code_full"), RUNS, runs_folder("ablation")
    rows, headline = [], []
    for task in ("reference", "spread"):
        cell = f"{task}_act5"
        by = {
            (algo, sem): thesis_tables.cell_runs(folder, algo, cell)
            for algo in ("maddpg", "rec_maddpg")
            for sem, folder in (("text", text), ("code", code))
        }
        side, words, pvalues, _ = THESIS[(task, "act", 5.0)]
        for algo in ("maddpg", "rec_maddpg"):
            t, c = by[(algo, "text")], by[(algo, "code")]
            p = thesis_tables.welch_p([r.final_success for r in c], [r.final_success for r in t])
            rows.append(
                [
                    task,
                    {"maddpg": "MADDPG", "rec_maddpg": "Rec-MADDPG"}[algo],
                    finals_text(t) if t else "-",
                    finals_text(c) if c else "not run",
                    thesis_tables.fmt_p(p),
                    f"{np.mean([r.final_return for r in t]):.1f} / {np.mean([r.final_return for r in c]):.1f}"
                    if t and c
                    else "-",
                ]
            )
        mad, rec = by[("maddpg", "code")], by[("rec_maddpg", "code")]
        r_rec, r_mad = summary_row(rec, mad), summary_row(mad)
        agreement = (
            verdict(side, r_rec, r_mad, return_side=THESIS_RETURNS.get((task, "act", 5.0)))
            if rec and mad
            else "not yet run"
        )
        headline.append(
            [
                task,
                f"{words}; {pvalues}",
                f"{r_mad['final_success']:.2f} ({seeds_word(len(mad))})" if mad else "-",
                f"{r_rec['final_success']:.2f} ({seeds_word(len(rec))})" if rec else "not run",
                thesis_tables.fmt_p(r_rec.get("p_final_success_vs_maddpg", float("nan"))),
                thesis_tables.fmt_p(r_rec.get("p_final_return_vs_maddpg", float("nan"))),
                agreement if len(rec) >= 3 else f"{len(rec)} of 3 Rec-MADDPG seeds finished",
            ]
        )
    semantics = thesis_tables.markdown_table(
        [
            "task (action tau = 5)",
            "algorithm",
            "thesis text's semantics: final success (seeds)",
            "thesis code's semantics (thesis_code_compat: True)",
            "p (code vs text)",
            "returns text / code",
        ],
        rows,
    )
    head = thesis_tables.markdown_table(
        [
            "task (action tau = 5)",
            "thesis (10 runs)",
            "MADDPG, code's semantics",
            "Rec-MADDPG, code's semantics",
            "p (success)",
            "p (returns)",
            "verdict (the thesis's tests)",
        ],
        headline,
    )
    # the ablation of MADDPG's ~0%, one group of the code's items at a time on the text's semantics
    ab_rows = []
    for task in ("reference", "spread"):
        base = thesis_tables.cell_runs(text, "maddpg", f"{task}_act5")
        arms = [("text (none)", base)]
        for group in ("tasks", "noise", "algorithm", "noise+algorithm"):
            arms.append((group, thesis_tables.cell_runs(ablation, "maddpg", f"{task}_act5_code-{group}")))
        arms.append(("all (True)", thesis_tables.cell_runs(code, "maddpg", f"{task}_act5")))
        if all(not runs for _, runs in arms[1:-1]):
            continue
        for label, runs in arms:
            if not runs:
                ab_rows.append([task, label, "0", "not run", "-", "-", "-", "-", "-"])
                continue
            finals = [r.final_success for r in runs]
            p = thesis_tables.welch_p(finals, [r.final_success for r in base]) if runs is not base else float("nan")
            p_r = (
                thesis_tables.welch_p([r.final_return for r in runs], [r.final_return for r in base])
                if runs is not base
                else float("nan")
            )
            ab_rows.append(
                [
                    task,
                    label,
                    str(len(runs)),
                    thesis_tables.seeds_text(finals),
                    f"{np.mean(finals):.2f}",
                    f"{np.mean([r.last10_success for r in runs]):.2f}",
                    thesis_tables.fmt_p(p),
                    f"{np.mean([r.final_return for r in runs]):.1f}",
                    thesis_tables.fmt_p(p_r),
                ]
            )
    if not ab_rows:
        ab_rows.append(["reference", "(each group)", "0", "not run yet", "-", "-", "-", "-", "-"])
    ablation_table = thesis_tables.markdown_table(
        [
            "task (action tau = 5)",
            "the thesis code's items",
            "seeds",
            "final success",
            "mean",
            "last 10",
            "p vs text",
            "return",
            "p (returns) vs text",
        ],
        ab_rows,
    )
    # the code's tasks alone (MADDPG; the algorithm as the text has it)
    alone = []
    for cell, words in (("spread_none", "spread, no noise"), ("spread_obs0.6", "spread, obs sigma 0.6")):
        c = thesis_tables.cell_runs(runs_folder("code_tasks"), "maddpg", cell)
        t = thesis_tables.cell_runs(text, "maddpg", cell)
        if not c:
            continue
        alone.append(
            [
                words,
                thesis_tables.seeds_text([r.final_success for r in c]),
                f"{np.mean([r.final_success for r in c]):.2f}",
                thesis_tables.seeds_text([r.final_success for r in t]),
                f"{np.mean([r.final_success for r in t]):.2f}",
                thesis_tables.fmt_p(thesis_tables.welch_p([r.final_success for r in c], [r.final_success for r in t])),
            ]
        )
    tasks_table = thesis_tables.markdown_table(
        ["MADDPG", "final success on the code's tasks", "mean", "on our tasks (campaign)", "mean", "p (Welch)"], alone
    )
    return {"code-headline": head, "code-semantics": semantics, "ablation": ablation_table, "code-tasks": tasks_table}


QERROR_FILE = "qerror.csv"


def qerror_block() -> dict[str, str]:
    """The Q-value errors (thesis §4.3.4, Figure 4.7) of ``campaign.py qerror``'s file, by task, semantics and
    algorithm."""
    path = os.path.join(THESIS_DIR, QERROR_FILE)
    if not os.path.exists(path):
        return {"qerror": "No Q-value errors computed yet (`python benchmarks/campaign.py qerror`)."}
    with open(path) as f:
        rows = list(csv.DictReader(f))
    cells: dict[tuple[str, str, str], list[dict[str, str]]] = {}
    for row in rows:
        cells.setdefault((row["task"], row["semantics"], row["algo"]), []).append(row)
    out = []
    for (task, sem, algo), members in sorted(cells.items()):
        mses = [float(m["mse"]) for m in members]
        successes = [float(m["final_success"]) for m in members]
        out.append(
            [
                task,
                sem,
                algo,
                str(len(members)),
                " / ".join(f"{m:.3g}" for m in mses),
                f"{np.mean(mses):.3g}",
                f"{np.mean(successes):.2f}",
            ]
        )
    return {
        "qerror": thesis_tables.markdown_table(
            [
                "task (action tau = 5)",
                "semantics",
                "algorithm",
                "runs",
                "MSE of each run",
                "mean MSE",
                "mean final success",
            ],
            out,
        )
    }


def bound_block() -> dict[str, str]:
    """What Table B.2's p = 0.261 (spread, tau = 5) allows of the thesis's Rec-MADDPG mean final success."""
    exact = thesis_tables.success_bound(0.261, 10)
    loose = thesis_tables.success_bound(0.261, 10, other_mean=0.02, other_sd=0.03)
    needed = 0.20 * np.sqrt(10) / 1.199
    return {
        "bound": "\n".join(
            [
                "| MADDPG's 10 final success rates | the largest Rec-MADDPG mean final success with p >= 0.261 |",
                "|---|---:|",
                f"| all exactly 0 | {exact:.3f} (runs at 1.00, {10 * exact - 1:.3f} and eight zeros) |",
                f"| mean 0.02, standard deviation 0.03 | {loose:.3f} |",
                "",
                "With MADDPG's runs at 0, a Rec-MADDPG mean of 0.20 at p = 0.261 (t = 1.199, 9 degrees of freedom) "
                f"needs a standard deviation of {needed:.2f} over its 10 runs; 10 values in [0, 1] with mean 0.20 have "
                f"at most {thesis_tables.max_sd(0.2, 10):.2f}.",
            ]
        )
    }


def cmd_report(args: argparse.Namespace) -> int:
    """The report from the committed runs: ``report/``, ``comparison.md``, ``progress.md`` and the generated blocks
    of the READMEs; with ``--check``, only whether the blocks and ``comparison.md`` are those of the runs now."""
    imported = import_learning_runs() if not args.check else 0
    runs_table = write_results_table() if not args.check else []
    summary = {
        (r["task"], r["noise_kind"], r["noise_level"], r["algo"]): r
        for r in zoo_report.summarize(zoo_report.load_runs(RUNS))
    }
    readme_blocks, thesis_blocks, comparison = campaign_blocks(summary)
    thesis_blocks.update(code_blocks())
    thesis_blocks.update(qerror_block())
    thesis_blocks.update(bound_block())
    header = [
        "| task | noise | thesis (10 runs) | thesis p-values | MADDPG final success (ours) | Rec-MADDPG (ours) |"
        " p (ours, success) | p (ours, returns) | verdict |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    comparison_text = "\n".join(header + comparison) + "\n"
    comparison_path = os.path.join(THESIS_DIR, "comparison.md")
    stale = []
    for path, blocks in ((README, readme_blocks), (os.path.join(THESIS_DIR, "README.md"), thesis_blocks)):
        if os.path.exists(path):
            stale += [
                f"{os.path.relpath(path, ROOT)}: {name}"
                for name in thesis_tables.write_blocks(path, blocks, args.check)
            ]
    old = open(comparison_path).read() if os.path.exists(comparison_path) else ""
    if old != comparison_text:
        stale.append(os.path.relpath(comparison_path, ROOT))
    if args.check:
        if stale:
            print(f"stale (python benchmarks/campaign.py report rewrites them): {', '.join(stale)}", file=sys.stderr)
            return 1
        print("the report's tables are those of its runs")
        return 0
    with open(comparison_path, "w") as f:
        f.write(comparison_text)
    out = os.path.join(THESIS_DIR, "report")
    os.makedirs(out, exist_ok=True)
    zoo_report.main([RUNS, "-o", out])
    write_progress()
    print(
        f"{len(runs_table)} finished runs ({imported} imported from benchmarks/results); rewritten: "
        f"{', '.join(stale) or 'nothing (all current)'}"
    )
    return 0


def semantics_label(compat: bool | str | list[str] | None) -> str:
    """A run's semantics as the Q-error table names it: ``text``, ``code`` (all of the code's items) or
    ``code: <names>`` (the ablation's selections, as the run recorded them)."""
    if compat is None or compat is False:
        return "text"
    if compat is True:
        return "code"
    names = [compat] if isinstance(compat, str) else list(compat)
    return "code: " + "+".join(names) if names else "text"


def cmd_qerror(args: argparse.Namespace) -> int:
    """Q-value errors (the zoo's ``qerror``) of every committed run that kept its final model, on reference and
    spread under action noise tau = 5 (the ablation's runs too) -> ``docs/results/thesis/qerror.csv``."""
    from sb3_marl.zoo.qerror import run_qerror

    rows = []
    for grid in ("qerror_text", "headline_code", "qerror_code", "ablation"):
        for algo, name in campaign_runs(None, grid):
            run_dir = os.path.join(runs_folder(grid), algo, name)
            run = thesis_tables.load_run(run_dir)
            if run is None or not run.finished:
                continue
            result = run_qerror(run_dir, args.episodes, args.seed)
            semantics = semantics_label((run.settings.get("hyperparams") or {}).get("thesis_code_compat"))
            rows.append(
                {
                    "task": result["task"],
                    "semantics": semantics,
                    "algo": algo,
                    "run": name,
                    "mse": result["mse"],
                    "final_success": run.final_success,
                }
            )
            print(f"{algo}/{name} ({semantics}): MSE {result['mse']:.4g}", flush=True)
    with open(os.path.join(THESIS_DIR, QERROR_FILE), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["task", "semantics", "algo", "run", "mse", "final_success"])
        writer.writeheader()
        writer.writerows(rows)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    for name in ("run", "status", "sync", "report", "qerror"):
        p = sub.add_parser(name)
        if name in ("run", "status", "sync"):
            p.add_argument("-f", "--log-folder", default=os.path.join(ROOT, "logs", "thesis_campaign"))
            p.add_argument("--grid", default="campaign", choices=list(GRIDS), help="which grid (default: campaign)")
        if name == "run":
            p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
        if name == "report":
            p.add_argument("--check", action="store_true", help="compare only; exit 1 naming what is stale")
        if name == "qerror":
            p.add_argument("--episodes", type=int, default=100)
            p.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    commands = {"run": cmd_run, "status": cmd_status, "sync": cmd_sync, "report": cmd_report, "qerror": cmd_qerror}
    return commands[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
