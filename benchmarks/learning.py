"""Learning benchmark: success rate vs env steps with the thesis settings, per seed, each seed a zoo run.

    python benchmarks/learning.py --algo maddpg --task speaker_listener --seeds 0,1,2
    python benchmarks/learning.py --algo rec_maddpg --task reference --other-act-tau 5
    python benchmarks/learning.py --algo rec_maddpg_lstm_actor --task spread --other-obs-sigma 0.6

Each seed is one run of the zoo (``python -m sb3_marl.zoo``: the hyperparameters of ``zoo_configs/``, an
evaluation of ``--eval-episodes`` deterministic episodes every ``--eval-freq`` env steps, a checkpoint every
``--checkpoint-freq``), in ``<results dir>/learning_runs/<algo>/<result name>_s<seed>/``; the seeds run in parallel
processes (``--workers``). Rerunning the command resumes unfinished seeds with the zoo's ``--resume`` (computing
what an uninterrupted run computes) and skips finished ones. Each seed's evaluations go to
``<results dir>/<result name>_s<seed>.json``, the result name being ``learning_<algo>_<task><noise><tag>``
(``<noise>``: ``_obs<sigma>`` and/or ``_act<tau>`` when the other agents are observed with noise, thesis §3.1; then
``_compat`` with ``--thesis-code-compat``, or ``_wholevec`` with ``--whole-vector-action-noise``; ``_noact`` with
``--no-observed-actions``: no critic reads another agent's action, the thesis's open question, §5).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np
from machine_info import atomic_write_json, code_commit, machine_line

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
RUNS = "learning_runs"  # the zoo's log folder inside the results folder (checkpoints: GBs, not committed)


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
    if args.get("no_observed_actions"):
        tag += "_noact"
    return tag


def result_stem(args: dict[str, Any]) -> str:
    """Path of a row's result files without the ``_s<seed>`` / ``_summary`` ending."""
    name = f"learning_{args['algo']}_{args['task']}{noise_tag(args)}{args['tag']}"
    return os.path.join(args.get("results_dir", RESULTS), name)


def zoo_command(job: dict[str, Any], run_dir: str | None) -> list[str]:
    """The zoo's command line of a seed: ``--resume`` of its run folder, or the new run."""
    common = ["--threads", str(job["threads"]), "-v", "0"]
    if run_dir is not None:
        return ["--resume", run_dir, *common]
    argv = ["--algo", job["algo"], "--task", job["task"], "-n", str(job["timesteps"]), "--seed", str(job["seed"])]
    argv += ["--n-envs", str(job["n_envs"]), "--eval-freq", str(job["eval_freq"])]
    argv += ["--eval-episodes", str(job["eval_episodes"]), "--save-freq", str(job["checkpoint_freq"])]
    argv += ["--backend", job.get("backend", "auto"), "--other-obs-sigma", str(job.get("other_obs_sigma", 0.0))]
    if job.get("other_act_tau") is not None:
        argv += ["--other-act-tau", str(job["other_act_tau"])]
    argv += ["-f", os.path.join(job["results_dir"], RUNS), "--run-name", os.path.basename(seed_stem(job))]
    compat = job.get("thesis_code_compat", False)
    if job.get("whole_vector_action_noise"):  # the diagnosis: the code's action-noise layout alone
        compat = ["whole_action_noise"]
    params = {"use_agent_models": job["agent_models"], "thesis_code_compat": compat}
    if job.get("no_observed_actions"):  # no critic reads another agent's action; agent models need them: off
        params.update(critic_inputs="observations", use_agent_models=False)
    params.update(job.get("overrides") or {})
    return [*argv, *common, "-params", *(f"{key}:{value!r}" for key, value in params.items())]


def seed_stem(job: dict[str, Any]) -> str:
    return f"{result_stem(job)}_s{job['seed']}"


def run_folder(job: dict[str, Any]) -> str | None:
    """The zoo's folder of a seed's run, where one was started."""
    found = glob.glob(os.path.join(job["results_dir"], RUNS, "*", os.path.basename(seed_stem(job)), "run.yml"))
    return os.path.dirname(found[0]) if found else None


def evaluations(run_dir: str) -> list[dict[str, Any]]:
    """The zoo's evaluations of a run (``evaluations.npz``) as the results file's entries."""
    path = os.path.join(run_dir, "evaluations.npz")
    if not os.path.exists(path):
        return []
    with np.load(path) as data:
        return [
            {"timesteps": int(t), "success_rate": float(s.mean()), "mean_return": float(r.mean())}
            for t, s, r in zip(data["timesteps"], data["successes"], data["results"])
        ]


