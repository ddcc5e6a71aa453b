"""Checkpoint size and time, before and after lean checkpoints, for MADDPG and Rec-MADDPG on spread.

    python benchmarks/checkpoint_size.py                   # 100k and 1.5M env steps, both noises (the thesis's cells)
    python benchmarks/checkpoint_size.py --steps 12000     # one point

Each model has the thesis settings (zoo_configs: agent models, 32 env copies, MADDPG's buffer of 1M transitions,
Rec-MADDPG's 50,000 episodes) with obs noise 0.6 and action noise 5 stored, as a run under noise has them. Its
replay buffer is filled with full 25-step episodes of random data up to the env step given (``buffer.add``, as the
run adds them). "before" pickles the buffer's whole preallocated arrays (what a checkpoint wrote before); "after"
is the zoo's checkpoint now (``sb3_marl.zoo.checkpoint.save_checkpoint``: model, state and the written rows of the
buffer). Writes ``benchmarks/results/checkpoint_size.json``.
"""

from __future__ import annotations

import argparse
import os
import pickle
import shutil
import sys
import tempfile
import time

import numpy as np
from machine_info import atomic_write_json, code_commit, machine

from sb3_marl.zoo import checkpoint as ckpt
from sb3_marl.zoo.config import ALGOS, default_config_file, task_hyperparams

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def build(algo: str):
    hp = task_hyperparams(default_config_file(algo), "spread")
    hp = {k: v for k, v in hp.items() if k not in ("n_timesteps", "policy", "n_envs")}
    hp.update(other_obs_sigma=0.6, other_act_tau=5.0, compile_agent_models=False)
    return ALGOS[algo](next(iter(ALGOS[algo].policy_aliases)), "spread", n_envs=32, seed=0, **hp)


def fill(model, steps: int) -> None:
    """Full 25-step episodes of random soft actions in all 32 copies up to ``steps`` env steps."""
    buf, spec = model.replay_buffer, model.agent_spec
    n = 32
    rng = np.random.default_rng(0)
    obs = {name: rng.normal(size=(n, d)).astype(np.float32) for name, d in zip(spec.names, spec.obs_dims)}
    actions = np.concatenate(
        [rng.dirichlet(np.ones(s), size=n) for split in spec.action_splits for s in split], axis=1
    ).astype(np.float32)
    infos = [{"agent_rewards": np.zeros(spec.n_agents)}] * n
    for step in range(steps // n):
        buf.add(obs, obs, actions, np.zeros(n), np.full(n, step % 25 == 24), infos)
    model.num_timesteps = steps


def folder_bytes(path: str) -> int:
    return sum(os.path.getsize(os.path.join(path, name)) for name in os.listdir(path))


def measure(algo: str, steps: int, scratch: str) -> dict:
    model = build(algo)
    fill(model, steps)
    buf = model.replay_buffer
    before_path = os.path.join(scratch, "before.pkl")
    start = time.perf_counter()
    with open(before_path, "wb") as f:
        pickle.dump(buf.__dict__, f, protocol=pickle.HIGHEST_PROTOCOL)
    before_s = time.perf_counter() - start
    before_bytes = os.path.getsize(before_path)
    os.remove(before_path)
    run_dir = os.path.join(scratch, "run")
    os.makedirs(run_dir)
    start = time.perf_counter()
    ckpt.save_checkpoint(model, run_dir, {"eval": None, "monitor_csv_bytes": 0})
    after_s = time.perf_counter() - start
    buffer_bytes = os.path.getsize(os.path.join(run_dir, ckpt.BUFFER_FILE))
    after_bytes = folder_bytes(run_dir)
    start = time.perf_counter()
    step, loaded = ckpt.latest_checkpoint(run_dir)
    load_s = time.perf_counter() - start
    assert step == steps and np.array_equal(loaded.observations, buf.observations)
    shutil.rmtree(run_dir)
    return {
        "algo": algo,
        "env_steps": steps,
        "transitions_held": buf.size(),
        "rows_written": buf.stored_rows(),
        "before_buffer_bytes": before_bytes,
        "before_write_s": round(before_s, 2),
        "after_buffer_bytes": buffer_bytes,
        "after_checkpoint_bytes": after_bytes,
        "after_write_s": round(after_s, 2),
        "after_verify_and_load_s": round(load_s, 2),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", default="100000,1500000", help="comma-separated env steps")
    parser.add_argument("--algos", default="maddpg,rec_maddpg")
    parser.add_argument("--scratch", default=None, help="folder for the files written (default: a temporary one)")
    args = parser.parse_args(argv)
    rows = []
    scratch = tempfile.mkdtemp(dir=args.scratch)
    print(
        "| algo | env steps | buffer before (MB) | write before (s) | buffer after (MB) | checkpoint after (MB) | "
        "write after (s) | verify + load (s) |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    try:
        for algo in args.algos.split(","):
            for steps in (int(s) for s in args.steps.split(",")):
                r = measure(algo, steps, scratch)
                rows.append(r)
                print(
                    f"| {algo} | {steps:,} | {r['before_buffer_bytes'] / 1e6:,.1f} | {r['before_write_s']} | "
                    f"{r['after_buffer_bytes'] / 1e6:,.1f} | {r['after_checkpoint_bytes'] / 1e6:,.1f} | "
                    f"{r['after_write_s']} | {r['after_verify_and_load_s']} |",
                    flush=True,
                )
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    os.makedirs(RESULTS, exist_ok=True)
    out = {
        "command": "python benchmarks/checkpoint_size.py " + " ".join(argv or sys.argv[1:]),
        "commit": code_commit(),
        "machine": machine(),
        "rows": rows,
    }
    atomic_write_json(os.path.join(RESULTS, "checkpoint_size.json"), out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
