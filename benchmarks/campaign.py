"""The thesis campaign (issue 21): its decisive cells at the thesis settings, run, resumed and reported.

::

    python benchmarks/campaign.py run -f LOG_FOLDER                  # start or resume (hours; run it with nohup)
    python benchmarks/campaign.py status -f LOG_FOLDER               # each run: finished / running, env steps
    python benchmarks/campaign.py sync -f LOG_FOLDER                 # finished runs -> docs/results/thesis/runs
    python benchmarks/campaign.py report                             # docs/results/thesis/: report + comparison

``run`` is one ``sb3_marl.zoo.sweep`` over ``docs/results/thesis/campaign.yml`` (1 torch thread per run, as many
runs as cores). Runs checkpoint every 100,000 env steps; rerunning the command resumes them. The log folder may
live anywhere (it holds checkpoints and replay buffers, GBs); ``sync`` copies what the report needs of each
finished run (``evaluations.npz`` compressed, ``run.yml``, the configs) into the repository, and ``run`` first
copies those back, so that on a new machine the sweep skips the finished runs instead of repeating them.
``report`` also reads the earlier 1.5M-step runs of ``benchmarks/learning.py`` whose settings are the campaign's
(reference under action noise tau = 5, issue 4), and writes the table beside the thesis's own figures.
"""

from __future__ import annotations

import argparse
import csv
import glob
import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# this checkout's library before an installed one: a campaign runs the code of the checkout it is started from
sys.path.insert(0, ROOT)

from machine_info import code_commit, machine_line  # noqa: E402

from sb3_marl.zoo import report as zoo_report  # noqa: E402
from sb3_marl.zoo.sweep import COLUMNS, RESULTS_FILE, run_status  # noqa: E402

THESIS_DIR = os.path.join(ROOT, "docs", "results", "thesis")
GRID = os.path.join(THESIS_DIR, "campaign.yml")
RUNS = os.path.join(THESIS_DIR, "runs")
STARTS_FILE = "campaign_starts.txt"
KEPT_FILES = ("run.yml", "command.txt", "*/config.yml", "*/args.yml")
#: earlier benchmarks/learning.py runs with the campaign's settings: (file pattern, task, noise kind, level)
LEARNING_RUNS = [("learning_{algo}_reference_act5_s{seed}.json", "reference", "act", 5.0)]

#: the thesis's findings per cell (Section 4, Figures 4.1-4.6, Tables B.1-B.5): which algorithm has the higher
#: final success ("rec_maddpg", "maddpg", "none" for no difference, or "any" where the thesis compares none), its
#: words, and its p-values (10 runs)
THESIS = {
    ("speaker_listener", "obs", 0.6): (
        "rec_maddpg",
        "Rec-MADDPG significantly better at sigma 0.5-0.6 (Figure 4.6)",
        "success p = 0.016 (Table B.5), 0.116 (Table B.1); return p = 0.027 (Table B.3)",
    ),
    ("speaker_listener", "obs", 1.0): (
        "maddpg",
        "MADDPG significantly better for sigma >= 0.8 (Figures 4.1, 4.6)",
        "success p = 0.000 (Tables B.1, B.5); return p = 0.014 (Table B.3)",
    ),
    ("spread", "none", 0.0): (
        "any",
        "neither reaches 100% consistently (Section 4.3.2); no comparison given",
        "-",
    ),
    ("spread", "obs", 0.6): (
        "maddpg",
        "MADDPG up to ~40%, Rec-MADDPG < 10% (Figure 4.3)",
        "success p = 0.034 (Table B.1); return p = 0.052 (Table B.3)",
    ),
    ("spread", "act", 5.0): (
        "rec_maddpg",
        "Rec-MADDPG ~20% final (up to ~60%), MADDPG ~0% (Figure 4.4, Section 5); significantly better returns",
        "success p = 0.261 (Table B.2); return p = 0.008 (Table B.4)",
    ),
    ("speaker_listener", "act", 11.0): (
        "none",
        "both 100% at every tau (Figures 4.5, B.1)",
        "success p = 0.354 (Table B.2); return p = 0.475 (Table B.4)",
    ),
    ("reference", "obs", 0.6): (
        "none",
        "both near 0% success; Rec-MADDPG significantly better returns (Figure B.3)",
        "success p = 0.871 (Table B.1); return p = 0.000 (Table B.3)",
    ),
    ("reference", "act", 5.0): (
        "rec_maddpg",
        "Rec-MADDPG ~70%, MADDPG 0% (Figures 4.2, B.2)",
        "success p = 0.007 (Table B.2); return p = 0.000 (Table B.4)",
    ),
}

#: the thesis's levels of final success where it states them for both algorithms alike: each algorithm's mean
#: final success must lie in the range for the cell to agree (the direction alone decides the other cells)
THESIS_LEVELS = {
    ("spread", "none", 0.0): (0.0, 0.95),  # "never consistently reached a success rate of 100%" (§4.3.2)
    ("speaker_listener", "act", 11.0): (0.9, 1.0),  # "both ... solve the speaker-listener task perfectly" (§4.3.3)
    ("reference", "obs", 0.6): (0.0, 0.1),  # "success rates not much higher than 0%" (§4.3.3)
}


