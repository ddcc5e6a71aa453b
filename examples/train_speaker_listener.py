"""Train MADDPG on the thesis's speaker-listener task and report the success rate of the trained agents.

python examples/train_speaker_listener.py --timesteps 50000
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch as th

from sb3_marl import MADDPG
from sb3_marl.envs import make_vec_env


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="speaker_listener")
    parser.add_argument("--timesteps", type=int, default=50_000)
    parser.add_argument("--n-envs", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--save", default="maddpg_speaker_listener")
    args = parser.parse_args(argv)
    if args.timesteps < 1:
        parser.error(f"--timesteps must be >= 1, got {args.timesteps}")
    th.set_num_threads(1)
    try:
        env = make_vec_env(args.task, n_envs=args.n_envs, seed=args.seed)
    except ValueError as err:
        parser.error(str(err))
    model = MADDPG("MlpPolicy", env, seed=args.seed, use_agent_models=True, verbose=0)
    model.learn(args.timesteps, progress_bar=False)
    model.save(args.save)

    eval_env = make_vec_env(args.task, n_envs=50, seed=10_000 + args.seed)
    obs, finished, successes = eval_env.reset(), np.zeros(50, bool), np.zeros(50)
    while not finished.all():
        obs, _, dones, infos = eval_env.step(model.predict(obs, deterministic=True)[0])
        for k in np.flatnonzero(dones & ~finished):
            successes[k] = infos[k].get("is_success", False)
        finished |= dones
    print(f"{args.task}: {args.timesteps} env steps, success rate over 50 episodes: {successes.mean():.2f}")
    print(f"model saved to {args.save}.zip")
    return 0


if __name__ == "__main__":
    sys.exit(main())
