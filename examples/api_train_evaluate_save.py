"""The Python API end to end: train, evaluate (return and success rate), save, load without an env, compare.

python examples/api_train_evaluate_save.py --algo maddpg
python examples/api_train_evaluate_save.py --algo rec_maddpg --timesteps 3000
python examples/api_train_evaluate_save.py --algo rec_maddpg_lstm_actor  # recurrent actors: predict with a state

The defaults (3000 env steps, small batches and replay) only show the API and finish in seconds; the agents
barely learn. Thesis-scale runs use the algorithms' default hyperparameters (``MADDPG("MlpPolicy", task)``,
``RecMADDPG("MlpLstm", task)``) and ``--timesteps 1500000``.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import tempfile

import numpy as np
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv

from sb3_marl import MADDPG, RecMADDPG
from sb3_marl.envs import make_vec_env

ALGOS: dict[str, type[MADDPG]] = {"maddpg": MADDPG, "rec_maddpg": RecMADDPG, "rec_maddpg_lstm_actor": RecMADDPG}


def build_model(algo: str, task: str, n_envs: int, seed: int) -> MADDPG:
    """A small model (tiny batches and replay so the example runs in seconds)."""
    env = make_vec_env(task, n_envs=n_envs, seed=seed)
    if algo == "maddpg":
        return MADDPG("MlpPolicy", env, learning_starts=500, batch_size=64, seed=seed, verbose=0)
    # Rec-MADDPG counts its replay and batches in episodes; its actors may be recurrent (the thesis's future work)
    policy_kwargs = dict(recurrent_actor=algo == "rec_maddpg_lstm_actor")
    return RecMADDPG("MlpLstm", env, batch_size=16, buffer_size=2000, seed=seed, verbose=0, policy_kwargs=policy_kwargs)


def success_rate(model: MADDPG, env: VecEnv, n_episodes: int) -> float | None:
    """Fraction of ``n_episodes`` deterministic episodes whose final ``info['is_success']`` is true.

    The episodes are spread over the envs as ``evaluate_policy`` does; ``None`` when the task reports no success.
    The policy's state goes from step to step and restarts with each episode, as with sb3-contrib's recurrent
    policies (``state`` stays ``None`` for MLP actors).
    """
    n_envs = env.num_envs
    targets = np.array([(n_episodes + i) // n_envs for i in range(n_envs)])
    counts = np.zeros(n_envs, dtype=int)
    successes: list[bool] = []
    obs = env.reset()
    state, episode_start = None, np.ones(n_envs, dtype=bool)
    while (counts < targets).any():
        actions, state = model.predict(obs, state=state, episode_start=episode_start, deterministic=True)
        obs, _, dones, infos = env.step(actions)
        episode_start = dones
        for k in np.flatnonzero(dones):
            if counts[k] < targets[k]:
                if "is_success" not in infos[k]:
                    return None
                successes.append(bool(infos[k]["is_success"]))
                counts[k] += 1
    return float(np.mean(successes))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", default="maddpg", help="maddpg, rec_maddpg or rec_maddpg_lstm_actor")
    parser.add_argument("--task", default="speaker_listener", help="a thesis task or an mpe2 module name")
    parser.add_argument("--timesteps", type=int, default=3000, help="env steps to train")
    parser.add_argument("--n-envs", type=int, default=4, help="training envs")
    parser.add_argument("--eval-episodes", type=int, default=10, help="evaluation episodes (10 eval envs)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--save", default=None, help="where to save the model (default: a temporary folder)")
    parser.add_argument("--progress-bar", action="store_true", help="show SB3's progress bar while learning")
    args = parser.parse_args(argv)
    if args.algo not in ALGOS:
        parser.error(f"unknown --algo {args.algo!r}; choose one of {', '.join(ALGOS)}")
    if args.timesteps < 1:
        parser.error(f"--timesteps must be >= 1, got {args.timesteps}")
    if args.n_envs < 1:
        parser.error(f"--n-envs must be >= 1, got {args.n_envs}")
    if args.eval_episodes < 1:
        parser.error(f"--eval-episodes must be >= 1, got {args.eval_episodes}")
    th.set_num_threads(1)

    try:
        model = build_model(args.algo, args.task, args.n_envs, args.seed)
    except ValueError as err:  # unknown task, bad task arguments
        parser.error(str(err))
    model.learn(args.timesteps, progress_bar=args.progress_bar)
    print(f"{type(model).__name__} on {args.task}: trained {model.num_timesteps} env steps")

    eval_env = make_vec_env(args.task, n_envs=10, seed=10_000 + args.seed)
    mean, std = evaluate_policy(model, eval_env, n_eval_episodes=args.eval_episodes, deterministic=True)
    print(f"mean return over {args.eval_episodes} episodes: {mean:.2f} +/- {std:.2f}")
    rate = success_rate(model, make_vec_env(args.task, n_envs=10, seed=20_000 + args.seed), args.eval_episodes)
    shown = "n/a (the task reports no success)" if rate is None else f"{rate:.2f}"
    print(f"success rate over {args.eval_episodes} episodes: {shown}")

    with tempfile.TemporaryDirectory() as tmp:
        path = pathlib.Path(args.save) if args.save else pathlib.Path(tmp) / f"{args.algo}_{args.task}"
        model.save(path)
        loaded = ALGOS[args.algo].load(path)  # no env: the agent spec (and recurrent_actor) is saved with the model
        where = path.with_suffix(".zip") if args.save else "a temporary folder"
        print(f"saved to {where} and reloaded without an env")
        obs = eval_env.reset()
        original, _ = model.predict(obs, deterministic=True)
        reloaded, _ = loaded.predict(obs, deterministic=True)
    same = bool(np.array_equal(original, reloaded))
    verdict = "identical" if same else "DIFFERENT"
    print(
        f"deterministic actions of the reloaded model on {obs[model.agent_spec.names[0]].shape[0]} "
        f"observations: {verdict}"
    )
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