def cell_key(name: str) -> tuple[str, str, float]:
    """``spread_obs0.6_s1`` -> ``("spread", "obs", 0.6)``."""
    task_noise = name.rsplit("_s", 1)[0]
    task, noise = task_noise.rsplit("_", 1)
    if noise == "none":
        return task, "none", 0.0
    return task, noise[:3], float(noise[3:])


def restore(log_folder: str) -> int:
    """Copy the committed finished runs into ``log_folder`` where it lacks them (the sweep then skips them)."""
    restored = 0
    for src in glob.glob(os.path.join(RUNS, "*", "*_s*")):
        dst = os.path.join(log_folder, os.path.relpath(src, RUNS))
        if run_status(dst) == "new":
            shutil.copytree(src, dst, dirs_exist_ok=True)
            restored += 1
    return restored


def cmd_run(args: argparse.Namespace) -> int:
    os.makedirs(args.log_folder, exist_ok=True)
    with open(os.path.join(args.log_folder, STARTS_FILE), "a") as f:  # which code ran (a start: time, commit)
        f.write(f"{time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())} {code_commit()}\n")
    print(f"restored {restore(args.log_folder)} finished runs from {RUNS}", flush=True)
    command = [sys.executable, "-m", "sb3_marl.zoo.sweep", "--grid", GRID, "-f", args.log_folder]
    command += ["--workers", str(args.workers)]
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


def campaign_runs(log_folder: str) -> list[tuple[str, str]]:
    """``(algo, name)`` of every run of the campaign, in the order the sweep runs them."""
    from sb3_marl.zoo import sweep

    parser = sweep.build_parser()
    spec = sweep.grid_from_file(GRID, parser)
    defaults = {k: parser.get_default(k) for k in sweep.GRID_KEYS}
    out = []
    for group in spec["groups"]:
        for cell in sweep.cells_of(argparse.Namespace(**{**defaults, **group}), parser):
            if (cell.algo, cell.name) not in out:
                out.append((cell.algo, cell.name))
    return out


def statuses(log_folder: str) -> list[tuple[str, str, str, int, float]]:
    """``(algo, name, status, env steps, last success)`` of every campaign run, from the log folder or, for runs
    it lacks, from the committed ones."""
    rows = []
    for algo, name in campaign_runs(log_folder):
        status, steps, success = progress(os.path.join(log_folder, algo, name))
        if status == "new" and os.path.isdir(os.path.join(RUNS, algo, name)):
            status, steps, success = progress(os.path.join(RUNS, algo, name))
            status += " (committed)"
        rows.append((algo, name, "unfinished" if status == "interrupted" else status, steps, success))
    return rows


def cmd_status(args: argparse.Namespace) -> int:
    rows = statuses(args.log_folder)
    for algo, name, status, steps, success in rows:
        print(f"{algo:>10} {name:<28} {status:<24} {steps:>9,} env steps  success {success:.2f}")
    print(f"{sum(r[2].startswith('finished') for r in rows)} of {len(rows)} runs finished")
    return 0


def write_progress(log_folder: str) -> str:
    """``docs/results/thesis/progress.md``: every campaign run's status and env steps now."""
    rows = statuses(log_folder)
    starts = os.path.join(log_folder, STARTS_FILE)
    commits = sorted({line.split()[1] for line in open(starts)}) if os.path.exists(starts) else ["unknown"]
    lines = [
        f"# Campaign progress ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())})",
        "",
        f"{sum(r[2].startswith('finished') for r in rows)} of {len(rows)} runs finished (1.5M env steps each). "
        f"Machine: {machine_line()}; code of the runs: {', '.join(f'`{c}`' for c in commits)}. "
        "Unfinished runs resume from their last "
        "checkpoint (every 100,000 env steps) with `python benchmarks/campaign.py run -f LOG_FOLDER`.",
        "",
        "| algo | run | status | env steps (last evaluation) | success there |",
        "|---|---|---|---:|---:|",
    ]
    for algo, name, status, steps, success in rows:
        lines.append(f"| {algo} | {name} | {status} | {steps:,} | {'-' if np.isnan(success) else f'{success:.2f}'} |")
    path = os.path.join(THESIS_DIR, "progress.md")
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")
    return path


