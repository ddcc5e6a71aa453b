"""Does learning depend on n_envs? Success curves of the learning benchmark at several n_envs, side by side.

    for n in 1 16 32; do
        python benchmarks/learning.py --algo maddpg --task speaker_listener --seeds 0,1,2 --timesteps 600000 \\
            --n-envs $n --tag _nenvs$n
    done
    python benchmarks/n_envs_curves.py --algo maddpg --task speaker_listener --n-envs 1,16,32

Reads ``benchmarks/results/learning_<algo>_<task>_nenvs<n>_s<seed>.json``, prints per n_envs the success rate
at every 100,000 env steps (mean over seeds, and each seed), and a Welch t-test of the final success between
each n_envs and the first; writes ``benchmarks/results/n_envs_curves_<algo>_<task>.json``.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys

import numpy as np
from scipy import stats

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def load(algo: str, task: str, n_envs: int) -> list[dict]:
    runs = []
    for path in sorted(glob.glob(os.path.join(RESULTS, f"learning_{algo}_{task}_nenvs{n_envs}_s*.json"))):
        with open(path) as f:
            run = json.load(f)
        if run.get("evaluations"):
            runs.append(run)
    return runs


def success_at(run: dict, step: int) -> float:
    """Success rate of the last evaluation at or before ``step`` (evaluations land near multiples of n_envs)."""
    before = [e for e in run["evaluations"] if e["timesteps"] <= step + 64]
    return before[-1]["success_rate"] if before else float("nan")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", default="maddpg")
    parser.add_argument("--task", default="speaker_listener")
    parser.add_argument("--n-envs", default="1,16,32")
    parser.add_argument("--every", type=int, default=100_000)
    args = parser.parse_args(argv)
    settings = [int(n) for n in args.n_envs.split(",")]
    runs = {n: load(args.algo, args.task, n) for n in settings}
    missing = [n for n, r in runs.items() if not r]
    if missing:
        print(
            f"no results for n_envs {missing}: run benchmarks/learning.py with --tag _nenvs<n> first", file=sys.stderr
        )
        return 1
    last = min(max(e["timesteps"] for e in r["evaluations"]) for rs in runs.values() for r in rs)
    steps = list(range(args.every, last + 1, args.every))
    header = (
        "| n_envs | seeds | " + " | ".join(f"{s // 1000}k" for s in steps) + " | first >= 0.9 (per seed) | wall (s) |"
    )
    print(header)
    print("|---|---|" + "---:|" * len(steps) + "---|---:|")
    summary = {"algo": args.algo, "task": args.task, "steps": steps, "rows": []}
    finals = {}
    for n in settings:
        table = np.array([[success_at(r, s) for s in steps] for r in runs[n]])
        firsts = [next((e["timesteps"] for e in r["evaluations"] if e["success_rate"] >= 0.9), None) for r in runs[n]]
        walls = [r["wall_time"] for r in runs[n]]
        finals[n] = table[:, -1]
        cells = " | ".join(f"{m:.2f} ({'/'.join(f'{v:.2f}' for v in col)})" for m, col in zip(table.mean(0), table.T))
        first_text = " / ".join(f"{f // 1000}k" if f else "-" for f in firsts)
        print(f"| {n} | {len(runs[n])} | {cells} | {first_text} | {np.mean(walls):.0f} |")
        summary["rows"].append({"n_envs": n, "success": table.tolist(), "first_0.9": firsts, "wall_time": walls})
    base = settings[0]
    for n in settings[1:]:
        t = stats.ttest_ind(finals[n], finals[base], equal_var=False)
        print(f"final success, n_envs {n} vs {base}: Welch t = {t.statistic:.2f}, p = {t.pvalue:.3f}")
        summary.setdefault("welch", {})[f"{n}_vs_{base}"] = {"t": float(t.statistic), "p": float(t.pvalue)}
    out = os.path.join(RESULTS, f"n_envs_curves_{args.algo}_{args.task}.json")
    with open(out + ".tmp", "w") as f:
        json.dump(summary, f, indent=1)
    os.replace(out + ".tmp", out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
