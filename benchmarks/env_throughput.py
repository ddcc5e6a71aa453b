"""Env steps per second of the thesis tasks, with random soft actions.

One env step is one joint step of all agents; a VecEnv step of ``n`` envs counts ``n`` env steps. Episode
resets happen inside the timed loop (as they do in training). Actions are drawn up front (Dirichlet(1) on
each action sub-space, i.e. uniform on each simplex) and cycled, so the timing measures the env, not the RNG.

Configurations:

- ``parallel``: the raw PettingZoo ``ParallelEnv`` (``make_parallel_env``), ``{agent: action}`` dicts
- ``adapter``: ``MultiAgentEnv`` over it (flat joint action, ``Dict`` observation)
- ``vec1`` / ``vec16``: ``make_vec_env`` (``Monitor`` + ``DummyVecEnv``) with 1 and 16 envs

Usage::

    python benchmarks/env_throughput.py [--steps 20000] [--warmup 1000] [--tasks spread ...]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from sb3_marl.common.env_adapter import MultiAgentEnv, make_vec_env
from sb3_marl.envs import THESIS_TASKS, make_parallel_env

CONFIGS: dict[str, str] = {
    "parallel": "raw ParallelEnv",
    "adapter": "MultiAgentEnv",
    "vec1": "make_vec_env n=1",
    "vec16": "make_vec_env n=16",
}
DEFAULT_OUTPUT = Path(__file__).resolve().parent / "results" / "env_throughput.json"
ACTION_POOL = 512


def _soft_actions(splits: tuple[tuple[int, ...], ...], n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` joint actions, each agent's sub-spaces uniform on their simplex: ``(n, joint_dim)`` float32."""
    parts = [rng.dirichlet(np.ones(size), size=n) for split in splits for size in split]
    return np.concatenate(parts, axis=1).astype(np.float32)


def _time_loop(step: Callable[[int], int], steps: int, warmup: int) -> float:
    """Run ``step(i)`` (returning the env steps it made) until ``warmup`` and then ``steps`` env steps are done."""
    done, i = 0, 0
    while done < warmup:
        done += step(i)
        i += 1
    done = 0
    start = time.perf_counter()
    while done < steps:
        done += step(i)
        i += 1
    elapsed = time.perf_counter() - start
    return done / elapsed


def bench_parallel(task: str, steps: int, warmup: int, seed: int) -> float:
    env = make_parallel_env(task)
    spec = MultiAgentEnv(make_parallel_env(task)).agent_spec
    pool = _soft_actions(spec.action_splits, ACTION_POOL, np.random.default_rng(seed))
    slices = spec.action_slices()
    action_dicts = [{name: row[sl] for name, sl in zip(spec.names, slices)} for row in pool]
    env.reset(seed=seed)

    def step(i: int) -> int:
        _, _, terminations, truncations, _ = env.step(action_dicts[i % ACTION_POOL])
        if any(terminations.values()) or any(truncations.values()):
            env.reset()
        return 1

    rate = _time_loop(step, steps, warmup)
    env.close()
    return rate


def bench_adapter(task: str, steps: int, warmup: int, seed: int) -> float:
    env = MultiAgentEnv(make_parallel_env(task))
    pool = _soft_actions(env.agent_spec.action_splits, ACTION_POOL, np.random.default_rng(seed))
    env.reset(seed=seed)

    def step(i: int) -> int:
        _, _, terminated, truncated, _ = env.step(pool[i % ACTION_POOL])
        if terminated or truncated:
            env.reset()
        return 1

    rate = _time_loop(step, steps, warmup)
    env.close()
    return rate


def bench_vec(task: str, n_envs: int, steps: int, warmup: int, seed: int) -> float:
    vec = make_vec_env(task, n_envs=n_envs, seed=seed)
    spec = vec.get_attr("agent_spec", indices=[0])[0]
    flat = _soft_actions(spec.action_splits, ACTION_POOL * n_envs, np.random.default_rng(seed))
    pool = flat.reshape(ACTION_POOL, n_envs, -1)
    vec.reset()

    def step(i: int) -> int:
        vec.step(pool[i % ACTION_POOL])
        return n_envs

    rate = _time_loop(step, steps, warmup)
    vec.close()
    return rate


def machine_info() -> dict[str, object]:
    import gymnasium
    import mpe2
    import pettingzoo
    import stable_baselines3
    import torch

    cpu_model = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu_model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_model": cpu_model,
        "cpu_count": os.cpu_count(),
        "affinity_cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "gymnasium": gymnasium.__version__,
        "pettingzoo": pettingzoo.__version__,
        "mpe2": getattr(mpe2, "__version__", "unknown"),
        "stable_baselines3": stable_baselines3.__version__,
    }


def machine_line(info: dict[str, object]) -> str:
    return (
        f"{info['cpu_model'] or info['machine']}, {info['cpu_count']} CPUs ({info['platform']}), "
        f"Python {info['python']}, numpy {info['numpy']}, torch {info['torch']}, mpe2 {info['mpe2']}"
    )


def markdown_table(results: dict[str, dict[str, float]], configs: list[str]) -> str:
    header = "| task | " + " | ".join(CONFIGS[c] for c in configs) + " |"
    rule = "|---|" + "---:|" * len(configs)
    rows = [f"| {task} | " + " | ".join(f"{results[task][c]:,.0f}" for c in configs) + " |" for task in results]
    return "\n".join([header, rule, *rows])


def write_json_atomic(path: Path, data: dict[str, object]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=2)
            f.write("\n")
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it 0600
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=20_000, help="timed env steps per task and config")
    parser.add_argument("--warmup", type=int, default=1_000, help="untimed env steps before timing")
    parser.add_argument("--tasks", nargs="+", default=list(THESIS_TASKS), choices=list(THESIS_TASKS))
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=DEFAULT_OUTPUT, help="JSON results file")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.warmup < 0:
        parser.error("--steps must be >= 1 and --warmup >= 0")

    runners: dict[str, Callable[[str], float]] = {
        "parallel": lambda t: bench_parallel(t, args.steps, args.warmup, args.seed),
        "adapter": lambda t: bench_adapter(t, args.steps, args.warmup, args.seed),
        "vec1": lambda t: bench_vec(t, 1, args.steps, args.warmup, args.seed),
        "vec16": lambda t: bench_vec(t, 16, args.steps, args.warmup, args.seed),
    }
    results: dict[str, dict[str, float]] = {}
    for task in args.tasks:
        results[task] = {}
        for config in args.configs:
            results[task][config] = runners[config](task)
            print(f"{task:>16} {CONFIGS[config]:>18}: {results[task][config]:10,.0f} env steps/s", file=sys.stderr)

    info = machine_info()
    print(f"Env steps/s (one step = one joint step of all agents), {args.steps} steps per cell, random soft actions")
    print(f"Machine: {machine_line(info)}")
    print()
    print(markdown_table(results, args.configs))
    write_json_atomic(
        args.output,
        {
            "unit": "env steps per second (one joint step of all agents; a VecEnv step of n envs counts n)",
            "steps": args.steps,
            "warmup": args.warmup,
            "seed": args.seed,
            "configs": {c: CONFIGS[c] for c in args.configs},
            "machine": info,
            "results": results,
        },
    )
    print(f"\nwrote {args.output}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
