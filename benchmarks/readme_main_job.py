"""The README's main job, run as a new user runs it: ``--runs`` times, each at a fresh seed (the zoo draws one when
``--seed`` is not given, and ``run.yml`` records it).

::

    python benchmarks/readme_main_job.py --runs 10     # -> benchmarks/results/readme_main_job.json and a table

The command is the README's: MADDPG on speaker_listener, 100,000 env steps, ``train_freq:25``,
``learning_starts:5000``, no agent models. Each row: the seed drawn, the success rate of the first and of the last
evaluation (50 episodes), and the wall time of the zoo process (installs not included).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import yaml
from machine_info import atomic_write_json, code_commit, machine_line

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "benchmarks", "results", "readme_main_job.json")
COMMAND = [
    "--task",
    "speaker_listener",
    "--algo",
    "maddpg",
    "-n",
    "100000",
    "-params",
    "train_freq:25",
    "learning_starts:5000",
    "use_agent_models:False",
]


def one_run(log_folder: str) -> dict:
    start = time.time()
    subprocess.run([sys.executable, "-m", "sb3_marl.zoo", *COMMAND, "-f", log_folder, "-v", "0"], check=True, cwd=ROOT)
    wall = time.time() - start
    run_dir = max(
        (os.path.join(log_folder, "maddpg", d) for d in os.listdir(os.path.join(log_folder, "maddpg"))),
        key=os.path.getmtime,
    )
    with open(os.path.join(run_dir, "run.yml")) as f:
        seed = yaml.safe_load(f)["seed"]
    with np.load(os.path.join(run_dir, "evaluations.npz")) as data:
        success = data["successes"].mean(axis=1)
    return {"seed": int(seed), "first_success": float(success[0]), "final_success": float(success[-1]), "wall_s": wall}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("-o", "--output", default=RESULTS)
    args = parser.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as logs:
        for k in range(args.runs):
            rows.append(one_run(logs))
            print(f"run {k + 1}: {rows[-1]}", flush=True)
    finals = sorted(r["final_success"] for r in rows)
    result = {
        "machine": machine_line(),
        "commit": code_commit(),
        "command": "python -m sb3_marl.zoo " + " ".join(COMMAND),
        "rows": rows,
        "final_success_min": finals[0],
        "final_success_max": finals[-1],
        "final_success_median": float(np.median(finals)),
    }
    atomic_write_json(args.output, result)
    print(f"\nmachine: {result['machine']}; commit {result['commit']}")
    print(
        f"final success over {len(rows)} runs: {finals[0]:.2f}-{finals[-1]:.2f} (median {np.median(finals):.2f}); "
        f"first evaluation {min(r['first_success'] for r in rows):.2f}-{max(r['first_success'] for r in rows):.2f}; "
        f"wall {min(r['wall_s'] for r in rows):.0f}-{max(r['wall_s'] for r in rows):.0f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
