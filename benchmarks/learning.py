"""Learning benchmark: success rate vs env steps with the thesis settings, per seed, resumable.

    python benchmarks/learning.py --algo maddpg --task speaker_listener --seeds 0,1,2
    python benchmarks/learning.py --algo rec_maddpg --task reference --other-act-tau 5
    python benchmarks/learning.py --algo rec_maddpg_lstm_actor --task spread --other-obs-sigma 0.6

Each seed runs in its own process (``--workers``), checkpoints every ``--checkpoint-freq`` env steps (the zoo's
checkpoints: model, replay buffer, RNG and env states, in ``<result stem>_ckpt/``), and appends its evaluations to
``benchmarks/results/learning_<algo>_<task><noise><tag>_s<seed>.json`` (``<noise>``: ``_obs<sigma>`` and/or
``_act<tau>`` when the other agents are observed with noise, thesis §3.1; then ``_compat`` with
``--thesis-code-compat``, or ``_wholevec`` with ``--whole-vector-action-noise``). Rerunning the command resumes
unfinished seeds from their last checkpoint, computing what an uninterrupted run computes, and skips finished
ones; a finished seed keeps its final model, ``<result stem>_model.zip``. Evaluation: ``--eval-episodes``
deterministic episodes run as one batch of envs every ``--eval-freq`` env steps.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from machine_info import atomic_write_json, machine_line

from sb3_marl.common.observation_model import validate_noise

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def evaluate(model: Any, task: str, n_episodes: int, seed: int) -> tuple[float, float]:
    """Success rate and mean (mean-agent) return of ``n_episodes`` deterministic episodes, one batch of envs."""
    from sb3_marl.common.callbacks import evaluate_batch
    from sb3_marl.envs import make_vec_env

    env = make_vec_env(task, n_envs=n_episodes)
    result = evaluate_batch(model, env, seed=seed)
    env.close()
    return float(result["successes"].mean()), float(result["returns"].mean())


def noise_tag(args: dict[str, Any]) -> str:
    """``_obs<sigma>`` / ``_act<tau>`` for runs with noise on the other agents, then ``_compat`` for the thesis
    code's semantics; empty for the defaults."""
    tag = ""
    if args.get("other_obs_sigma"):
        tag += f"_obs{args['other_obs_sigma']:g}"
    if args.get("other_act_tau") is not None:
        tag += f"_act{args['other_act_tau']:g}"
    if args.get("thesis_code_compat"):
        tag += "_compat"
    if args.get("whole_vector_action_noise"):
        tag += "_wholevec"
    return tag


def result_stem(args: dict[str, Any]) -> str:
    """Path of a row's result files without the ``_s<seed>`` / ``_summary`` ending."""
    name = f"learning_{args['algo']}_{args['task']}{noise_tag(args)}{args['tag']}"
    return os.path.join(args.get("results_dir", RESULTS), name)


def use_whole_vector_action_noise(model: Any) -> None:
    """Diagnosis only: the thesis code's action noise (each other agent's whole action vector resampled as one
    simplex) with every other choice of the thesis text (docs/deviations.md). Set on a fresh model, before it
    stores anything; a resumed model keeps it through its pickled replay buffer."""
    from sb3_marl.common.observation_model import OtherAgentsObservationModel

    model.observation_model = OtherAgentsObservationModel(
        model.agent_spec, model.other_obs_sigma, model.other_act_tau, per_subspace=False
    )
    model.replay_buffer = model._make_replay_buffer()


