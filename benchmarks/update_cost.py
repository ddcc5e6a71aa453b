"""Cost of one update round of all agents (ms), per algorithm and task, with the thesis settings.

    python benchmarks/update_cost.py [--repeats 10] [--threads 1]

Fills the replay with ``learning_starts`` env steps of the untrained policy, then times ``train(1)`` (agent
models, critic and actor steps, target updates) and its parts. Writes benchmarks/results/update_cost.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import torch as th

from sb3_marl import MADDPG, RecMADDPG

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def timed(fn, repeats: int) -> float:
    fn()
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats * 1000


def measure(cls, policy: str, task: str, repeats: int) -> dict:
    model = cls(policy, task, seed=0, use_agent_models=True, device="cpu")
    model.learn(model.learning_starts)
    batch = model._sample_batch(model.batch_size)
    row = {
        "algo": cls.__name__,
        "task": task,
        "batch": model.batch_size,
        "agent_models_ms": timed(model._train_agent_models, repeats),
        "critic_step_ms": timed(lambda: model._critic_step(batch), repeats),
        "actor_step_ms": timed(lambda: model._actor_step(batch), repeats),
        "update_ms": timed(lambda: model.train(1, model.batch_size), repeats),
    }
    # one update round every 100 env steps: 15,000 rounds in a 1.5M-step run
    row["updates_minutes_per_1.5M"] = row["update_ms"] * 15_000 / 60_000
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--tasks", default="speaker_listener,reference,spread")
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    rows = []
    print(f"machine: {platform.platform()}, {os.cpu_count()} cores, torch {th.__version__}, {args.threads} thread(s)")
    print(
        "| algo | task | batch | agent models (ms) | critic step (ms) | actor step (ms) | update round (ms) | "
        "updates per 1.5M run (min) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for cls, policy in ((MADDPG, "MlpPolicy"), (RecMADDPG, "MlpLstm")):
        for task in args.tasks.split(","):
            r = measure(cls, policy, task, args.repeats)
            rows.append(r)
            print(
                f"| {r['algo']} | {task} | {r['batch']} | {r['agent_models_ms']:.1f} | {r['critic_step_ms']:.1f} | "
                f"{r['actor_step_ms']:.1f} | {r['update_ms']:.1f} | {r['updates_minutes_per_1.5M']:.1f} |",
                flush=True,
            )
    os.makedirs(RESULTS, exist_ok=True)
    tmp = os.path.join(RESULTS, "update_cost.json.tmp")
    with open(tmp, "w") as f:
        json.dump({"threads": args.threads, "rows": rows}, f, indent=1)
    os.replace(tmp, os.path.join(RESULTS, "update_cost.json"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
