"""A by-hand sweep over the thesis's partial observability of the other agents (thesis §3.1).

python examples/noise_sweep.py --sigmas 0,0.4 --taus 5
python examples/noise_sweep.py --algo rec_maddpg --task spread --sigmas 0.2,0.8 --taus 1,5 --timesteps 5000

One noise kind at a time: every ``other_obs_sigma`` in ``--sigmas`` (Gaussian std on the other agents'
observations, each agent's own view exact) with exact actions, every ``other_act_tau`` in ``--taus``
(Gumbel-Softmax temperature on the other agents' actions) with exact observations, plus one no-noise cell
(``sigma = 0`` is that cell). Each cell trains briefly and reports the success rate and mean return of
deterministic evaluation episodes. The small defaults only show the mechanics; the thesis trains every cell
with the algorithms' default hyperparameters for 1.5M env steps over several seeds.
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np
import torch as th
from stable_baselines3.common.vec_env import VecEnv

from sb3_marl import MADDPG, RecMADDPG
from sb3_marl.envs import make_vec_env

ALGOS: dict[str, type[MADDPG]] = {"maddpg": MADDPG, "rec_maddpg": RecMADDPG}


def number_list(text: str) -> list[float]:
    """``"0,0.4"`` -> ``[0.0, 0.4]`` (an argparse type)."""
    values = []
    for item in text.split(","):
        try:
            value = float(item)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a comma-separated list of numbers, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"expected finite numbers, got {item.strip()!r} in {text!r}")
        values.append(value)
    return values


def evaluate(model: MADDPG, env: VecEnv, n_episodes: int) -> tuple[float | None, float]:
    """Success rate (``None`` if the task reports none) and mean return of deterministic episodes."""
    n_envs = env.num_envs
    targets = np.array([(n_episodes + i) // n_envs for i in range(n_envs)])
    counts = np.zeros(n_envs, dtype=int)
    successes: list[bool] = []
    returns: list[float] = []
    obs = env.reset()
    while (counts < targets).any():
        obs, _, dones, infos = env.step(model.predict(obs, deterministic=True)[0])
        for k in np.flatnonzero(dones):
            if counts[k] < targets[k]:
                returns.append(float(infos[k]["episode"]["r"]))  # Monitor: the mean-agent return
                if "is_success" in infos[k]:
                    successes.append(bool(infos[k]["is_success"]))
                counts[k] += 1
    return (float(np.mean(successes)) if successes else None), float(np.mean(returns))


def train_cell(args: argparse.Namespace, sigma: float, tau: float | None) -> MADDPG:
    env = make_vec_env(args.task, n_envs=args.n_envs, seed=args.seed)
    noise = {"other_obs_sigma": sigma, "other_act_tau": tau, "seed": args.seed}
    if args.algo == "maddpg":
        model = MADDPG("MlpPolicy", env, learning_starts=500, batch_size=64, **noise)
    else:
        model = RecMADDPG("MlpLstm", env, batch_size=16, buffer_size=2000, **noise)
    return model.learn(args.timesteps)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", default="maddpg", help="maddpg or rec_maddpg")
    parser.add_argument("--task", default="speaker_listener", help="a thesis task or an mpe2 module name")
    parser.add_argument("--sigmas", type=number_list, default=[0.0, 0.4], help="other_obs_sigma values, >= 0")
    parser.add_argument("--taus", type=number_list, default=[5.0], help="other_act_tau values, > 0")
    parser.add_argument("--timesteps", type=int, default=2000, help="env steps per cell")
    parser.add_argument("--n-envs", type=int, default=4)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.algo not in ALGOS:
        parser.error(f"unknown --algo {args.algo!r}; choose one of {', '.join(ALGOS)}")
    bad_sigmas = [s for s in args.sigmas if s < 0]
    if bad_sigmas:
        parser.error(f"--sigmas: other_obs_sigma must be >= 0, got {bad_sigmas}")
    bad_taus = [t for t in args.taus if t <= 0]
    if bad_taus:
        parser.error(f"--taus: other_act_tau must be > 0 (a Gumbel-Softmax temperature), got {bad_taus}")
    for flag, value in (("--timesteps", args.timesteps), ("--n-envs", args.n_envs)):
        if value < 1:
            parser.error(f"{flag} must be >= 1, got {value}")
    if args.eval_episodes < 1:
        parser.error(f"--eval-episodes must be >= 1, got {args.eval_episodes}")
    try:
        make_vec_env(args.task).close()
    except ValueError as err:
        parser.error(str(err))
    th.set_num_threads(1)

    # (noise kind, level, other_obs_sigma, other_act_tau); one kind at a time, plus the no-noise cell.
    cells: list[tuple[str, str, float, float | None]] = [("none", "-", 0.0, None)]
    cells += [("other_obs_sigma", f"{s:g}", s, None) for s in dict.fromkeys(args.sigmas) if s > 0]
    cells += [("other_act_tau", f"{t:g}", 0.0, t) for t in dict.fromkeys(args.taus)]

    print(
        f"{args.algo} on {args.task}: {len(cells)} cells, {args.timesteps} env steps each, "
        f"{args.eval_episodes} evaluation episodes"
    )
    rows = []
    for kind, level, sigma, tau in cells:
        model = train_cell(args, sigma, tau)
        eval_env = make_vec_env(args.task, n_envs=10, seed=10_000 + args.seed)
        rate, mean_return = evaluate(model, eval_env, args.eval_episodes)
        rows.append((kind, level, "n/a" if rate is None else f"{rate:.2f}", f"{mean_return:.2f}"))
        eval_env.close()
        model.env.close()

    header = ("noise kind", "level", "success rate", "mean return")
    widths = [max(len(r[c]) for r in [header, *rows]) for c in range(4)]
    for row in [header, tuple("-" * w for w in widths), *rows]:
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip())
    return 0


if __name__ == "__main__":
    sys.exit(main())