def run_seed(job: dict[str, Any]) -> dict[str, Any]:
    """One seed: its zoo run, started or resumed (a finished seed's result is returned as it is).

    :param job: ``main``'s options for one seed, with optional ``overrides`` (hyperparameters that replace the
        zoo's, for tests)
    :return: the seed's result (``finished`` once its run finished); the zoo's exit code as ``exit_code`` where
        it failed or was interrupted
    """
    import yaml

    from sb3_marl.zoo import cli

    result_path = f"{seed_stem(job)}.json"
    result: dict[str, Any] = {"evaluations": [], "wall_time": 0.0, "segments": 0}
    if os.path.exists(result_path):
        with open(result_path) as f:
            result = json.load(f)
        if result.get("finished"):
            return result
    run_dir = run_folder(job)
    start = time.time()
    code = cli.main(zoo_command(job, run_dir))
    run_dir = run_folder(job)
    result.update(
        algo=job["algo"],
        task=job["task"],
        seed=job["seed"],
        n_envs=job["n_envs"],
        agent_models=job["agent_models"],
        other_obs_sigma=job.get("other_obs_sigma", 0.0),
        other_act_tau=job.get("other_act_tau"),
        thesis_code_compat=job.get("thesis_code_compat", False),
        whole_vector_action_noise=job.get("whole_vector_action_noise", False),
        no_observed_actions=job.get("no_observed_actions", False),
        machine=machine_line(),
        commit=code_commit(),
        run_dir=os.path.relpath(run_dir, job["results_dir"]) if run_dir else None,
        evaluations=evaluations(run_dir) if run_dir else [],
        wall_time=result["wall_time"] + time.time() - start,  # the segments' time, start-up included
        segments=result.get("segments", 0) + 1,
    )
    result["env_steps_per_s"] = (result["evaluations"] or [{"timesteps": 0}])[-1]["timesteps"] / result["wall_time"]
    if code != 0:
        result["exit_code"] = code
    elif run_dir is not None:
        with open(os.path.join(run_dir, "run.yml")) as f:
            result["finished"] = bool(yaml.safe_load(f).get("finished"))
    atomic_write_json(result_path, result)
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", default="maddpg", help="a zoo algorithm (python -m sb3_marl.zoo --help)")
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
    parser.add_argument("--results-dir", default=RESULTS, help="where the result files and the zoo's runs go")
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
        help="diagnosis: only the thesis code's action noise (one simplex per agent; thesis_code_compat:"
        "[whole_action_noise]); result names get _wholevec",
    )
    parser.add_argument(
        "--no-observed-actions",
        action="store_true",
        help="no critic reads another agent's action (critic_inputs: observations; agent models off, as they "
        "learn from those actions); result names get _noact",
    )
    args = parser.parse_args(argv)
    from sb3_marl.common.observation_model import validate_noise
    from sb3_marl.zoo.config import ALGO_NAMES

    if args.algo not in ALGO_NAMES:
        parser.error(f"unknown --algo {args.algo!r}; accepted: {', '.join(ALGO_NAMES)}")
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
    if args.no_observed_actions and args.other_act_tau is not None:
        parser.error(
            f"--no-observed-actions observes no other agent's action, so --other-act-tau {args.other_act_tau:g} has "
            "nothing to act on; leave it out (--other-obs-sigma works)"
        )
    if args.no_observed_actions:
        args.no_agent_models = True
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
            no_observed_actions=args.no_observed_actions,
            results_dir=args.results_dir,
        )
        for s in seeds
    ]
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        results = list(pool.map(run_seed, jobs))
    failed = [r for r in results if r.get("exit_code")]
    for r in failed:
        print(f"seed {r['seed']}: the zoo exited with {r['exit_code']} (its message is above)", file=sys.stderr)
    print(f"\nmachine: {machine_line()}")
    print("| seed | final success | best success | first step >= 0.9 | final return | env steps/s | wall time (s) |")
    print("|---|---|---|---|---|---|---|")
    for r in results:
        ev = r["evaluations"]
        if not ev:
            continue
        first = next((e["timesteps"] for e in ev if e["success_rate"] >= 0.9), None)
        print(
            f"| {r['seed']} | {ev[-1]['success_rate']:.2f} | {max(e['success_rate'] for e in ev):.2f} | "
            f"{first if first is not None else '-'} | {ev[-1]['mean_return']:.2f} | "
            f"{r.get('env_steps_per_s', 0):.0f} | {r['wall_time']:.0f} |"
        )
    atomic_write_json(
        f"{result_stem(vars(args))}_summary.json", {"machine": machine_line(), "args": vars(args), "runs": results}
    )
    return max((r["exit_code"] for r in failed), default=0)


if __name__ == "__main__":
    sys.exit(main())