def cmd_sync(args: argparse.Namespace) -> int:
    """Finished runs of the log folder -> ``docs/results/thesis/runs`` (what the report reads)."""
    copied = 0
    for algo, name in campaign_runs(args.log_folder):
        src = os.path.join(args.log_folder, algo, name)
        dst = os.path.join(RUNS, algo, name)
        if run_status(src) != "finished" or os.path.exists(os.path.join(dst, "evaluations.npz")):
            continue
        os.makedirs(dst, exist_ok=True)
        for pattern in KEPT_FILES:
            for path in glob.glob(os.path.join(src, pattern)):
                target = os.path.join(dst, os.path.relpath(path, src))
                os.makedirs(os.path.dirname(target), exist_ok=True)
                shutil.copy2(path, target)
        with np.load(os.path.join(src, "evaluations.npz")) as data:
            np.savez_compressed(os.path.join(dst, "evaluations.npz"), **{k: data[k] for k in data.files})
        copied += 1
    print(f"copied {copied} finished runs to {RUNS}; {write_progress(args.log_folder)}")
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


def verdict(
    thesis_side: str,
    row_rec: dict | None,
    row_maddpg: dict | None,
    levels: tuple[float, float] | None = None,
) -> str:
    """Ours against the thesis: agrees / differs / not yet run (3 seeds a side needed). The direction (which
    algorithm ends higher) must be the thesis's, unless it compares none (``"any"``), and with ``levels`` both
    algorithms' mean final success must lie in that range. Means within 0.1 of each other and not significantly
    apart are level: neither direction."""
    if row_rec is None or row_maddpg is None or min(row_rec["n_seeds"], row_maddpg["n_seeds"]) < 3:
        return "not yet run"
    diff = row_rec["final_success"] - row_maddpg["final_success"]
    p = row_rec.get("p_final_success_vs_maddpg", float("nan"))
    significant = not np.isnan(p) and p < 0.05
    ours = "none" if (abs(diff) < 0.1 and not significant) else ("rec_maddpg" if diff > 0 else "maddpg")
    outside = [
        name
        for name, row in (("MADDPG", row_maddpg), ("Rec-MADDPG", row_rec))
        if levels is not None and not levels[0] <= row["final_success"] <= levels[1]
    ]
    if outside:
        return f"differs ({' and '.join(outside)} outside the thesis's {levels[0]:g}-{levels[1]:g})"
    if thesis_side == "any":
        higher = {"none": "neither higher", "rec_maddpg": "Rec-MADDPG higher", "maddpg": "MADDPG higher"}[ours]
        return f"agrees (levels; the thesis compares the two only under noise; here {higher})"
    seeds = f"{row_maddpg['n_seeds']} and {row_rec['n_seeds']} seeds"
    if ours == thesis_side:
        if significant or ours == "none":
            return "agrees"
        return f"agrees (direction; not significant: p = {p:.3g} with {seeds})"
    if ours == "none":
        return f"differs (level: p = {p:.3g} with {seeds})"
    return f"differs (opposite; {'significant' if significant else 'not significant'}: p = {p:.3g} with {seeds})"


def cmd_report(args: argparse.Namespace) -> int:
    imported = import_learning_runs()
    runs_table = write_results_table()
    out = os.path.join(THESIS_DIR, "report")
    os.makedirs(out, exist_ok=True)
    zoo_report.main([RUNS, "-o", out])
    summary = {
        (r["task"], r["noise_kind"], r["noise_level"], r["algo"]): r
        for r in zoo_report.summarize(zoo_report.load_runs(RUNS))
    }
    lines = [
        "| task | noise | thesis (10 runs) | thesis p-values | MADDPG final success (ours) | Rec-MADDPG (ours) |"
        " p (ours, success) | verdict |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for (task, kind, level), (side, words, pvalues) in THESIS.items():
        rec, mad = (summary.get((task, kind, level, a)) for a in ("rec_maddpg", "maddpg"))

        def fmt(row):
            if row is None:
                return "-"
            return (
                f"{row['final_success']:.2f} [{row['final_success_ci_low']:.2f}, {row['final_success_ci_high']:.2f}] "
                f"({row['n_seeds']} seed{'s' if row['n_seeds'] != 1 else ''})"
            )

        p = (
            "-"
            if rec is None or np.isnan(rec.get("p_final_success_vs_maddpg", float("nan")))
            else (f"{rec['p_final_success_vs_maddpg']:.3g}")
        )
        noise = "none" if kind == "none" else f"{'sigma' if kind == 'obs' else 'tau'} = {level:g}"
        agreement = verdict(side, rec, mad, THESIS_LEVELS.get((task, kind, level)))
        lines.append(f"| {task} | {noise} | {words} | {pvalues} | {fmt(mad)} | {fmt(rec)} | {p} | {agreement} |")
    with open(os.path.join(THESIS_DIR, "comparison.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print(
        f"{len(runs_table)} finished runs ({imported} imported from benchmarks/results); "
        f"{os.path.join(THESIS_DIR, 'comparison.md')}"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    for name in ("run", "status", "sync", "report"):
        p = sub.add_parser(name)
        if name != "report":
            p.add_argument("-f", "--log-folder", default=os.path.join(ROOT, "logs", "thesis_campaign"))
        if name == "run":
            p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = parser.parse_args(argv)
    return {"run": cmd_run, "status": cmd_status, "sync": cmd_sync, "report": cmd_report}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
