"""Drive a raw PettingZoo ``ParallelEnv`` with a trained model, without the SB3 VecEnv in between.

python examples/step_parallel_env.py
python examples/step_parallel_env.py --timesteps 3000 --gif speaker_listener.gif
python examples/step_parallel_env.py --load maddpg_speaker_listener.zip   # a model saved by model.save(...)

``model.predict_env_actions(observations, parallel_env)`` takes the ParallelEnv's ``{agent: observation}`` dict and
returns the ``{agent: action}`` dict its ``step`` takes (``model.predict`` gives the flat joint action instead).
Without ``--load`` a tiny model is trained first (it barely learns: this shows the plumbing, not a good policy).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
from typing import Any

import numpy as np
import torch as th

from sb3_marl import MADDPG, RecMADDPG
from sb3_marl.envs import MultiAgentEnv, make_parallel_env
from sb3_marl.envs.agents import check_same_spec

ALGOS: dict[str, type[MADDPG]] = {"maddpg": MADDPG, "rec_maddpg": RecMADDPG}


def get_model(args: argparse.Namespace) -> MADDPG:
    algo = ALGOS[args.algo]
    if args.load:
        return algo.load(args.load)
    if args.algo == "maddpg":
        model = MADDPG("MlpPolicy", args.task, learning_starts=300, batch_size=64, seed=args.seed)
    else:
        model = RecMADDPG("MlpLstm", args.task, batch_size=16, buffer_size=2000, seed=args.seed)
    return model.learn(args.timesteps)


def save_gif(frames: list[np.ndarray], path: str, fps: int) -> None:
    try:
        from PIL import Image
    except ImportError:
        print("pillow is not installed (pip install pillow): no GIF written")
        return
    images = [Image.fromarray(frame) for frame in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    print(f"wrote {len(images)} frames to {path}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", default="maddpg", help="maddpg or rec_maddpg")
    parser.add_argument("--task", default="speaker_listener", help="a thesis task or an mpe2 module name")
    parser.add_argument("--timesteps", type=int, default=1000, help="env steps to train (without --load)")
    parser.add_argument("--load", default=None, help="a saved model (.zip) of --algo for --task instead of training")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--gif", default=None, metavar="FILE", help="render the episode into an animated GIF")
    args = parser.parse_args(argv)
    if args.algo not in ALGOS:
        parser.error(f"unknown --algo {args.algo!r}; choose one of {', '.join(ALGOS)}")
    if args.timesteps < 1:
        parser.error(f"--timesteps must be >= 1, got {args.timesteps}")
    if args.load and not pathlib.Path(args.load).is_file() and not pathlib.Path(args.load + ".zip").is_file():
        parser.error(f"--load: no such file {args.load!r}")
    if args.gif and not args.gif.lower().endswith(".gif"):
        parser.error(f"--gif must name a .gif file, got {args.gif!r}")
    th.set_num_threads(1)

    try:
        make_parallel_env(args.task).close()  # check the task name before training
    except ValueError as err:
        parser.error(str(err))
    model = get_model(args)
    # Create the env to render only now: closing any mpe2 env (as training does) calls pygame.quit(), which
    # breaks the fonts of mpe2 envs created before it.
    parallel_env = make_parallel_env(args.task, render_mode="rgb_array" if args.gif else None)
    adapter = MultiAgentEnv(parallel_env)  # only for its agent spec; we step parallel_env ourselves
    try:
        check_same_spec(model.agent_spec, adapter.agent_spec, what=f"task {args.task}")
    except ValueError as err:
        parser.error(f"--load: the model does not fit --task {args.task}: {err}")

    names = parallel_env.possible_agents
    observations, _ = parallel_env.reset(seed=args.seed)
    frames = [parallel_env.render()] if args.gif else []
    returns = dict.fromkeys(names, 0.0)
    infos: dict[str, dict[str, Any]] = {}
    step = 0
    while parallel_env.agents:
        actions, _ = model.predict_env_actions(observations, parallel_env, deterministic=True)  # {agent: action}
        observations, rewards, terminations, truncations, infos = parallel_env.step(actions)
        step += 1
        for name in names:
            returns[name] += float(rewards[name])
        shown = ", ".join(f"{name}={rewards[name]:+.3f}" for name in names)
        print(f"step {step:2d}: rewards {shown}")
        if args.gif:
            frames.append(parallel_env.render())
        if all(terminations[n] or truncations[n] for n in names):
            break
    successes = [info["is_success"] for info in infos.values() if "is_success" in info]
    outcome = "n/a (the task reports no success)" if not successes else ("yes" if any(successes) else "no")
    print(f"episode of {step} steps, returns: " + ", ".join(f"{n}={r:.2f}" for n, r in returns.items()))
    print(f"episode succeeded: {outcome}")
    if args.gif:
        save_gif(frames, args.gif, fps=int(parallel_env.metadata.get("render_fps", 10)))
    parallel_env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
