"""Watch a trained run: ``python -m sb3_marl.zoo.enjoy --algo maddpg --task spread -f logs --exp-id 1``.

Runs deterministic episodes, prints each episode's return and success, and with ``--gif FILE`` renders them
(mpe2's ``rgb_array``) into an animated GIF. ``--folder RUN_DIR`` names a run folder directly.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np
import yaml

from sb3_marl.zoo.cli import ALGO_NAMES, task_problem
from sb3_marl.zoo.common import RUN_FILE, UserError, check_can_write_in, import_gym_packages, task_folder_name


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m sb3_marl.zoo.enjoy", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--algo", default="rec_maddpg", choices=ALGO_NAMES, help="its runs' folder in --log-folder")
    parser.add_argument("--task", "--env", dest="task", default=None, help="the task (--env: rl_zoo3's name)")
    parser.add_argument("-f", "--log-folder", default="logs")
    parser.add_argument(
        "--gym-packages", nargs="+", default=[], metavar="MODULE", help="modules imported first (the run's own too)"
    )
    parser.add_argument("--exp-id", type=int, default=0, help="run number N of <task>_<N> (0: the latest)")
    parser.add_argument("--folder", default=None, help="a run folder, instead of --algo/--task/--exp-id")
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--load-best", action="store_true", help="load best_model.zip")
    which.add_argument("--load-checkpoint", type=int, metavar="K", help="load rl_model_K_steps.zip")
    parser.add_argument("-n", "--n-episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--gif", default=None, metavar="FILE", help="render the episodes into this GIF")
    parser.add_argument("--stochastic", action="store_true", help="sample actions instead of the softmax")
    return parser


def find_run(args: argparse.Namespace) -> str:
    if args.folder:
        if not os.path.isfile(os.path.join(args.folder, RUN_FILE)):
            raise UserError(f"--folder {args.folder}: not a zoo run folder (no {RUN_FILE} in it)")
        return args.folder
    if args.task is None:
        raise UserError("give --task (with --algo, --exp-id) or --folder RUN_DIR")
    import_gym_packages(args.gym_packages)
    # the runs are found by the task's folder name; an own task's module is imported from the run's run.yml
    folder, task = os.path.join(args.log_folder, args.algo), task_folder_name(args.task)
    ids = sorted(
        int(name.rpartition("_")[2])
        for name in (os.listdir(folder) if os.path.isdir(folder) else [])
        if name.rpartition("_")[0] == task and name.rpartition("_")[2].isdigit()
    )
    if not ids:
        problem = task_problem(args.task, args.gym_packages)
        raise UserError(problem if problem is not None else f"no runs of {args.algo} on {args.task} in {folder}")
    exp_id = ids[-1] if args.exp_id == 0 else args.exp_id
    if exp_id not in ids:
        raise UserError(f"no run {task}_{exp_id} in {folder}; runs: {', '.join(f'{task}_{i}' for i in ids)}")
    return os.path.join(folder, f"{task}_{exp_id}")


def model_file(run_dir: str, task: str, args: argparse.Namespace) -> str:
    if args.load_best:
        path = os.path.join(run_dir, "best_model.zip")
    elif args.load_checkpoint is not None:
        path = os.path.join(run_dir, f"rl_model_{args.load_checkpoint}_steps.zip")
    else:
        path = os.path.join(run_dir, f"{task_folder_name(task)}.zip")
    if not os.path.isfile(path):
        models = sorted(f for f in os.listdir(run_dir) if f.endswith(".zip"))
        raise UserError(f"{path} does not exist; models in {run_dir}: {', '.join(models) or 'none'}")
    return path


def write_gif(frames: list[np.ndarray], path: str, fps: int = 10) -> None:
    from PIL import Image

    images = [Image.fromarray(frame) for frame in frames]
    tmp = f"{path}.tmp.gif"
    images[0].save(tmp, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    os.replace(tmp, path)


def enjoy(args: argparse.Namespace) -> int:
    if args.n_episodes < 1:
        raise UserError(f"--n-episodes must be >= 1, got {args.n_episodes}")
    if args.gif is not None and not args.gif.endswith(".gif"):
        raise UserError(f"--gif must name a .gif file, got {args.gif!r}")
    if args.gif is not None:  # checked before any episode is rendered
        folder = os.path.dirname(os.path.abspath(args.gif))
        if not os.path.isdir(folder):
            raise UserError(f"--gif {args.gif}: the folder {folder} does not exist")
        check_can_write_in(folder, f"--gif {args.gif}")
    run_dir = find_run(args)
    with open(os.path.join(run_dir, RUN_FILE)) as f:
        run = yaml.safe_load(f)
    # the models and tasks: after the checks, so that a mistake is answered at once
    import torch as th

    from sb3_marl.envs import MultiAgentEnv, make_parallel_env
    from sb3_marl.envs.wrappers import parallel_env_wrapper
    from sb3_marl.zoo.config import ALGOS

    th.set_num_threads(1)
    task, algo = run["task"], run["algo"]
    import_gym_packages(run.get("gym_packages") or [])
    path = model_file(run_dir, task, args)
    env_kwargs = dict(run.get("env_kwargs") or {})
    if args.gif is not None:
        env_kwargs["render_mode"] = "rgb_array"
    wrap = parallel_env_wrapper((run.get("hyperparams") or {}).get("env_wrapper"))
    try:
        parallel_env = make_parallel_env(task, **env_kwargs)
    except (ValueError, TypeError) as err:
        raise UserError(str(err)) from None
    env = MultiAgentEnv(parallel_env if wrap is None else wrap(parallel_env))
    try:
        model = ALGOS[algo].load(path, device="cpu")
    except Exception as err:  # a corrupt or foreign file: say which
        raise UserError(f"cannot load {path} as a {algo} model: {err}") from None
    if model.agent_spec != env.agent_spec:
        raise UserError(f"{path} was trained for other agents than task {task!r}'s")
    print(f"{path}: {args.n_episodes} {'stochastic' if args.stochastic else 'deterministic'} episodes of {task}")
    frames: list[np.ndarray] = []
    successes, returns = [], []
    for episode in range(args.n_episodes):
        obs, _ = env.reset(seed=args.seed + episode)
        if args.gif is not None:
            frames.append(env.render())
        total, done, info = 0.0, False, {}
        state = None  # a recurrent policy's state, from its initial one at every episode
        while not done:
            action, state = model.predict(obs, state=state, deterministic=not args.stochastic)
            obs, reward, terminated, truncated, info = env.step(action)
            total += reward
            done = terminated or truncated
            if args.gif is not None:
                frames.append(env.render())
        success = info.get("is_success")
        successes.append(float(bool(success)))
        returns.append(total)
        per_agent = ", ".join(f"{n}={r:.2f}" for n, r in zip(model.agent_spec.names, info["agent_returns"]))
        print(f"episode {episode + 1}: return {total:.2f} ({per_agent}), success {success}")
    print(f"mean return {np.mean(returns):.2f}, success rate {np.mean(successes):.2f}")
    env.close()
    if args.gif is not None:
        write_gif(frames, args.gif, fps=env.metadata.get("render_fps", 10))
        print(f"GIF of {len(frames)} frames written to {args.gif}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return enjoy(args)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
