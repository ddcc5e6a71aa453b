"""Action-value prediction error (thesis §4.3.4): ``python -m sb3_marl.zoo.qerror RUN_DIR...``.

Runs the final policy of each run for ``--episodes`` deterministic episodes, and compares every critic's
predicted ``Q_i(o_t, a_t)`` with the actual discounted return ``R_t`` of its agent at every step:
``MSE = mean (R_t - Q_i)^2`` over agents, episodes and steps. The critic of agent i gets its own view of the
others (its observation model, seeded), as in training; Rec-MADDPG's critic runs along each episode from its
learned initial state. Reports the MSE per run and averaged per (task, algorithm, noise) cell, and plots the MSE
against the steps until the episode's end (Figures 4.7, 4.8).
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
from collections import defaultdict
from typing import Any

import numpy as np
import torch as th
import yaml

from sb3_marl.common.buffers import MultiAgentReplayBuffer
from sb3_marl.envs import make_vec_env
from sb3_marl.zoo.common import RUN_FILE
from sb3_marl.zoo.config import ALGOS


def collect_episodes(model: Any, env: Any) -> list[dict[str, np.ndarray]]:
    """One deterministic episode per env copy: joint observations (with the final one), actions, agent rewards."""
    spec = model.agent_spec
    n = env.num_envs
    obs = env.reset()
    finished = np.zeros(n, dtype=bool)
    episodes = [{"obs": [], "actions": [], "rewards": [], "terminated": []} for _ in range(n)]
    state, episode_start = None, np.ones(n, dtype=bool)  # a recurrent policy's state (sb3-contrib's contract)
    while not finished.all():
        joint = np.concatenate([obs[name] for name in spec.names], axis=-1)
        actions, state = model.predict(obs, state=state, episode_start=episode_start, deterministic=True)
        obs, _, dones, infos = env.step(actions)
        episode_start = dones
        for k in np.flatnonzero(~finished):
            ep = episodes[k]
            ep["obs"].append(joint[k])
            ep["actions"].append(actions[k])
            ep["rewards"].append(np.asarray(infos[k]["agent_rewards"], dtype=np.float32))
            ep["terminated"].append(bool(dones[k]) and not infos[k].get("TimeLimit.truncated", False))
            if dones[k]:
                final = infos[k]["terminal_observation"]
                ep["obs"].append(np.concatenate([final[name] for name in spec.names], axis=-1))
        finished |= dones
    return [{key: np.asarray(value) for key, value in ep.items()} for ep in episodes]


def discounted_returns(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """``R_t = sum_k gamma^k r_{t+k}`` to the episode's end, per agent: ``(T, n)``."""
    returns = np.zeros_like(rewards, dtype=np.float64)
    running = np.zeros(rewards.shape[1])
    for t in range(len(rewards) - 1, -1, -1):
        running = rewards[t] + gamma * running
        returns[t] = running
    return returns


def q_errors(model: Any, episodes: list[dict[str, np.ndarray]], seed: int = 0) -> tuple[float, np.ndarray]:
    """MSE between every critic's predictions and its agent's returns; and the MSE by steps until the end."""
    spec = model.agent_spec
    length = max(len(ep["actions"]) for ep in episodes)
    storage = MultiAgentReplayBuffer(
        2 * len(episodes),
        length,
        spec,
        model.observation_model,
        n_envs=len(episodes),
        seed=seed,
        noise_draws=model.semantics.noise_draws,
        recent_window=1,
        device=model.device,
    )
    for k, ep in enumerate(episodes):  # each episode in its own row (one env copy per episode)
        storage.write_episode(k, ep["obs"], ep["actions"], ep["rewards"], ep["terminated"])
    batch = storage.episodes(np.arange(len(episodes)))
    model.policy.set_training_mode(False)
    with th.no_grad():
        inputs = model.policy.critic_inputs_all(batch.obs, batch.actions)
        q = model.policy.critic_values(inputs)[..., 0].movedim(0, -1).cpu().numpy()  # (B, L, n)
    errors, by_steps_left = [], defaultdict(list)
    for k, ep in enumerate(episodes):
        steps = len(ep["actions"])
        sq = (discounted_returns(ep["rewards"], model.gamma) - q[k, :steps]) ** 2  # (T, n)
        errors.append(sq)
        for t in range(steps):
            by_steps_left[steps - 1 - t].extend(sq[t].tolist())
    mse_by_steps = np.array([np.mean(by_steps_left[s]) if by_steps_left[s] else np.nan for s in range(length)])
    return float(np.concatenate(errors).mean()), mse_by_steps


