"""The design card's line against the zoo's command (issue 24).

    python benchmarks/card_line.py collect [--task spread] [--steps 40000]
    python benchmarks/card_line.py train [--algo rec_maddpg] [--task spread] [--steps 30000] [--repeats 2]

1. ``collect``: env steps/s of the collect loop alone (``learning_starts`` beyond the run, so no update) for
   ``MADDPG("MlpPolicy", task, n_envs=k)`` at 1, 8 and 32 copies; the default (no ``n_envs``) is 32.
2. ``train``: wall time of the card's line, ``RecMADDPG("MlpLstm", task, seed=0).learn(N)`` (for ``--algo maddpg``:
   ``MADDPG("MlpPolicy", task, use_agent_models=True, seed=0)``, the zoo's settings), each in a new process with
   the zoo's torch threads, against the zoo's command for the same task, settings and steps
   (``python -m sb3_marl.zoo --task T --algo A -n N --eval-freq 0 --save-freq 0 --seed 0 -v 0``); the two
   alternated ``--repeats`` times. Ratio = zoo time / card time (>= 0.9: the card is as fast).

Results: ``benchmarks/results/card_line.json`` (or ``--results``), each section with its machine and commit.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from typing import Any

import numpy as np
from machine_info import machine, save_section

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
RESULT_FILE = os.path.join(HERE, "results", "card_line.json")

CARD = {
    "rec_maddpg": "from sb3_marl import RecMADDPG\nRecMADDPG('MlpLstm', {task!r}, seed=0).learn({steps})",
    "maddpg": (
        "from sb3_marl import MADDPG\nMADDPG('MlpPolicy', {task!r}, use_agent_models=True, seed=0).learn({steps})"
    ),
}


def bench_collect(args: argparse.Namespace) -> dict[str, Any]:
    import torch as th

    from sb3_marl import MADDPG

    th.set_num_threads(args.threads)
    rows = []
    print("| copies | env steps/s (collect only) |\n|---:|---:|")
    for n_envs in (1, 8, 32):
        model = MADDPG("MlpPolicy", args.task, n_envs=n_envs, learning_starts=10**9, seed=0, device="cpu")
        model.learn(2_000)  # warm-up
        rates = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            model.learn(args.steps, reset_num_timesteps=False)
            rates.append(args.steps / (time.perf_counter() - start))
        rows.append({"n_envs": n_envs, "steps_per_s": rates})
        print(f"| {n_envs} | {np.median(rates):,.0f} |", flush=True)
    return {"task": args.task, "steps": args.steps, "threads": args.threads, "rows": rows}


def timed(cmd: list[str], cwd: str) -> float:
    start = time.perf_counter()
    subprocess.run(cmd, cwd=cwd, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def bench_train(args: argparse.Namespace) -> dict[str, Any]:
    card_code = f"import torch as th\nth.set_num_threads({args.threads})\n" + CARD[args.algo].format(
        task=args.task, steps=args.steps
    )
    if args.card_n_envs is not None:  # e.g. 1: the card's line before a task name got the zoo's copies
        card_code = card_code.replace("seed=0)", f"seed=0, n_envs={args.card_n_envs})")
    zoo = [sys.executable, "-m", "sb3_marl.zoo", "--task", args.task, "--algo", args.algo, "-n", str(args.steps)]
    zoo += ["--eval-freq", "0", "--save-freq", "0", "--seed", "0", "-v", "0", "--threads", str(args.threads)]
    card_s, zoo_s = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeats):
            card_s.append(timed([sys.executable, "-c", card_code], tmp))
            zoo_s.append(timed([*zoo, "-f", os.path.join(tmp, "logs")], tmp))
            print(f"card {card_s[-1]:.1f} s, zoo {zoo_s[-1]:.1f} s", flush=True)
    ratio = float(np.median(zoo_s) / np.median(card_s))
    print(f"zoo / card = {ratio:.2f} (medians of {args.repeats})")
    return {
        "algo": args.algo,
        "task": args.task,
        "steps": args.steps,
        "threads": args.threads,
        "card": card_code,
        "zoo": " ".join(zoo[1:]),
        "card_s": card_s,
        "zoo_s": zoo_s,
        "zoo_over_card": ratio,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("what", choices=["collect", "train"])
    parser.add_argument("--algo", default="rec_maddpg", choices=sorted(CARD))
    parser.add_argument("--task", default="spread")
    parser.add_argument("--steps", type=int, default=None, help="env steps (collect: 40,000; train: 30,000)")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1), help="torch threads (zoo's)")
    parser.add_argument("--card-n-envs", type=int, default=None, help="train: n_envs of the card's line (default)")
    parser.add_argument("--results", default=RESULT_FILE)
    args = parser.parse_args(argv)
    args.steps = args.steps or (40_000 if args.what == "collect" else 30_000)
    print(f"machine: {machine()}")
    result = bench_collect(args) if args.what == "collect" else bench_train(args)
    name = f"train_{args.algo}" + (f"_card_n_envs{args.card_n_envs}" if args.card_n_envs else "")
    save_section(name if args.what == "train" else "collect", result, args.results, per_section=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
