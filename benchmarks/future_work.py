"""First results of the thesis's future-work options (issue 56): short zoo runs of each option, 2 seeds, against
the untrained policy of the same run.

::

    python benchmarks/future_work.py -f LOG_FOLDER   # the sweeps (resumable), then benchmarks/results/future_work.json

Each option is one sweep (``python -m sb3_marl.zoo.sweep``) at the thesis's hyperparameters, 300,000 env steps,
evaluations of 50 episodes every 10,000 env steps. The first evaluation (at 10,000 env steps, before the first update
at ``learning_starts``) is the untrained policy's: what a random policy of that network scores. A row gives, per run,
that first evaluation and the last one (success rate; in the mixed tasks each team's mean return).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

import numpy as np
from machine_info import atomic_write_json, code_commit, machine_line

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "benchmarks", "results", "future_work.json")
COMMON = ["-n", "300000", "--eval-freq", "10000", "--eval-episodes", "50", "--workers", "1", "--threads", "1"]
#: option -> (what, sweep flags)
OPTIONS: dict[str, tuple[str, list[str]]] = {
    "combined_noise": (
        "both noises at once (obs sigma 0.4 + action tau 5), MADDPG, speaker_listener",
        ["--tasks", "speaker_listener", "--algos", "maddpg", "--combine-noise", "--other-obs-sigma", "0.4"]
        + ["--other-act-tau", "5", "--skip-no-noise"],
    ),
    "no_observed_actions": (
        "no observed actions (critic_inputs: observations, no agent models), MADDPG, speaker_listener",
        ["--tasks", "speaker_listener", "--algos", "maddpg", "-params", "critic_inputs:observations"]
        + ["use_agent_models:False"],
    ),
    "recurrent_agent_models": (
        "recurrent agent models, Rec-MADDPG, speaker_listener under action noise tau 5",
        ["--tasks", "speaker_listener", "--algos", "rec_maddpg", "--other-act-tau", "5", "--skip-no-noise"]
        + ["-params", "policy_kwargs:dict(net_arch=[64, 64], lstm_hidden_size=64, recurrent_agent_models=True)"],
    ),
    "mixed_tasks": (
        "mixed and competitive tasks, MADDPG (agent models), simple_adversary and simple_tag",
        ["--tasks", "simple_adversary_v3,simple_tag_v4", "--algos", "maddpg"],
    ),
}


def run_rows(folder: str) -> list[dict]:
    """Every finished run of a sweep folder: its first and last evaluation."""
    rows = []
    for algo in sorted(os.listdir(folder)):
        algo_dir = os.path.join(folder, algo)
        if not os.path.isdir(algo_dir) or algo == "tensorboard":
            continue
        for name in sorted(os.listdir(algo_dir)):
            path = os.path.join(algo_dir, name, "evaluations.npz")
            if not os.path.exists(path):
                continue
            with np.load(path) as data:
                steps, success = data["timesteps"], data["successes"].mean(axis=1)
                row = {"algo": algo, "run": name, "first_step": int(steps[0]), "last_step": int(steps[-1])}
                row.update(first_success=float(success[0]), final_success=float(success[-1]))
                if "agent_results" in data.files:
                    teams = [str(t) for t in data["agent_teams"]]
                    for team in dict.fromkeys(teams):
                        members = [k for k, t in enumerate(teams) if t == team]
                        row[f"first_return_{team}"] = float(data["agent_results"][0][:, members].mean())
                        row[f"final_return_{team}"] = float(data["agent_results"][-1][:, members].mean())
            rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-f", "--log-folder", required=True)
    parser.add_argument("--seeds", default="0,1")
    parser.add_argument("--options", default=",".join(OPTIONS))
    args = parser.parse_args(argv)
    result = {"machine": machine_line(), "commit": code_commit(), "options": {}}
    for option in args.options.split(","):
        what, flags = OPTIONS[option]
        folder = os.path.join(args.log_folder, option)
        command = [sys.executable, "-m", "sb3_marl.zoo.sweep", *flags, "--seeds", args.seeds, "-f", folder, *COMMON]
        subprocess.run(command, check=True, cwd=ROOT)
        result["options"][option] = {"what": what, "command": " ".join(command[1:]), "rows": run_rows(folder)}
        atomic_write_json(RESULTS, result)
        print(f"{option}: {result['options'][option]['rows']}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