def run_qerror(run_dir: str, n_episodes: int, seed: int) -> dict[str, Any]:
    with open(os.path.join(run_dir, RUN_FILE)) as f:
        run = yaml.safe_load(f)
    path = os.path.join(run_dir, f"{run['task']}.zip")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{run_dir} has no final model {os.path.basename(path)} (unfinished run?)")
    model = ALGOS[run["algo"]].load(path, device="cpu")
    wrapper = (run.get("hyperparams") or {}).get("env_wrapper")
    env = make_vec_env(run["task"], n_envs=n_episodes, seed=seed, env_wrapper=wrapper, **(run.get("env_kwargs") or {}))
    mse, by_steps = q_errors(model, collect_episodes(model, env), seed=seed)
    env.close()
    hp = run["hyperparams"]
    noise = "none"
    if hp.get("other_obs_sigma"):
        noise = f"obs {hp['other_obs_sigma']:g}"
    if hp.get("other_act_tau") is not None:
        noise = f"act {hp['other_act_tau']:g}" if noise == "none" else f"{noise}, act {hp['other_act_tau']:g}"
    return {
        "run_dir": run_dir,
        "task": run["task"],
        "algo": run["algo"],
        "noise": noise,
        "mse": mse,
        "mse_by_steps_to_end": by_steps,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m sb3_marl.zoo.qerror", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("run_dirs", nargs="+")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("-o", "--out", default="qerror", help="output folder (default: qerror)")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    th.set_num_threads(1)
    results = []
    for run_dir in args.run_dirs:
        if not os.path.isfile(os.path.join(run_dir, RUN_FILE)):
            print(f"error: {run_dir} is not a zoo run folder (no {RUN_FILE})", file=sys.stderr)
            return 2
        try:
            results.append(run_qerror(run_dir, args.episodes, args.seed))
        except FileNotFoundError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        r = results[-1]
        print(f"{r['run_dir']}: {r['algo']} on {r['task']} ({r['noise']}): MSE {r['mse']:.4f}")
    cells: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for r in results:
        cells[(r["task"], r["algo"], r["noise"])].append(r)
    os.makedirs(args.out, exist_ok=True)
    tmp = os.path.join(args.out, "qerror.csv.tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["task", "algo", "noise", "runs", "mean_mse", "run_mses"])
        for (task, algo, noise), members in sorted(cells.items()):
            mses = [m["mse"] for m in members]
            writer.writerow([task, algo, noise, len(members), float(np.mean(mses)), " ".join(f"{x:.6g}" for x in mses)])
            print(f"{task} {algo} ({noise}): mean MSE {np.mean(mses):.4f} over {len(members)} run(s)")
    os.replace(tmp, os.path.join(args.out, "qerror.csv"))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for (task, algo, noise), members in sorted(cells.items()):
        length = min(len(m["mse_by_steps_to_end"]) for m in members)
        curve = np.nanmean(np.stack([m["mse_by_steps_to_end"][:length] for m in members]), axis=0)
        ax.plot(np.arange(length), curve, marker=".", label=f"{algo}, {task}, {noise}")
    ax.set_xlabel("steps until the episode's end")
    ax.set_ylabel("MSE of Q vs return")
    ax.legend(fontsize=7)
    fig.tight_layout()
    tmp = os.path.join(args.out, "qerror_vs_steps.tmp.png")
    fig.savefig(tmp, dpi=100)
    os.replace(tmp, os.path.join(args.out, "qerror_vs_steps.png"))
    print(f"written: {os.path.join(args.out, 'qerror.csv')}, {os.path.join(args.out, 'qerror_vs_steps.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
