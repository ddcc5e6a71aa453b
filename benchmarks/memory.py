"""Replay-buffer memory: a full 1M-transition buffer for each thesis task, with and without both noises.

    python benchmarks/memory.py [--transitions 1000000]

Fills the buffer for real (so every page is touched) and reports the bytes of its arrays and the growth of
the process's resident memory. Writes benchmarks/results/memory.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys

import numpy as np

from sb3_marl.common.buffers import MultiAgentReplayBuffer
from sb3_marl.common.observation_model import OtherAgentsObservationModel
from sb3_marl.envs import MultiAgentEnv, make_parallel_env

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize()


def fill(task: str, transitions: int, sigma: float, tau: float | None, chunk: int = 50_000) -> dict:
    spec = MultiAgentEnv(make_parallel_env(task)).agent_spec
    before = rss_bytes()
    model = OtherAgentsObservationModel(spec, sigma, tau)
    buf = MultiAgentReplayBuffer(transitions, spec, model, n_envs=chunk, seed=0)
    rng = np.random.default_rng(0)
    obs = {n: rng.normal(size=(chunk, d)).astype(np.float32) for n, d in zip(spec.names, spec.obs_dims)}
    actions = np.concatenate(
        [rng.dirichlet(np.ones(s), size=chunk) for split in spec.action_splits for s in split], axis=1
    ).astype(np.float32)
    infos = [{"agent_rewards": np.zeros(spec.n_agents)}] * chunk
    for _ in range(transitions // chunk):
        buf.add(obs, obs, actions, np.zeros(chunk), np.zeros(chunk, bool), infos)
    grown = rss_bytes() - before
    result = {
        "task": task,
        "transitions": transitions,
        "sigma": sigma,
        "tau": tau,
        "array_bytes": buf.nbytes(),
        "rss_growth_bytes": grown,
    }
    del buf
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--transitions", type=int, default=1_000_000)
    args = parser.parse_args(argv)
    rows = []
    print(f"machine: {platform.platform()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print("| task | noise | arrays (GB) | resident growth (GB) |")
    print("|---|---|---|---|")
    for task in ("speaker_listener", "reference", "spread"):
        for sigma, tau in ((0.0, None), (0.5, 5.0)):
            r = fill(task, args.transitions, sigma, tau)
            rows.append(r)
            noise = "none" if tau is None else f"sigma={sigma}, tau={tau}"
            print(
                f"| {task} | {noise} | {r['array_bytes'] / 1e9:.3f} | {r['rss_growth_bytes'] / 1e9:.3f} |", flush=True
            )
    os.makedirs(RESULTS, exist_ok=True)
    tmp = os.path.join(RESULTS, "memory.json.tmp")
    with open(tmp, "w") as f:
        json.dump(rows, f, indent=1)
    os.replace(tmp, os.path.join(RESULTS, "memory.json"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
