"""Does the listener use the speaker's message? speaker_listener models evaluated as the zoo evaluates them (50
deterministic episodes, the run's evaluation seed: its seed + 10,000), once as they are and once with the message
the listener receives shuffled across the 50 episodes (each episode gets another episode's message: well-formed,
but saying nothing about this episode's goal). A listener that ignores the message scores the same both ways.

    python benchmarks/listener_ablation.py LOG_FOLDER/maddpg/speaker_listener_obs0.6_s0 ...

Each argument is a zoo run folder holding its final model ``speaker_listener.zip`` and its ``run.yml``. The final
model is one update round past the run's last evaluation, so its success may differ from it by an episode.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np
import yaml

from sb3_marl.common.callbacks import evaluate_batch
from sb3_marl.envs import make_vec_env
from sb3_marl.zoo.config import ALGOS

#: the listener's observation: own velocity (2), the landmarks relative to it (6), the speaker's message (3)
MESSAGE = slice(8, 11)


class ShuffledMessage:
    """``model`` whose listener reads, in every env copy k, the message of copy ``order[k]``."""

    def __init__(self, model, order: np.ndarray) -> None:
        self.model, self.order = model, order

    def predict(self, obs, **kwargs):
        listener = obs["listener_0"].copy()
        listener[:, MESSAGE] = obs["listener_0"][self.order, MESSAGE]
        return self.model.predict({**obs, "listener_0": listener}, **kwargs)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", help="zoo run folders (speaker_listener)")
    parser.add_argument("--episodes", type=int, default=50)
    args = parser.parse_args(argv)
    order = np.roll(np.arange(args.episodes), 1)  # every episode gets its neighbour's message
    print("| run | success | success, message shuffled | return | return, message shuffled |")
    print("|---|---:|---:|---:|---:|")
    for run in args.runs:
        path = os.path.join(run, "speaker_listener.zip")
        algo = os.path.basename(os.path.dirname(os.path.abspath(run)))
        if not os.path.exists(path) or algo not in ALGOS:
            print(f"{run}: no speaker_listener.zip of a known algorithm ({', '.join(ALGOS)})", file=sys.stderr)
            return 2
        with open(os.path.join(run, "run.yml")) as f:
            info = yaml.safe_load(f)
        seed = int(info["seed"]) + 10_000  # the zoo's evaluation episodes
        model = ALGOS[algo].load(path, device="cpu")
        env = make_vec_env("speaker_listener", n_envs=args.episodes, backend=info.get("backend", "mpe2"))
        plain = evaluate_batch(model, env, seed=seed)
        shuffled = evaluate_batch(ShuffledMessage(model, order), env, seed=seed)
        print(
            f"| {os.path.relpath(run, os.path.dirname(os.path.dirname(os.path.abspath(run))))} | "
            f"{plain['successes'].mean():.2f} | {shuffled['successes'].mean():.2f} | "
            f"{plain['returns'].mean():.2f} | {shuffled['returns'].mean():.2f} |",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
