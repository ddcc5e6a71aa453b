"""Tables and figures of a sweep: ``python -m sb3_marl.zoo.report SWEEP_DIR``.

"Final" is the last evaluation of a run (the mean of its last 10 evaluations is reported too). Per (task,
algorithm, noise kind, level): mean final success rate and mean final return over seeds with pivotal bootstrap
95% confidence intervals (10,000 resamples, seeded), and Welch's t-test p-values between the algorithms, as
``report.md`` and ``report.csv`` (shaped like the thesis's Tables B.1-B.5), plus PNG figures: learning curves of
the success rate per noise level with one panel per algorithm (Figures 4.1-4.4), final success vs noise level
(Figures 4.5-4.6) and final return vs noise level (Figure B.3). Runs of a selection of the thesis code's items
(the sweep's ``thesis_code_compat`` axis) are an arm of their own beside the algorithms, e.g. ``maddpg (code:
tasks)``, with its p-values against every other arm of the cell.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
from collections import defaultdict
from typing import Any

import numpy as np

from sb3_marl.zoo.common import task_folder_name
from sb3_marl.zoo.stats import bootstrap_ci, welch_t_test
from sb3_marl.zoo.sweep import COMBINED, RESULTS_FILE

CURVE_RESAMPLES = 2000  # per evaluation step of the learning curves' bands


def load_runs(sweep_dir: str) -> list[dict[str, Any]]:
    """Every run of the sweep's results table that has evaluations, with its curves."""
    path = os.path.join(sweep_dir, RESULTS_FILE)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{sweep_dir} is not a sweep folder (no {RESULTS_FILE})")
    runs = []
    with open(path) as f:
        for row in csv.DictReader(f):
            if not row["run_dir"]:
                continue
            if not os.path.isdir(row["run_dir"]):  # a sweep folder copied elsewhere: <sweep>/<algo>/<run>
                row["run_dir"] = os.path.join(
                    sweep_dir, row["algo"], os.path.basename(os.path.normpath(row["run_dir"]))
                )
            if row.get("thesis_code_compat"):  # a selection of the thesis code's items: an arm of its own
                row["algo"] = f"{row['algo']} (code: {row['thesis_code_compat']})"
            evals = os.path.join(row["run_dir"], "evaluations.npz")
            if not os.path.exists(evals):
                continue
            with np.load(evals) as data:
                if len(data["timesteps"]) == 0:
                    continue
                success = data["successes"].mean(axis=1)
                returns = data["results"].mean(axis=1)
                teams = {}  # mixed and competitive tasks: each team's mean final return over its agents
                if "agent_results" in data.files and "agent_teams" in data.files:
                    final = data["agent_results"][-1]  # (episodes, agents)
                    names = [str(t) for t in data["agent_teams"]]
                    teams = {
                        t: float(final[:, [k for k, n in enumerate(names) if n == t]].mean())
                        for t in dict.fromkeys(names)
                    }
                runs.append(
                    {
                        **row,
                        "noise_level": float(row["noise_level"]),
                        "seed": int(row["seed"]),
                        "timesteps": data["timesteps"].copy(),
                        "success_curve": success,
                        "final_success": float(success[-1]),
                        "final_return": float(returns[-1]),
                        "last10_success": float(success[-10:].mean()),
                        "last10_return": float(returns[-10:].mean()),
                        "team_final_returns": teams,
                    }
                )
    return runs


def summarize(runs: list[dict[str, Any]], seed: int = 0) -> list[dict[str, Any]]:
    groups: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for run in runs:
        groups[(run["task"], run["noise_kind"], run["noise_level"], run["algo"])].append(run)
    rows = []
    for (task, kind, level, algo), members in sorted(groups.items()):
        row = {"task": task, "noise_kind": kind, "noise_level": level, "algo": algo, "n_seeds": len(members)}
        # runs that never updated (they ended before learning_starts): their figures are the untrained policy's
        row["untrained_seeds"] = sorted(m["seed"] for m in members if str(m.get("updates", "")).strip() == "0")
        for metric in ("final_success", "final_return", "last10_success", "last10_return"):
            mean, low, high = bootstrap_ci([m[metric] for m in members], seed=seed)
            row.update({metric: mean, f"{metric}_ci_low": low, f"{metric}_ci_high": high})
        for team in members[0].get("team_final_returns") or {}:  # each team's own return (general-sum tasks)
            values = [m["team_final_returns"][team] for m in members if team in (m.get("team_final_returns") or {})]
            mean, low, high = bootstrap_ci(values, seed=seed)
            metric = f"final_return_team_{team}"
            row.update({metric: mean, f"{metric}_ci_low": low, f"{metric}_ci_high": high})
        # Welch's t-test against every other algorithm of the same cell
        for (t2, k2, l2, other), others in groups.items():
            if (t2, k2, l2) == (task, kind, level) and other != algo:
                for metric in ("final_success", "final_return"):
                    _, p = welch_t_test([m[metric] for m in members], [m[metric] for m in others])
                    row[f"p_{metric}_vs_{other}"] = p
        rows.append(row)
    return rows


