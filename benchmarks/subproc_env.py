"""Env steps per second of a slow own env in one process (``--vec-env dummy``) and in subprocesses (``subproc``).

::

    python benchmarks/subproc_env.py                    # -> benchmarks/results/subproc_env.json, a table on stdout

The env is ``examples/own_task.py``'s ``pointer`` whose every step sleeps 1 ms (a stand-in for a slow simulator).
Each figure is a whole zoo run (``python -m sb3_marl.zoo``, MADDPG, no evaluation, no checkpoint), timed from its
first to its last env step by its own monitor (``monitor.csv``'s ``t``), so that the start-up (imports, spawning
the subprocesses) is not counted: collection only (``learning_starts`` after the run's end, so no update) and
collection with the updates of the thesis's rate (one round every 100 env steps, batch 1,024).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile
import time

from machine_info import atomic_write_json, code_commit, machine_line

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "benchmarks", "results", "subproc_env.json")
STEP_SLEEP = 0.001


class SleepyPointer:
    """``pointer`` whose every step first sleeps ``sleep`` seconds."""

    def __new__(cls, sleep: float = STEP_SLEEP, **kwargs):
        import own_task

        env = own_task.make_env(**kwargs)
        step = env.step

        def slow_step(actions):
            time.sleep(sleep)
            return step(actions)

        env.step = slow_step
        return env


def make_env(**kwargs):
    """The benchmark's task (an entry point: ``subproc_env:make_env``)."""
    return SleepyPointer(**kwargs)


def monitor_span(run_dir: str) -> tuple[int, float]:
    """Env steps between the first and the last finished episode of ``monitor.csv``, and the seconds between."""
    with open(os.path.join(run_dir, "monitor.csv")) as f:
        rows = list(csv.DictReader(line for line in f if not line.startswith("#")))
    steps = sum(int(r["l"]) for r in rows[1:])
    return steps, float(rows[-1]["t"]) - float(rows[0]["t"])


def one_run(vec_env: str, n_envs: int, steps: int, updates: bool, log_folder: str) -> dict:
    name = f"{vec_env}_{n_envs}_{'updates' if updates else 'collect'}"
    params = ["learning_starts:1000", "batch_size:1024"] if updates else [f"learning_starts:{10 * steps}"]
    command = [sys.executable, "-m", "sb3_marl.zoo", "--task", "subproc_env:make_env", "--algo", "maddpg"]
    command += ["-n", str(steps), "--n-envs", str(n_envs), "--vec-env", vec_env, "--eval-freq", "0"]
    command += ["--save-freq", "0", "--seed", "0", "--threads", "1", "-v", "0", "-f", log_folder, "--run-name", name]
    command += ["-params", "use_agent_models:False", *params]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([os.path.join(ROOT, "examples"), os.path.dirname(__file__)])}
    start = time.time()
    subprocess.run(command, check=True, env=env, cwd=ROOT)
    wall = time.time() - start
    counted, seconds = monitor_span(os.path.join(log_folder, "maddpg", name))
    return {
        "vec_env": vec_env,
        "n_envs": n_envs,
        "updates": updates,
        "env_steps": steps,
        "env_steps_per_s": counted / seconds,
        "wall_s": wall,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--n-envs", default="8,32")
    parser.add_argument("-o", "--output", default=RESULTS)
    args = parser.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as logs:
        for n_envs in (int(n) for n in args.n_envs.split(",")):
            for updates in (False, True):
                for vec_env in ("dummy", "subproc"):
                    rows.append(one_run(vec_env, n_envs, args.steps, updates, logs))
                    print(json.dumps(rows[-1]), flush=True)
    result = {"machine": machine_line(), "commit": code_commit(), "step_sleep_s": STEP_SLEEP, "rows": rows}
    atomic_write_json(args.output, result)
    print(f"\nmachine: {result['machine']}; commit {result['commit']}")
    print("| copies | updates | dummy env steps/s | subproc env steps/s | subproc / dummy |")
    print("|---:|---|---:|---:|---:|")
    for n_envs in sorted({r["n_envs"] for r in rows}):
        for updates in (False, True):
            pair = {r["vec_env"]: r for r in rows if r["n_envs"] == n_envs and r["updates"] == updates}
            d, s = pair["dummy"]["env_steps_per_s"], pair["subproc"]["env_steps_per_s"]
            print(f"| {n_envs} | {'thesis rate' if updates else 'none'} | {d:,.0f} | {s:,.0f} | {s / d:.1f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
