"""Replay-buffer memory of each thesis task, with and without both noises, at both algorithms' defaults:
MADDPG 1M transitions (40,000 episode rows of 25 steps) and Rec-MADDPG 50,000 episodes.

    python benchmarks/memory.py

Fills every row with full 25-step episodes (so every page is touched) and reports the bytes of the buffer's
arrays and the growth of the process's resident memory. Writes benchmarks/results/memory.json.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import sys

import numpy as np
from machine_info import atomic_write_json

from sb3_marl.common.buffers import MultiAgentReplayBuffer
from sb3_marl.common.observation_model import OtherAgentsObservationModel
from sb3_marl.envs import MultiAgentEnv, make_parallel_env

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize()


def fill(task: str, episodes: int, sigma: float, tau: float | None, chunk: int = 1000) -> dict:
    """Fill ``episodes`` rows with full 25-step episodes from ``chunk`` env copies at a time."""
    spec = MultiAgentEnv(make_parallel_env(task)).agent_spec
    before = rss_bytes()
    buf = MultiAgentReplayBuffer(episodes, 25, spec, OtherAgentsObservationModel(spec, sigma, tau), n_envs=chunk)
    rng = np.random.default_rng(0)
    obs = {n: rng.normal(size=(chunk, d)).astype(np.float32) for n, d in zip(spec.names, spec.obs_dims)}
    actions = np.concatenate(
        [rng.dirichlet(np.ones(s), size=chunk) for split in spec.action_splits for s in split], axis=1
    ).astype(np.float32)
    infos = [{"agent_rewards": np.zeros(spec.n_agents)}] * chunk
    for step in range(episodes // chunk * 25):
        buf.add(obs, obs, actions, np.zeros(chunk), np.full(chunk, step % 25 == 24), infos)
    result = {
        "task": task,
        "episodes": episodes,
        "transitions": buf.size(),
        "sigma": sigma,
        "tau": tau,
        "array_bytes": buf.nbytes(),
        "rss_growth_bytes": rss_bytes() - before,
    }
    del buf
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.parse_args(argv)
    rows = []
    print(f"machine: {platform.platform()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print("| buffer | task | noise | transitions held | arrays (GB) | resident growth (GB) |")
    print("|---|---|---|---|---|---|")
    for label, episodes in (("MADDPG 1M transitions", 40_000), ("Rec-MADDPG 50k episodes", 50_000)):
        for task in ("speaker_listener", "reference", "spread"):
            for sigma, tau in ((0.0, None), (0.5, 5.0)):
                r = fill(task, episodes, sigma, tau)
                r["buffer"] = label
                rows.append(r)
                noise = "none" if tau is None else f"sigma={sigma}, tau={tau}"
                print(
                    f"| {label} | {task} | {noise} | {r['transitions']:,} | {r['array_bytes'] / 1e9:.3f} | "
                    f"{r['rss_growth_bytes'] / 1e9:.3f} |",
                    flush=True,
                )
    os.makedirs(RESULTS, exist_ok=True)
    atomic_write_json(os.path.join(RESULTS, "memory.json"), rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