def kind_words(kind: str) -> str:
    """A cell's noise kind in words: ``obs sigma``, ``act tau``, ``obs sigma, act tau 5`` (both noises)."""
    if kind.startswith(COMBINED):
        return f"obs sigma, act tau {kind.removeprefix(COMBINED)}"
    return {"obs": "obs sigma", "act": "act tau"}.get(kind, kind)


def _p_against_baseline(row: dict[str, Any], metric: str) -> float:
    """The row's p-value against maddpg in its cell; maddpg's own row: against the one other arm, where there is
    exactly one."""
    tests = {k.removeprefix(f"p_{metric}_vs_"): v for k, v in row.items() if k.startswith(f"p_{metric}_vs_")}
    if "maddpg" in tests:
        return tests["maddpg"]
    return next(iter(tests.values())) if len(tests) == 1 else float("nan")


def _fmt(row: dict[str, Any], metric: str) -> str:
    return f"{row[metric]:.3f} [{row[metric + '_ci_low']:.3f}, {row[metric + '_ci_high']:.3f}]"


def _fmt_p(p: float) -> str:
    """A p-value, or "-" where there is none (no other algorithm in the cell, a side with one seed, or two
    constant samples)."""
    return "-" if np.isnan(p) else f"{p:.3g}"


def write_tables(rows: list[dict[str, Any]], out_dir: str) -> None:
    columns = sorted({k for row in rows for k in row}, key=lambda k: (k not in ("task", "noise_kind"), k))
    tmp = os.path.join(out_dir, "report.csv.tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, os.path.join(out_dir, "report.csv"))
    lines = [
        "# Sweep report",
        "",
        "Mean over seeds, pivotal bootstrap 95% CI (10,000 resamples); p: Welch's t-test against maddpg in the "
        "same cell (on maddpg's row: against the cell's other algorithm, where it has one; -: none, one seed on a "
        "side, or both samples constant).",
        "",
        "Noise kind obs+act<tau>: both noises at once, the level is the obs sigma and the tau is fixed in the kind. "
        "Final success and final return are those of each run's last evaluation; last-10 success is the mean success "
        "rate of each run's last 10 evaluations (steadier than one evaluation of 50 episodes), then the mean over "
        "seeds.",
        "",
    ]
    for task in sorted({r["task"] for r in rows}):
        lines += [
            f"## {task}",
            "",
            "| noise | level | algo | seeds | final success | final return | "
            "last-10 success | p (success) | p (return) |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in (r for r in rows if r["task"] == task):
            p_s, p_r = (_p_against_baseline(r, metric) for metric in ("final_success", "final_return"))
            lines.append(
                f"| {r['noise_kind']} | {r['noise_level']:g} | {r['algo']} | {r['n_seeds']} | "
                f"{_fmt(r, 'final_success')} | {_fmt(r, 'final_return')} | {_fmt(r, 'last10_success')} | "
                f"{_fmt_p(p_s)} | {_fmt_p(p_r)} |"
            )
        team_metrics = sorted(
            {
                k
                for r in rows
                if r["task"] == task
                for k in r
                if k.startswith("final_return_team_") and not k.endswith(("_ci_low", "_ci_high"))
            }
        )
        if team_metrics:
            lines += [
                "",
                f"Each team's final return on {task} (mean over its agents' own returns, then over seeds):",
                "",
                "| noise | level | algo | "
                + " | ".join(m.removeprefix("final_return_team_") for m in team_metrics)
                + " |",
                "|---|---|---|" + "---|" * len(team_metrics),
            ]
            for r in (r for r in rows if r["task"] == task):
                cells = " | ".join(_fmt(r, m) if m in r else "-" for m in team_metrics)
                lines.append(f"| {r['noise_kind']} | {r['noise_level']:g} | {r['algo']} | {cells} |")
        untrained = [r for r in rows if r["task"] == task and r["untrained_seeds"]]
        for r in untrained:
            lines.append(
                f"**Not trained**: {r['algo']} ({r['noise_kind']} {r['noise_level']:g}) seeds "
                f"{', '.join(map(str, r['untrained_seeds']))} made no update (the run ended before learning_starts): "
                "these figures are the untrained policy's."
            )
        if untrained:
            lines.append("")
        lines.append("")
    tmp = os.path.join(out_dir, "report.md.tmp")
    with open(tmp, "w") as f:
        f.write("\n".join(lines))
    os.replace(tmp, os.path.join(out_dir, "report.md"))


def aligned_curves(members: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    """The runs' success curves on one grid of env steps, for a mean over seeds.

    Runs may evaluate at different frequencies (every 1,000 or 25,000 env steps) or stop early, so the grid is the
    evaluation steps of the run with the fewest, up to where every run has evaluated, and each run contributes its
    latest evaluation at or before each step (the first evaluation where none precedes it).

    :param members: runs as :func:`load_runs` gives them (``timesteps``, ``success_curve``)
    :return: the grid of env steps, and one row of success rates per run
    """
    coarsest = min(members, key=lambda m: len(m["timesteps"]))
    end = min(m["timesteps"][-1] for m in members)
    steps = coarsest["timesteps"][coarsest["timesteps"] <= end]
    rows = []
    for m in members:
        at = np.searchsorted(m["timesteps"], steps, side="right") - 1
        rows.append(m["success_curve"][np.maximum(at, 0)])
    return steps, np.stack(rows)


def write_figures(runs: list[dict[str, Any]], rows: list[dict[str, Any]], out_dir: str) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for task in sorted({r["task"] for r in runs}):
        for kind in sorted(
            {r["noise_kind"] for r in runs if r["task"] == task and r["noise_kind"] != "none"} or {"none"}
        ):
            algos = sorted({r["algo"] for r in runs if r["task"] == task})
            cells = [r for r in runs if r["task"] == task and r["noise_kind"] in (kind, "none")]
            fig, axes = plt.subplots(1, len(algos), figsize=(6 * len(algos), 4), squeeze=False, sharey=True)
            for ax, algo in zip(axes[0], algos):
                for level in sorted({r["noise_level"] for r in cells if r["algo"] == algo}):
                    members = [r for r in cells if r["algo"] == algo and r["noise_level"] == level]
                    steps, curves = aligned_curves(members)
                    bands = np.array([bootstrap_ci(c, n_resamples=CURVE_RESAMPLES)[1:] for c in curves.T])
                    label = "no noise" if level == 0 else f"{kind_words(kind)} {level:g}"
                    ax.plot(steps, curves.mean(axis=0), label=label)
                    ax.fill_between(steps, bands[:, 0], bands[:, 1], alpha=0.2)
                ax.set_title(f"{algo} on {task}")
                ax.set_xlabel("env steps")
                ax.set_ylabel("success rate")
                ax.set_ylim(-0.05, 1.05)
                ax.legend()
            written.append(_save(fig, os.path.join(out_dir, f"curves_{task_folder_name(task)}_{kind}.png")))
            for metric, label in (("final_success", "final success rate"), ("final_return", "final return")):
                fig, ax = plt.subplots(figsize=(6, 4))
                for algo in algos:
                    sel = sorted(
                        (
                            r
                            for r in rows
                            if r["task"] == task and r["algo"] == algo and r["noise_kind"] in (kind, "none")
                        ),
                        key=lambda r: r["noise_level"],
                    )
                    levels = [r["noise_level"] for r in sel]
                    means = np.array([r[metric] for r in sel])
                    err = np.array(
                        [
                            [m - r[f"{metric}_ci_low"] for m, r in zip(means, sel)],
                            [r[f"{metric}_ci_high"] - m for m, r in zip(means, sel)],
                        ]
                    )
                    ax.errorbar(levels, means, yerr=np.maximum(err, 0), marker="o", capsize=3, label=algo)
                ax.set_xlabel(f"noise level ({kind_words(kind)})")
                ax.set_ylabel(label)
                ax.set_title(task)
                ax.legend()
                written.append(_save(fig, os.path.join(out_dir, f"{metric}_{task_folder_name(task)}_{kind}.png")))
    return written


def _save(fig: Any, path: str) -> str:
    tmp = path[: -len(".png")] + ".tmp.png"
    fig.tight_layout()
    fig.savefig(tmp, dpi=100)
    os.replace(tmp, path)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m sb3_marl.zoo.report", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("sweep_dir")
    parser.add_argument("-o", "--out", default=None, help="output folder (default: SWEEP_DIR/report)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the bootstrap")
    args = parser.parse_args(argv)
    try:
        runs = load_runs(args.sweep_dir)
    except FileNotFoundError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if not runs:
        print(f"error: no run of {args.sweep_dir} has evaluations yet", file=sys.stderr)
        return 2
    out_dir = args.out or os.path.join(args.sweep_dir, "report")
    os.makedirs(out_dir, exist_ok=True)
    rows = summarize(runs, seed=args.seed)
    write_tables(rows, out_dir)
    figures = write_figures(runs, rows, out_dir)
    print(
        f"{len(runs)} runs, {len(rows)} cells: {os.path.join(out_dir, 'report.md')}, report.csv, {len(figures)} figures"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