def run_seed(args: dict[str, Any]) -> dict[str, Any] | None:
    """One seed's run, continued from its newest checkpoint when there is one.

    The checkpoints are the zoo's (:mod:`sb3_marl.zoo.checkpoint`: model, replay buffer, RNG and env states) in
    ``<result stem>_ckpt/``, taken after the evaluation at every ``checkpoint_freq`` env steps, so a resumed seed
    computes what a straight run computes; the finished seed keeps its final model as ``<result stem>_model.zip``
    and drops the checkpoints.

    :param args: the job (``main``'s options), with optional ``overrides`` (constructor arguments that replace
        the thesis settings, for tests) and ``stop_after`` (end after the checkpoint at this env step and return
        None: an interruption, for tests)
    :return: the result of the finished seed
    """
    import shutil

    import torch as th

    from sb3_marl import MADDPG
    from sb3_marl.common.callbacks import atomic_model_save
    from sb3_marl.common.utils import keep_freed_memory
    from sb3_marl.envs import make_vec_env
    from sb3_marl.zoo import checkpoint as ckpt

    th.set_num_threads(args["threads"])
    keep_freed_memory()

    algo_cls = {"maddpg": MADDPG}
    if args["algo"] in ("rec_maddpg", "rec_maddpg_lstm_actor"):
        from sb3_marl import RecMADDPG

        algo_cls[args["algo"]] = RecMADDPG
    cls = algo_cls[args["algo"]]
    seed, task = args["seed"], args["task"]
    stem = f"{result_stem(args)}_s{seed}"
    result_path, ckpt_dir = f"{stem}.json", f"{stem}_ckpt"
    result: dict[str, Any] = {"evaluations": [], "wall_time": 0.0}
    if os.path.exists(result_path):
        with open(result_path) as f:
            result = json.load(f)
        if result.get("finished"):
            return result
    damaged: list[str] = []
    found = ckpt.latest_checkpoint(ckpt_dir, damaged) if os.path.isdir(ckpt_dir) and result["evaluations"] else None
    for message in damaged:
        print(f"warning: {message}; resuming from the checkpoint before it", file=sys.stderr)
    env = make_vec_env(task, n_envs=args["n_envs"], seed=None if found else seed, backend=args.get("backend", "auto"))
    kwargs = dict(
        seed=seed,
        use_agent_models=args["agent_models"],
        other_obs_sigma=args.get("other_obs_sigma", 0.0),
        other_act_tau=args.get("other_act_tau"),
        thesis_code_compat=args.get("thesis_code_compat", False),
        device="cpu",
    )
    if args["algo"] == "rec_maddpg_lstm_actor":  # Rec-MADDPG with recurrent actors (issue 22)
        kwargs["policy_kwargs"] = dict(recurrent_actor=True)
    kwargs.update(args.get("overrides") or {})
    if found:
        model, _ = ckpt.load_checkpoint(cls, ckpt_dir, *found, env, "cpu")
        # Evaluations after the checkpoint are recomputed, and their time is not counted.
        result["evaluations"] = [e for e in result["evaluations"] if e["timesteps"] <= model.num_timesteps]
        result["wall_time"] = result["evaluations"][-1]["wall_time"] if result["evaluations"] else 0.0
        print(f"[{args['algo']} {task} seed {seed}] resuming from the checkpoint at {found[0]:,} env steps")
    else:
        if result["evaluations"]:
            print(f"[{args['algo']} {task} seed {seed}] no checkpoint in {ckpt_dir}: starting over", file=sys.stderr)
        shutil.rmtree(ckpt_dir, ignore_errors=True)  # a stale folder's files must not mix with this run's
        model = cls("MlpPolicy" if args["algo"] == "maddpg" else "MlpLstm", env, **kwargs)
        if args.get("whole_vector_action_noise"):
            use_whole_vector_action_noise(model)
        result = {"evaluations": [], "wall_time": 0.0}
    result.update(
        algo=args["algo"],
        task=task,
        seed=seed,
        n_envs=args["n_envs"],
        agent_models=args["agent_models"],
        other_obs_sigma=args.get("other_obs_sigma", 0.0),
        other_act_tau=args.get("other_act_tau"),
        thesis_code_compat=args.get("thesis_code_compat", False),
        whole_vector_action_noise=args.get("whole_vector_action_noise", False),
        machine=machine_line(),
    )
    total, eval_freq, ckpt_freq = args["timesteps"], args["eval_freq"], args["checkpoint_freq"]
    while model.num_timesteps < total:
        start = time.time()
        # chunks end at the same env steps in a straight and in a resumed run
        target = min(total, (model.num_timesteps // eval_freq + 1) * eval_freq)
        model.learn(target - model.num_timesteps, reset_num_timesteps=False)
        result["wall_time"] += time.time() - start
        success, ret = evaluate(model, task, args["eval_episodes"], seed=10_000 + seed)
        result["evaluations"].append(
            {
                "timesteps": int(model.num_timesteps),
                "success_rate": success,
                "mean_return": ret,
                "wall_time": result["wall_time"],
            }
        )
        print(
            f"[{args['algo']} {task} seed {seed}] {model.num_timesteps:>9d} steps  success {success:5.2f}  "
            f"return {ret:8.2f}  {result['wall_time']:7.0f} s",
            flush=True,
        )
        result["env_steps_per_s"] = model.num_timesteps / max(result["wall_time"], 1e-9)
        # the evaluations first: a resume drops those after its checkpoint, and none is missing
        atomic_write_json(result_path, result)
        if model.num_timesteps % ckpt_freq < eval_freq and model.num_timesteps < total:
            os.makedirs(ckpt_dir, exist_ok=True)
            ckpt.save_checkpoint(model, ckpt_dir, {})
            if args.get("stop_after") is not None and model.num_timesteps >= args["stop_after"]:
                return None
    atomic_model_save(model, f"{stem}_model.zip")
    result["finished"] = True
    atomic_write_json(result_path, result)
    shutil.rmtree(ckpt_dir, ignore_errors=True)
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", default="maddpg", choices=["maddpg", "rec_maddpg", "rec_maddpg_lstm_actor"])
    parser.add_argument("--task", default="speaker_listener")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--timesteps", type=int, default=1_500_000)
    parser.add_argument("--n-envs", type=int, default=32)
    parser.add_argument("--eval-freq", type=int, default=25_000)
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument("--checkpoint-freq", type=int, default=250_000)
    parser.add_argument("--no-agent-models", action="store_true", help="Lowe's MADDPG (the thesis used models)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--tag", default="", help="suffix of the result files (e.g. _nenvs16 for a variant)")
    parser.add_argument("--results-dir", default=RESULTS, help="where the result files and checkpoints go")
    parser.add_argument("--other-obs-sigma", type=float, default=0.0, help="Gaussian std on the others' observations")
    parser.add_argument(
        "--other-act-tau", type=float, default=None, help="Gumbel-Softmax temperature on the others' actions"
    )
    parser.add_argument("--backend", default="auto", choices=["auto", "batched", "mpe2"], help="env simulation")
    parser.add_argument(
        "--thesis-code-compat",
        action="store_true",
        help="the thesis code's semantics (docs/deviations.md); result names get _compat",
    )
    parser.add_argument(
        "--whole-vector-action-noise",
        action="store_true",
        help="diagnosis: only the thesis code's action noise (one simplex per agent); result names get _wholevec",
    )
    args = parser.parse_args(argv)
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        parser.error(f"--seeds must be comma-separated integers, got {args.seeds!r}")
    try:
        validate_noise(args.other_obs_sigma, args.other_act_tau)
    except ValueError as err:
        parser.error(str(err))
    if args.whole_vector_action_noise and (args.other_act_tau is None or args.thesis_code_compat):
        parser.error("--whole-vector-action-noise needs --other-act-tau and is already part of --thesis-code-compat")
    os.makedirs(args.results_dir, exist_ok=True)
    jobs = [
        dict(
            algo=args.algo,
            task=args.task,
            seed=s,
            timesteps=args.timesteps,
            n_envs=args.n_envs,
            eval_freq=args.eval_freq,
            eval_episodes=args.eval_episodes,
            checkpoint_freq=args.checkpoint_freq,
            agent_models=not args.no_agent_models,
            threads=args.threads,
            tag=args.tag,
            backend=args.backend,
            other_obs_sigma=args.other_obs_sigma,
            other_act_tau=args.other_act_tau,
            thesis_code_compat=args.thesis_code_compat,
            whole_vector_action_noise=args.whole_vector_action_noise,
            results_dir=args.results_dir,
        )
        for s in seeds
    ]
    from sb3_marl.zoo.checkpoint import DamagedCheckpoint

    try:
        with ProcessPoolExecutor(max_workers=args.workers) as pool:
            results = list(pool.map(run_seed, jobs))
    except DamagedCheckpoint as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    rows = []
    print(f"\nmachine: {machine_line()}")
    print(
        f"{args.algo} on {args.task}, {args.timesteps} env steps, n_envs={args.n_envs}, "
        f"agent models {'on' if not args.no_agent_models else 'off'}, "
        f"other_obs_sigma={args.other_obs_sigma:g}, other_act_tau={args.other_act_tau}"
        + (", thesis_code_compat" if args.thesis_code_compat else "")
        + (", whole-vector action noise" if args.whole_vector_action_noise else "")
    )
    print("| seed | final success | best success | first step >= 0.9 | final return | env steps/s | wall time (s) |")
    print("|---|---|---|---|---|---|---|")
    for r in results:
        ev = r["evaluations"]
        first = next((e["timesteps"] for e in ev if e["success_rate"] >= 0.9), None)
        rows.append(r)
        print(
            f"| {r['seed']} | {ev[-1]['success_rate']:.2f} | {max(e['success_rate'] for e in ev):.2f} | "
            f"{first if first is not None else '-'} | {ev[-1]['mean_return']:.2f} | "
            f"{r.get('env_steps_per_s', 0):.0f} | {r['wall_time']:.0f} |"
        )
    steps = sorted({e["timesteps"] for r in results for e in r["evaluations"]})
    print("\nsuccess rate vs env steps (columns: seeds)")
    shown = steps[:: max(1, len(steps) // 15)]
    if steps and shown[-1] != steps[-1]:
        shown.append(steps[-1])  # always the final evaluation, once
    for t in shown:
        vals = [
            next((e["success_rate"] for e in r["evaluations"] if e["timesteps"] == t), float("nan")) for r in results
        ]
        print(f"{t:>9d}  " + "  ".join(f"{v:5.2f}" for v in vals))
    atomic_write_json(
        f"{result_stem(vars(args))}_summary.json", {"machine": machine_line(), "args": vars(args), "runs": rows}
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
