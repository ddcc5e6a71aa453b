"""Speed of the batched paths against the reference paths, in one run so that the ratios hold (issue 7).

    python benchmarks/throughput.py all [--threads 1] [--steps 1500000]
    python benchmarks/throughput.py env | run | updates | rec-floor | denormals | compile | recurrent-actor | sampling

1. ``env``: env steps/s of one mpe2 env (``make_vec_env(backend="mpe2")``: our adapter around the thesis task on
   mpe2, or around mpe2's own env for the originals) and of the batched simulator at 1, 16, 256 and 1024 copies,
   per thesis task and per mpe2 original, under random soft actions.
2. ``run``: wall time of a whole zoo run on spread (``python -m sb3_marl.zoo --task spread --algo A -n N --seed 0``,
   its settings resolved and its envs and model built by the zoo's own functions: the thesis settings of
   ``zoo_configs/<algo>.yml``, evaluation included (50 deterministic episodes every 1000 env steps, as one batch),
   the agent-model step compiled in runs of at least 300,000 env steps), split into env, inference, storage,
   updates and evaluation; and its peak memory (max RSS of the process running it). Each run
   checkpoints every ``--checkpoint-freq`` env steps; rerunning the same command after an interruption continues
   it (the times add up over the segments, without the checkpoints' own writing and reading).
3. ``updates``: ms per update round of all agents, naive (the per-agent networks of commit ``--naive-ref``,
   run from a git worktree) vs batched (this tree), with the thesis settings and agent models.
4. ``rec-floor``: the Rec-MADDPG floor, the recurrent-critic passes the method needs alone (the critic's pass
   with backprop-through-time, the target critic's pass, the updated critic's pass for the actor loss), against
   a whole update round, the two timed alternately.
6. ``compile``: ms per update round and per round of agent-model steps with ``compile_agent_models`` off and
   on, the two models in one process, timed in alternated blocks (medians), and the compilation's cost.
7. ``recurrent-actor``: ms per Rec-MADDPG update round and per exploration step with MLP and with recurrent actors
   (``policy_kwargs=dict(recurrent_actor=True)``), thesis settings with agent models, alternated in one process.
8. ``sampling``: ms per batch drawn from the replay and per update round (spread, obs noise, agent models).
9. ``floor``: the MADDPG update round against its arithmetic floor (issue 20): the matrix-product FLOPs of one
   round with the thesis settings and agent models, counted by ``torch.utils.flop_counter`` on the eager round,
   over the rate of a 2048^3 ``th.mm`` on this machine and thread count; the round timed eager and compiled
   (``compile_agent_models``), alternated.
10. ``threads``: 1 against 2 torch threads in one process (``th.set_num_threads`` switched between alternated
   repeats): ms per update round and per chunk of training (collection and rounds) of both algorithms, thesis
   settings as a long zoo run has them (agent models, the agent-model step compiled).
11. ``narrow``: the stacked layers with a narrow output (``sb3_marl.common.stacked.affine``: the transposed
   product) against ``th.baddbmm``: ms per layer (forward; forward and backward) for the shapes of the update
   rounds, and ms per update round with the narrow path on and off (``NARROW_OUTPUT_MAX`` set to 0), alternated:
   MADDPG with the peer benchmark's settings (``benchmarks/peers.py``), MADDPG and Rec-MADDPG with the thesis
   settings on spread (agent models, eager).
12. ``scaling [--agents 3,6,12] [--learn-rounds 20]``: how the cost grows with the number of agents: both
   algorithms (``--algos maddpg,rec_maddpg``) at the thesis settings on mpe2's ``simple_spread`` with N agents on
   the batched simulator: the FLOPs and the time of an update round, and the env steps/s of ``learn()``, with the
   exponents of N they grow by.
13. ``round-parts [--algos maddpg,rec_maddpg] [--tasks ...]``: where an update round's time goes, thesis settings with
   the agent models compiled as a long zoo run has them: each part of ``train()`` timed exclusively (the agent
   models, the batch, the target actions, the target Q of eq 2.26 / 3.3, the critic's forward and loss, its backward
   and Adam, the actor's forward and loss, Rec-MADDPG's Q of the own action of eq 3.6 inside it, the actor's backward
   and Adam, the rest: Polyak and the logs), ms per round, mean over ``--repeats`` rounds after 3 warm-up rounds
   (CPU only).
5. ``denormals --trained DIR --algo rec_maddpg``: update rounds of a trained model (the newest checkpoint in
   ``DIR``, a timed run's or the zoo's) against a new one, keeping denormal floats or flushing them (not in
   ``all``: it needs a checkpoint).

``--device cuda`` runs the updates, rec-floor, compile, recurrent-actor, sampling and floor sections on a GPU (each
timer waits for the GPU's queued work); the results' ``machine`` then names the GPUs, and each section records its
device.

Results go to benchmarks/results/throughput.json, or the file ``--results`` names (one file per machine: each
section is replaced when it is rerun, except the timed runs, whose rows replace only those of the same settings;
the file records the machine of its last section).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from typing import Any

import numpy as np
from machine_info import code_commit, machine, save_section
from stable_baselines3.common.vec_env import VecEnvWrapper

from sb3_marl.common.callbacks import EnvStepEvalCallback
from sb3_marl.envs import mpe2_task
from sb3_marl.maddpg.agent_model_steps import worth_compiling

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
RESULTS = os.path.join(HERE, "results")
RESULT_FILE = os.path.join(RESULTS, "throughput.json")
TASKS = ("speaker_listener", "reference", "spread")
#: the mpe2 originals of the thesis tasks (through mpe2's own AEC-to-parallel env on the mpe2 path)
ORIGINALS = ("simple_speaker_listener_v4", "simple_reference_v3", mpe2_task("simple_spread"))  # spread _v4 on mpe2 1.2
COPIES = (1, 16, 256, 1024)
#: the last commit with one network per agent (ModuleLists), the "naive" update
NAIVE_REF = "2f48c93"
#: env steps between the progress lines of a timed run
PROGRESS_STEPS = 50_000
#: sections that need an input (a checkpoint) and so are not part of ``all``
NOT_IN_ALL = ("denormals", "compile")
SECTIONS = (
    "env",
    "run",
    "updates",
    "rec-floor",
    "denormals",
    "compile",
    "recurrent-actor",
    "sampling",
    "floor",
    "threads",
    "narrow",
    "scaling",
    "round-parts",
)


def synchronize(device: str) -> None:
    """Wait for a GPU's queued work, so that a timer reads what ran (nothing to wait for on the CPU)."""
    if device.startswith("cuda"):
        import torch as th

        th.cuda.synchronize()


def alternated_medians(
    models: dict[Any, Any], parts: dict[str, Any], repeats: int, device: str
) -> dict[tuple[Any, str], float]:
    """Median ms of every part (a function of a model) for every model, the models timed in turn ``repeats``
    times, so that a slower phase of a noisy machine falls on all of them alike."""
    times: dict[tuple[Any, str], list[float]] = {}
    for _ in range(repeats):
        for key, model in models.items():
            for name, part in parts.items():
                synchronize(device)
                start = time.perf_counter()
                part(model)
                synchronize(device)
                times.setdefault((key, name), []).append(time.perf_counter() - start)
    return {key: 1000 * float(np.median(v)) for key, v in times.items()}


# -- 1. env steps/s -------------------------------------------------------------------------------------------
def env_rate(task: str, backend: str, n: int, seconds: float) -> float:
    from sb3_marl.envs import make_vec_env

    env = make_vec_env(task, n_envs=n, seed=0, backend=backend)
    env.reset()
    spec = env.get_attr("agent_spec", indices=[0])[0]
    rng = np.random.default_rng(0)
    pool = [
        np.concatenate(
            [rng.dirichlet(np.ones(k), size=n) for split in spec.action_splits for k in split], axis=1
        ).astype(np.float32)
        for _ in range(64)
    ]
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        env.step(pool[steps % 64])
        steps += 1
    rate = steps * n / (time.perf_counter() - start)
    env.close()
    return rate


def bench_env(args: argparse.Namespace) -> dict[str, Any]:
    rows = []
    print("| task | mpe2, 1 env | " + " | ".join(f"batched, {n}" for n in COPIES) + " | batched 256 / mpe2 |")
    print("|---|---:|" + "---:|" * len(COPIES) + "---:|")
    for task in TASKS + ORIGINALS:
        row = {"task": task, "mpe2_1": env_rate(task, "mpe2", 1, args.seconds)}
        for n in COPIES:
            row[f"batched_{n}"] = env_rate(task, "batched", n, args.seconds)
        row["speedup_256"] = row["batched_256"] / row["mpe2_1"]
        rows.append(row)
        cells = " | ".join(f"{row[f'batched_{n}']:,.0f}" for n in COPIES)
        print(f"| {task} | {row['mpe2_1']:,.0f} | {cells} | {row['speedup_256']:.0f}x |", flush=True)
    return {"unit": "env steps/s (random soft actions)", "seconds_each": args.seconds, "rows": rows}


# -- 2. a whole run, split ---------------------------------------------------------------------------------------
class Timer:
    """Accumulates the time spent in named parts; a part called inside another counts in its own only."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._active: list[str] = []

    def call(self, name: str, fn: Any, *args: Any, **kwargs: Any) -> Any:
        """``fn(*args, **kwargs)``, its time added to part ``name``."""
        outer = self._active[-1] if self._active else None
        start = time.perf_counter()
        self._active.append(name)
        try:
            return fn(*args, **kwargs)
        finally:
            self._active.pop()
            spent = time.perf_counter() - start
            self.seconds[name] = self.seconds.get(name, 0.0) + spent
            if outer is not None:  # report exclusive times: the outer part does not count this
                self.seconds[outer] = self.seconds.get(outer, 0.0) - spent


class TimedVecEnv(VecEnvWrapper):
    """The training envs as the collection loop sees them: their steps timed (``env``)."""

    def __init__(self, venv: Any, timer: Timer) -> None:
        super().__init__(venv)
        self.timer = timer

    def reset(self) -> Any:
        return self.venv.reset()

    def step_wait(self) -> Any:
        return self.timer.call("env", self.venv.step_wait)


class TimedBuffer:
    """The replay buffer as the collection loop sees it: its ``add`` timed (``storage``), the rest the buffer's."""

    def __init__(self, buffer: Any, timer: Timer) -> None:
        self.buffer = buffer
        self.timer = timer

    def add(self, *args: Any, **kwargs: Any) -> Any:
        return self.timer.call("storage", self.buffer.add, *args, **kwargs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.buffer, name)


def timed_algorithm(cls: type, timer: Timer) -> type:
    """``cls`` reporting the parts of its training to ``timer``: the exploration steps (``inference``), the
    training envs' steps (``env``), the replay buffer's ``add`` (``storage``) and the update rounds (``updates``).

    A subclass, so that nothing is set on the model, its envs or its buffer: the collection loop gets timed views of
    the envs and the buffer it is handed, and a checkpoint saves the model's own.
    """
    views: dict[int, tuple[Any, Any]] = {}  # one view per env or buffer (a VecEnvWrapper costs to make)

    def view(obj: Any, make: Any) -> Any:
        held = views.get(id(obj))
        if held is None or held[0] is not obj:
            held = views[id(obj)] = (obj, make(obj, timer))
        return held[1]

    class Timed(cls):  # type: ignore[misc, valid-type]
        def _sample_action(self, *args: Any, **kwargs: Any) -> Any:
            return timer.call("inference", super()._sample_action, *args, **kwargs)

        def collect_rollouts(self, env: Any, *args: Any, replay_buffer: Any, **kwargs: Any) -> Any:
            timed_env, timed_buffer = view(env, TimedVecEnv), view(replay_buffer, TimedBuffer)
            return super().collect_rollouts(timed_env, *args, replay_buffer=timed_buffer, **kwargs)

        def train(self, *args: Any, **kwargs: Any) -> Any:
            return timer.call("updates", super().train, *args, **kwargs)

    Timed.__name__ = Timed.__qualname__ = cls.__name__  # the algorithm's name in its logs, as the zoo's
    return Timed


class TimedEvalCallback(EnvStepEvalCallback):
    """The zoo's periodic evaluation, each evaluation timed (``evaluation``)."""

    def __init__(self, timer: Timer, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.timer = timer

    def evaluate(self) -> None:
        self.timer.call("evaluation", super().evaluate)


def thesis_settings(
    algo: str, task: str, n_envs: int | None = None, agent_models: bool | None = None
) -> tuple[str, int, dict[str, Any]]:
    """The zoo's YAML settings of ``algo`` on ``task``: the policy, the number of env copies (``n_envs`` when
    given) and the constructor arguments (``use_agent_models`` replaced when ``agent_models`` is given)."""
    from sb3_marl.zoo.config import default_config_file, task_hyperparams

    hp = task_hyperparams(default_config_file(algo), task)
    hp.pop("n_timesteps", None)
    policy = hp.pop("policy")
    yaml_envs = int(hp.pop("n_envs", 1))
    if agent_models is not None:
        hp["use_agent_models"] = agent_models
    return policy, yaml_envs if n_envs is None else n_envs, hp


def zoo_run(
    algo: str,
    task: str,
    steps: int,
    n_envs: int | None,
    agent_models: bool | None,
    log_folder: str,
    overrides: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The settings the zoo gives ``python -m sb3_marl.zoo --algo ALGO --task TASK -n STEPS --seed 0`` (with
    ``--n-envs`` and ``-params use_agent_models:...`` where given): the command line parsed, checked and resolved
    by the zoo's own functions, so that the timed run is the zoo's (its YAML, its compile rule for long runs, its
    evaluation every 1,000 env steps on 50 episodes, its seeds). Nothing is written.

    :param log_folder: the ``-f`` folder the zoo checks (it names the run's folder, which is not made)
    :param overrides: hyperparameters given as ``-params`` items (for tests)
    """
    from sb3_marl.zoo import cli
    from sb3_marl.zoo.train import resolve_run

    argv = ["--algo", algo, "--task", task, "-n", str(steps), "--seed", "0", "-f", log_folder]
    if n_envs is not None:
        argv += ["--n-envs", str(n_envs)]
    params = [] if agent_models is None else [f"use_agent_models:{agent_models}"]
    params += [f"{key}:{value}" for key, value in (overrides or {}).items()]
    if params:
        argv += ["-params", *params]
    parser = cli.build_parser()
    args = parser.parse_args(argv)
    cli.check_arguments(args, parser)
    return resolve_run(args, parser)


def one_run(
    algo: str,
    task: str,
    steps: int,
    n_envs: int | None,
    agent_models: bool | None,
    threads: int,
    run_dir: str | None = None,
    checkpoint_freq: int = 0,
    stop_after: int | None = None,
    overrides: dict[str, Any] | None = None,
) -> dict | None:
    """A run of the zoo's (:func:`zoo_run`: its settings; its envs and model built by :mod:`sb3_marl.zoo.train`),
    timed by parts (called in a fresh process by :func:`bench_run`).

    With ``run_dir`` and ``checkpoint_freq`` it writes a zoo checkpoint (:mod:`sb3_marl.zoo.checkpoint`: model,
    replay buffer, RNG and env states, the evaluation's state, and the times so far) every ``checkpoint_freq`` env
    steps, and continues from the newest one in ``run_dir`` when there is one: a run longer than a session
    is timed in segments that compute what a straight run computes. The times exclude writing and reading the
    checkpoints (reported apart, ``checkpoint_s``).

    :param stop_after: end after the checkpoint at this env step and return None (an interruption, for tests)
    :param overrides: settings that replace the YAML's (for tests)
    :return: the row of the finished run
    """
    import torch as th

    from sb3_marl.common.utils import keep_freed_memory
    from sb3_marl.zoo import checkpoint as ckpt
    from sb3_marl.zoo.config import ALGOS
    from sb3_marl.zoo.train import build_envs, build_model

    th.set_num_threads(threads)
    keep_freed_memory()
    run = zoo_run(algo, task, steps, n_envs, agent_models, run_dir or tempfile.gettempdir(), overrides)
    timer = Timer()
    cls = timed_algorithm(ALGOS[run["algo"]], timer)
    load_start = time.perf_counter()
    found = ckpt.latest_checkpoint(run_dir) if run_dir and checkpoint_freq > 0 else None
    envs: list[Any] = []
    env, eval_env = build_envs(run, None if found else run["seed"], envs)
    callback = TimedEvalCallback(timer, eval_env, run["eval_freq"], seed=run["seed"] + 10_000)
    times = {"wall_s": 0.0, "split_s": {}, "checkpoint_s": 0.0, "segments": 0, "peak_rss_mb": 0.0}
    if found:
        model, state = ckpt.load_checkpoint(cls, run_dir, *found, env, run["device"])
        callback.set_state(state["eval"])
        times = state["times"]
        times["checkpoint_s"] += time.perf_counter() - load_start
    else:
        model = build_model(run, env, verbose=0, cls=cls)
    times["segments"] += 1
    timer.seconds = dict(times["split_s"])
    # chunks of PROGRESS_STEPS for a progress line; they end at the same env steps in a resumed run
    chunk = min(PROGRESS_STEPS, checkpoint_freq) if checkpoint_freq > 0 else PROGRESS_STEPS
    try:
        while model.num_timesteps < steps:
            target = min(steps, (model.num_timesteps // chunk + 1) * chunk)
            before = model.num_timesteps
            start = time.perf_counter()
            model.learn(target - model.num_timesteps, callback=callback, reset_num_timesteps=False)
            times["wall_s"] += time.perf_counter() - start
            times["split_s"] = dict(timer.seconds)
            rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            times["peak_rss_mb"] = max(times["peak_rss_mb"], rss)
            progress = f"[{algo} {task}] {model.num_timesteps:,} env steps, {times['wall_s']:.0f} s"
            print(progress, file=sys.stderr, flush=True)
            crossed = checkpoint_freq > 0 and model.num_timesteps // checkpoint_freq > before // checkpoint_freq
            if crossed and run_dir and model.num_timesteps < steps:
                start = time.perf_counter()
                os.makedirs(run_dir, exist_ok=True)
                ckpt.save_checkpoint(model, run_dir, {"eval": callback.get_state(), "times": times})
                times["checkpoint_s"] += time.perf_counter() - start
                if stop_after is not None and model.num_timesteps >= stop_after:
                    return None
    finally:
        for vec_env in envs:
            vec_env.close()
    wall = times["wall_s"]
    split = {k: round(v, 2) for k, v in timer.seconds.items()}
    split["other"] = round(wall - sum(timer.seconds.values()), 2)
    return {
        "algo": algo,
        "task": task,
        "steps": steps,
        "n_envs": int(run["hyperparams"].get("n_envs", 1)),
        "agent_models": bool(model.use_agent_models),
        "compiled_agent_models": bool(model.compile_agent_models and model._compile_fallback is None),
        "threads": threads,
        "wall_s": round(wall, 2),
        "split_s": split,
        "update_rounds": int(model._n_updates),
        "final_success": float(callback.last_success_rate),
        "evaluations": len(callback.evaluations_timesteps),
        "peak_rss_mb": round(times["peak_rss_mb"], 1),
        "segments": times["segments"],
        "checkpoint_s": round(times["checkpoint_s"], 2),
        "commit": code_commit(),  # of the last segment; a resumed run should keep its code
    }


def run_dir_of(args: argparse.Namespace, algo: str, models: str) -> str:
    """The checkpoint folder of one timed run: its settings name it, so only the same command resumes it."""
    envs = args.n_envs or "yml"
    name = f"{algo}_models-{models}_{args.threads}threads_{envs}envs_{args.steps}steps"
    return os.path.join(args.checkpoint_dir, name)


def row_key(row: dict[str, Any]) -> tuple:
    return row["algo"], row["agent_models"], row["n_envs"], row["threads"], row["steps"]


def bench_run(args: argparse.Namespace) -> list[dict[str, Any]]:
    """The timed runs, each in a fresh process (its peak RSS is its own), resumed from its checkpoint folder when
    an earlier call was interrupted. Its rows replace the rows of the same settings in the results file; rows of
    other settings stay."""
    rows = []
    if os.path.exists(args.results):
        with open(args.results) as f:
            rows = json.load(f).get("run", [])
    print(
        "| algo | agent models | n_envs | threads | steps | wall (s) | env | inference | storage | updates | "
        "evaluation | other | peak RSS (MB) | segments |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for algo, models in [(a, m) for a in args.algos.split(",") for m in args.agent_models.split(",")]:
        run_dir = run_dir_of(args, algo, models)
        cmd = [sys.executable, os.path.abspath(__file__), "_run", "--algo", algo, "--task", "spread"]
        cmd += ["--steps", str(args.steps), "--threads", str(args.threads), "--models", models]
        cmd += ["--checkpoint-dir", run_dir, "--checkpoint-freq", str(args.checkpoint_freq)]
        if args.n_envs:
            cmd += ["--n-envs", str(args.n_envs)]
        if os.path.exists(os.path.join(run_dir, "replay_buffer.pkl")):
            print(f"(resuming the run in {run_dir})", file=sys.stderr, flush=True)
        # progress goes to stderr, shown as it comes; the row is the last line of stdout
        out = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, check=False)
        if out.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed with exit code {out.returncode} (its output is above)")
        row = json.loads(out.stdout.strip().splitlines()[-1])
        rows = [r for r in rows if row_key(r) != row_key(row)] + [row]
        shutil.rmtree(run_dir, ignore_errors=True)  # the buffer of a finished run is of no further use
        s = row["split_s"]
        print(
            f"| {algo} | {'on' if row['agent_models'] else 'off'} | {row['n_envs']} | {row['threads']} | "
            f"{row['steps']:,} | {row['wall_s']:.0f} | {s.get('env', 0):.0f} | {s.get('inference', 0):.0f} | "
            f"{s.get('storage', 0):.0f} | {s.get('updates', 0):.0f} | {s.get('evaluation', 0):.0f} | "
            f"{s['other']:.0f} | {row['peak_rss_mb']:.0f} | {row.get('segments', 1)} |",
            flush=True,
        )
    return rows


# -- 3. update cost, naive vs batched ------------------------------------------------------------------------------
def update_costs(tree: str, threads: int, tasks: str, repeats: int, device: str = "cpu") -> list[dict[str, Any]]:
    """The update rounds of the library in ``tree`` (a checkout: :data:`NAIVE_REF`'s, or this one), timed by
    ``update_round_cost.py`` in a process of its own on that library."""
    env = dict(os.environ, PYTHONPATH=tree)
    out = subprocess.run(
        [sys.executable, os.path.join(HERE, "update_round_cost.py"), str(threads), tasks, str(repeats), device],
        capture_output=True,
        text=True,
        env=env,
        cwd=tree,
        check=False,
    )
    if out.returncode != 0:
        raise RuntimeError(f"update cost in {tree} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def bench_updates(args: argparse.Namespace) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        naive_tree = os.path.join(tmp, "naive")
        subprocess.run(
            ["git", "-C", ROOT, "worktree", "add", "--detach", naive_tree, args.naive_ref],
            check=True,
            capture_output=True,
        )
        try:
            naive = update_costs(naive_tree, args.threads, ",".join(TASKS), args.repeats, args.device)
        finally:
            subprocess.run(["git", "-C", ROOT, "worktree", "remove", "--force", naive_tree], check=False)
    batched = update_costs(ROOT, args.threads, ",".join(TASKS), args.repeats, args.device)
    rows = []
    print(
        "| algo | task | naive round (ms) | batched round (ms) | speedup | naive agent models (ms) | "
        "batched agent models (ms) |"
    )
    print("|---|---|---:|---:|---:|---:|---:|")
    for a, b in zip(naive, batched):
        row = {
            "algo": a["algo"],
            "task": a["task"],
            "naive_ms": a["round_ms"],
            "batched_ms": b["round_ms"],
            "naive_models_ms": a["agent_models_ms"],
            "batched_models_ms": b["agent_models_ms"],
        }
        rows.append(row)
        print(
            f"| {row['algo']} | {row['task']} | {row['naive_ms']:.1f} | {row['batched_ms']:.1f} | "
            f"{row['naive_ms'] / row['batched_ms']:.1f}x | {row['naive_models_ms']:.1f} | "
            f"{row['batched_models_ms']:.1f} |",
            flush=True,
        )
    return {
        "naive_ref": args.naive_ref,
        "threads": args.threads,
        "device": args.device,
        "repeats": args.repeats,
        "note": "one round = agent models (20 steps x 64) + critic and actor steps of all agents + targets",
        "rows": rows,
    }


# -- 4. the Rec-MADDPG floor -------------------------------------------------------------------------------------
def bench_rec_floor(args: argparse.Namespace) -> dict[str, Any]:
    import torch as th

    from sb3_marl import RecMADDPG
    from sb3_marl.common.utils import keep_freed_memory
    from sb3_marl.rec_maddpg.recurrent import StackedRecurrent

    th.set_num_threads(args.threads)
    keep_freed_memory()
    rows = []
    print("| task | floor: LSTM passes (ms) | whole round (ms) | round / floor | round, compiled (ms) | / floor |")
    print("|---|---:|---:|---:|---:|---:|")
    for task in TASKS:
        models = {}  # the default (eager) model and one with the agent-model rounds compiled, as the zoo's long runs
        for name, compiled in (("default", False), ("compiled", True)):
            model = RecMADDPG("MlpLstm", task, seed=0, device=args.device, compile_agent_models=compiled)
            model.learn(model.learning_starts)
            models[name] = model
        model = models["default"]
        batch = model._sample_batch(model.batch_size)

        def floor(model, batch=batch) -> None:
            # exactly the recurrent passes of a round, as the algorithm runs them: each critic along the episodes
            # with BPTT (nn.LSTM), the target critics' states, the updated critics' states for the actor loss
            policy = model.policy
            inputs = policy.critic_inputs_all(batch.obs, batch.actions)
            q = th.stack([critic.sequence(x)[0] for critic, x in zip(policy.critics, inputs)])
            q.sum().backward()
            StackedRecurrent(policy.critics_target).states(inputs)
            StackedRecurrent(policy.critics).states(inputs)

        parts = {"floor": floor, "round": lambda m: m.train(1, m.batch_size)}
        for warm in models.values():  # warm-up (the compiled model compiles here)
            for part in parts.values():
                part(warm)
        med = alternated_medians(models, parts, args.repeats, args.device)
        row = {
            "task": task,
            "floor_ms": med[("default", "floor")],
            "round_ms": med[("default", "round")],
            "compiled_round_ms": med[("compiled", "round")],
        }
        row["ratio"] = row["round_ms"] / row["floor_ms"]
        row["compiled_ratio"] = row["compiled_round_ms"] / row["floor_ms"]
        rows.append(row)
        print(
            f"| {task} | {row['floor_ms']:.1f} | {row['round_ms']:.1f} | {row['ratio']:.2f} | "
            f"{row['compiled_round_ms']:.1f} | {row['compiled_ratio']:.2f} |",
            flush=True,
        )
    return {
        "threads": args.threads,
        "device": args.device,
        "repeats": args.repeats,
        "batch_episodes": 256,
        "note": "medians of alternated repeats; the floor's gradients land in the critics' .grad, which train() resets",
        "rows": rows,
    }


# -- 13. the parts of an update round ------------------------------------------------------------------------------
#: the parts of ``train()`` in the order of a round (Rec-MADDPG's semantics give ``target Q`` and ``Q own action``)
ROUND_PARTS = (
    "agent models",
    "batch",
    "target actions",
    "target Q",
    "critic forward",
    "critic backward + Adam",
    "actor forward",
    "Q own action",
    "actor backward + Adam",
    "rest",
)


#: the methods of ``train()`` timed, each as a part of :data:`ROUND_PARTS`: the algorithm's, then Rec-MADDPG's
#: semantics' passes of eq 3.3 and 3.6 (MADDPG's semantics have none)
ALGORITHM_PARTS = {
    "_train_agent_models": "agent models",
    "_sample_batch": "batch",
    "_target_actions": "target actions",
    "critic_targets": "target Q",
    "critic_loss": "critic forward",
    "_critic_step": "critic backward + Adam",
    "actor_loss": "actor forward",
    "_actor_step": "actor backward + Adam",
}
SEMANTICS_PARTS = {"target_q_next": "target Q", "q_own_action": "Q own action"}


class TimedSemantics:
    """An algorithm's semantics with the methods of :data:`SEMANTICS_PARTS` timed; the rest its own."""

    def __init__(self, semantics: Any, timer: Timer) -> None:
        self.semantics = semantics
        self.timer = timer

    def __getattr__(self, name: str) -> Any:
        attribute = getattr(self.semantics, name)
        part = SEMANTICS_PARTS.get(name)
        return attribute if part is None else functools.partial(self.timer.call, part, attribute)


def round_parts_algorithm(cls: type, timer: Timer) -> type:
    """``cls`` with the methods of :data:`ALGORITHM_PARTS` reported to ``timer``, each exclusive of the parts inside
    it."""

    def timed(name: str, part: str) -> Any:
        method = getattr(cls, name)
        return lambda self, *args: timer.call(part, method, self, *args)

    methods = {name: timed(name, part) for name, part in ALGORITHM_PARTS.items()}
    return type(cls.__name__, (cls,), methods)


def bench_round_parts(args: argparse.Namespace) -> dict[str, Any]:
    if args.device != "cpu":  # a GPU's parts run asynchronously: their times would land in whichever part waits
        print(
            f"round-parts times the CPU only (--device {args.device}); the updates section times GPUs", file=sys.stderr
        )
        raise SystemExit(2)
    import torch as th

    from sb3_marl.common.utils import keep_freed_memory
    from sb3_marl.zoo.config import ALGOS

    th.set_num_threads(args.threads)
    keep_freed_memory()
    rows = []
    print("| algo | task | " + " | ".join(ROUND_PARTS) + " | round (ms) |")
    print("|---|---|" + "---:|" * (len(ROUND_PARTS) + 1))
    for algo in args.algos.split(","):
        for task in args.tasks.split(","):
            timer = Timer()
            cls = round_parts_algorithm(ALGOS[algo], timer)
            policy, n_envs, hp = thesis_settings(algo, task, agent_models=True)
            hp["compile_agent_models"] = True
            model = cls(policy, task, n_envs=n_envs, seed=0, device=args.device, **hp)
            model.semantics = TimedSemantics(model.semantics, timer)
            model.learn(model.learning_starts)
            for _ in range(3):  # warm-up (the agent-model step compiles here)
                model.train(1, model.batch_size)
            timer.seconds.clear()
            start = time.perf_counter()
            for _ in range(args.repeats):
                timer.call("rest", model.train, 1, model.batch_size)
                synchronize(args.device)
            round_ms = 1000 * (time.perf_counter() - start) / args.repeats
            parts = {name: 1000 * timer.seconds[name] / args.repeats for name in ROUND_PARTS if name in timer.seconds}
            rows.append({"algo": algo, "task": task, "parts_ms": parts, "round_ms": round_ms})
            cells = " | ".join(f"{parts[name]:.1f}" if name in parts else "-" for name in ROUND_PARTS)
            print(f"| {algo} | {task} | {cells} | {round_ms:.1f} |", flush=True)
    return {
        "threads": args.threads,
        "device": args.device,
        "repeats": args.repeats,
        "note": "exclusive ms per round of each part of train(), mean over the repeats; agent models compiled",
        "rows": rows,
    }


# -- 5. denormal floats: a trained model against a new one, with and without flushing them --------------------
def denormal_rounds(threads: int, algo: str, task: str, trained_dir: str, repeats: int, mode: str) -> dict[str, Any]:
    """The ``_denormals`` process of :func:`bench_denormals`: update rounds of the checkpoint's model and of a new one,
    alternated, ``mode`` ``"keep"`` (the algorithms' flush left out) or ``"flush"`` (their default)."""
    import torch as th

    th.set_num_threads(threads)  # before any torch work: the worker threads inherit the float mode
    import sb3_marl.maddpg.maddpg as maddpg_module

    if mode == "keep":
        maddpg_module.flush_denormals = lambda: False  # the algorithms' setting, left out
    from stable_baselines3.common.logger import configure

    from sb3_marl.common.utils import flushes_denormals, keep_freed_memory
    from sb3_marl.envs import make_vec_env
    from sb3_marl.zoo import checkpoint as ckpt
    from sb3_marl.zoo.config import ALGOS

    keep_freed_memory()
    cls = ALGOS[algo]
    policy, n_envs, hp = thesis_settings(algo, task)
    found = ckpt.latest_checkpoint(trained_dir)
    trained, _ = ckpt.load_checkpoint(cls, trained_dir, *found, make_vec_env(task, n_envs=n_envs), "cpu")
    trained.set_logger(configure(None, [""]))
    new = cls(policy, make_vec_env(task, n_envs=n_envs), seed=0, device="cpu", **hp)
    new.learn(new.learning_starts)
    times: dict[str, list[float]] = {"trained": [], "new": []}
    for model in (trained, new):
        model.train(1, model.batch_size)  # warm-up
    for _ in range(repeats):
        for name, model in (("trained", trained), ("new", new)):
            start = time.perf_counter()
            for _ in range(3):
                model.train(1, model.batch_size)
            times[name].append((time.perf_counter() - start) / 3 * 1000)
    return {"checkpoint_steps": found[0], "flushes": flushes_denormals(), "round_ms": times}


def bench_denormals(args: argparse.Namespace) -> dict[str, Any]:
    """Update rounds of the model of a checkpoint (``--trained``: a timed run's or the zoo's checkpoint folder)
    against a new model with the same settings, each process keeping denormal floats or flushing them (the
    algorithms' default). Medians of ``--repeats`` x 3 rounds, the two models alternated in one process."""
    from sb3_marl.zoo import checkpoint as ckpt

    if not args.trained or not os.path.isdir(args.trained) or ckpt.latest_checkpoint(args.trained) is None:
        raise SystemExit(
            f"denormals needs --trained DIR, a folder holding a checkpoint of a timed run or of the zoo; got "
            f"{args.trained!r}"
        )
    result: dict[str, Any] = {"algo": args.algo, "task": args.task, "threads": args.threads, "rows": []}
    print("| model | keep denormals (ms) | flush denormals (ms) |")
    print("|---|---:|---:|")
    medians: dict[str, dict[str, float]] = {}
    for mode in ("keep", "flush"):
        # one process per mode: the float mode is the process's, taken by torch's threads when they start
        cmd = [sys.executable, os.path.abspath(__file__), "_denormals", "--threads", str(args.threads)]
        cmd += ["--algo", args.algo, "--task", args.task, "--trained", args.trained, "--repeats", str(args.repeats)]
        out = subprocess.run([*cmd, "--mode", mode], stdout=subprocess.PIPE, text=True, check=True)
        measured = json.loads(out.stdout.strip().splitlines()[-1])
        result["checkpoint_steps"] = measured["checkpoint_steps"]
        result[f"{mode}_flushes"] = measured["flushes"]
        for name, times in measured["round_ms"].items():
            medians.setdefault(name, {})[mode] = float(np.median(times))
            result["rows"].append({"model": name, "mode": mode, "round_ms": times})
    for name, by_mode in medians.items():
        label = f"trained ({result['checkpoint_steps']:,} env steps)" if name == "trained" else "new"
        print(f"| {label} | {by_mode['keep']:.0f} | {by_mode['flush']:.0f} |", flush=True)
    return result


# -- 6. the compiled agent-model step (issue 20) ------------------------------------------------------------------
def bench_compile(args: argparse.Namespace) -> dict[str, Any]:
    """Eager vs compiled agent-model step, thesis settings with agent models, in this process."""
    import torch as th

    from sb3_marl.zoo.config import ALGOS

    th.set_num_threads(args.threads)
    rows = []
    print(
        "| algo | task | round, eager (ms) | compiled (ms) | agent models, eager (ms) | compiled (ms) | compile (s) |"
    )
    print("|---|---|---:|---:|---:|---:|---:|")
    for algo in args.algos.split(","):
        cls = ALGOS[algo]
        for task in args.tasks.split(","):
            policy, n_envs, hp = thesis_settings(algo, task, agent_models=True)
            models, compile_s = {}, 0.0
            for compiled in (False, True):
                hp["compile_agent_models"] = compiled
                model = cls(policy, task, n_envs=n_envs, seed=0, device=args.device, **hp)
                model.learn(model.learning_starts - model.n_envs)  # stops just before the first update round
                start = time.perf_counter()
                model.train(1, model.batch_size)  # the first round compiles
                if compiled:
                    compile_s = time.perf_counter() - start
                    if model._compile_fallback is not None:  # e.g. on a GPU: the "compiled" column runs eagerly
                        print(f"({cls.__name__} {task}: {model._compile_fallback})")
                models[compiled] = model
            parts = {"round": lambda m: m.train(1, m.batch_size), "models": lambda m: m._train_agent_models()}
            med = alternated_medians(models, parts, args.repeats, args.device)
            row = {
                "algo": cls.__name__,
                "task": task,
                "eager_round_ms": med[(False, "round")],
                "compiled_round_ms": med[(True, "round")],
                "eager_models_ms": med[(False, "models")],
                "compiled_models_ms": med[(True, "models")],
                "compile_s": compile_s,
            }
            rows.append(row)
            print(
                f"| {row['algo']} | {task} | {row['eager_round_ms']:.1f} | {row['compiled_round_ms']:.1f} | "
                f"{row['eager_models_ms']:.1f} | {row['compiled_models_ms']:.1f} | {compile_s:.1f} |",
                flush=True,
            )
    note = "medians of alternated rounds; agent models = one round of model_gradient_steps (20) steps of 64"
    return {"threads": args.threads, "device": args.device, "repeats": args.repeats, "note": note, "rows": rows}


# -- 7. recurrent actors (issue 22): their cost beside Rec-MADDPG's ---------------------------------------------
def bench_recurrent_actor(args: argparse.Namespace) -> dict[str, Any]:
    """Rec-MADDPG with MLP and with recurrent actors, thesis settings with agent models, in this process: ms per
    update round and per exploration step of the collection (all env copies), alternated, medians."""
    import torch as th

    from sb3_marl import RecMADDPG

    th.set_num_threads(args.threads)
    rows = []
    print("| task | round, MLP actors (ms) | recurrent actors (ms) | ratio | act, MLP (ms) | recurrent (ms) |")
    print("|---|---:|---:|---:|---:|---:|")
    for task in args.tasks.split(","):
        policy, n_envs, hp = thesis_settings("rec_maddpg", task, agent_models=True)
        models = {}
        for recurrent in (False, True):
            kwargs = {**hp, "policy_kwargs": {**hp.get("policy_kwargs", {}), "recurrent_actor": recurrent}}
            model = RecMADDPG(policy, task, n_envs=n_envs, seed=0, device=args.device, **kwargs)
            model.learn(model.learning_starts)
            model.train(1, model.batch_size)  # warm-up
            models[recurrent] = model

        def act(m) -> None:  # 25 exploration steps of all copies (an episode's worth)
            for _ in range(25):
                m._sample_action(0, None, m.n_envs)

        parts = {"round": lambda m: m.train(1, m.batch_size), "act": act}
        med = alternated_medians(models, parts, args.repeats, args.device)
        for recurrent in models:
            med[(recurrent, "act")] /= 25
        row = {
            "task": task,
            "n_envs": n_envs,
            "mlp_round_ms": med[(False, "round")],
            "recurrent_round_ms": med[(True, "round")],
            "mlp_act_ms": med[(False, "act")],
            "recurrent_act_ms": med[(True, "act")],
        }
        row["round_ratio"] = row["recurrent_round_ms"] / row["mlp_round_ms"]
        rows.append(row)
        print(
            f"| {task} | {row['mlp_round_ms']:.1f} | {row['recurrent_round_ms']:.1f} | {row['round_ratio']:.2f} | "
            f"{row['mlp_act_ms']:.2f} | {row['recurrent_act_ms']:.2f} |",
            flush=True,
        )
    note = "medians of alternated rounds (256 episodes, agent models on); act = one exploration step of all copies"
    return {"threads": args.threads, "device": args.device, "repeats": args.repeats, "note": note, "rows": rows}


# -- 8. drawing batches (issue 23): the views built where the model is ------------------------------------------
def bench_sampling(args: argparse.Namespace) -> dict[str, Any]:
    """ms per batch drawn from the replay (MADDPG: 1024 transitions; Rec-MADDPG: 256 episodes; both: a round's 20
    agent-model batches of 64) and per update round, spread with obs noise 0.6 and agent models, thesis settings."""
    import torch as th

    from sb3_marl.zoo.config import ALGOS

    th.set_num_threads(args.threads)
    rows = []
    print("| algo | main batch (ms) | 20 agent-model batches (ms) | update round (ms) |")
    print("|---|---:|---:|---:|")
    models = {}
    for cls in (ALGOS["maddpg"], ALGOS["rec_maddpg"]):
        policy = next(iter(cls.policy_aliases))
        model = cls(policy, "spread", seed=0, use_agent_models=True, other_obs_sigma=0.6, device=args.device)
        model.learn(model.learning_starts)
        models[cls.__name__] = model
    parts = {
        "main_ms": lambda m: m._sample_batch(m.batch_size),  # 1024 transitions / 256 episodes
        "models_ms": lambda m: m._sample_model_batches(),  # the round's 20 batches of 64
        "round_ms": lambda m: m.train(1, m.batch_size),
    }
    for model in models.values():  # warm-up
        for part in parts.values():
            part(model)
    med = alternated_medians(models, parts, max(args.repeats, 3), args.device)
    for algo in models:
        row: dict[str, Any] = {"algo": algo, **{key: med[(algo, key)] for key in parts}}
        rows.append(row)
        print(f"| {row['algo']} | {row['main_ms']:.2f} | {row['models_ms']:.2f} | {row['round_ms']:.1f} |", flush=True)
    return {"threads": args.threads, "device": args.device, "repeats": args.repeats, "rows": rows}


# -- 9. the MADDPG round against its arithmetic floor (issue 20) ---------------------------------------------------
def bench_floor(args: argparse.Namespace) -> dict[str, Any]:
    """MADDPG rounds (thesis settings, agent models) against ``FLOPs / matmul rate``, eager and compiled; the
    ``th.mm`` of the rate timed in turn with the rounds, so that a slower phase of a noisy machine falls on both."""
    import torch as th
    from torch.utils.flop_counter import FlopCounterMode

    from sb3_marl import MADDPG
    from sb3_marl.common.utils import flush_denormals, keep_freed_memory

    th.set_num_threads(args.threads)
    # the models' CPU settings before the first large torch operation starts torch's worker threads
    flush_denormals()
    keep_freed_memory()
    size = 2048  # the th.mm whose rate the floor assumes
    a, b = th.randn(size, size, device=args.device), th.randn(size, size, device=args.device)
    print(f"{args.threads} thread(s)")
    print("| task | GFLOP a round | th.mm GFLOP/s | floor (ms) | eager (ms) | / floor | compiled (ms) | / floor |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    rows = []
    for task in args.tasks.split(","):
        policy, n_envs, hp = thesis_settings("maddpg", task, agent_models=True)
        models = {}
        for compiled in (False, True):
            model = MADDPG(policy, task, n_envs=n_envs, seed=0, device=args.device, compile_agent_models=compiled, **hp)
            model.learn(model.learning_starts)
            model.train(1, model.batch_size)  # warm-up (the compiled model compiles here)
            models[compiled] = model
        with FlopCounterMode(display=False) as counter:
            models[False].train(1, models[False].batch_size)
        gflop = counter.get_total_flops() / 1e9
        timed = {key: (lambda m=m: m.train(1, m.batch_size)) for key, m in models.items()}
        timed["mm"] = lambda: th.mm(a, b)
        med = alternated_medians(timed, {"run": lambda part: part()}, args.repeats, args.device)
        rate = 2 * size**3 / med[("mm", "run")] / 1e6  # GFLOP/s (med in ms)
        floor_ms = gflop / rate * 1000
        row = {
            "task": task,
            "gflop_per_round": gflop,
            "matmul_gflops": rate,
            "floor_ms": floor_ms,
            "eager_round_ms": med[(False, "run")],
            "compiled_round_ms": med[(True, "run")],
        }
        row["eager_ratio"] = row["eager_round_ms"] / floor_ms
        row["compiled_ratio"] = row["compiled_round_ms"] / floor_ms
        rows.append(row)
        print(
            f"| {task} | {gflop:.3f} | {rate:.1f} | {floor_ms:.1f} | {row['eager_round_ms']:.1f} | "
            f"{row['eager_ratio']:.1f}x | {row['compiled_round_ms']:.1f} | {row['compiled_ratio']:.1f}x |",
            flush=True,
        )
    note = (
        "matrix-product FLOPs of one eager round (torch.utils.flop_counter) over the 2048^3 th.mm rate; medians of "
        "eager rounds, compiled rounds and th.mm timed in turn"
    )
    return {"threads": args.threads, "device": args.device, "repeats": args.repeats, "note": note, "rows": rows}


# -- 10. torch threads: 1 against 2 (issue 20: the defaults chosen by measurement) --------------------------------
def bench_threads(args: argparse.Namespace) -> dict[str, Any]:
    """Update rounds and training chunks at 1 and 2 torch threads, alternated in one process."""
    import torch as th

    from sb3_marl.common.utils import flush_denormals, keep_freed_memory
    from sb3_marl.zoo.config import ALGOS

    flush_denormals()  # before torch starts its worker threads: they inherit the float mode
    keep_freed_memory()
    chunk = 3_200  # env steps: 100 vector steps of the 32 copies, 32 update rounds
    print(f"| algo | task | round, 1 thread (ms) | 2 threads (ms) | {chunk:,} env steps, 1 thread (s) | 2 (s) |")
    print("|---|---|---:|---:|---:|---:|")
    rows = []
    for algo in args.algos.split(","):
        cls = ALGOS[algo]
        for task in args.tasks.split(","):
            policy, n_envs, hp = thesis_settings(algo, task, agent_models=True)
            hp["compile_agent_models"] = worth_compiling(1_500_000)  # as the zoo runs the thesis's 1.5M steps
            th.set_num_threads(1)
            model = cls(policy, task, n_envs=n_envs, seed=0, device=args.device, **hp)
            model.learn(model.learning_starts + chunk)
            times: dict[tuple[int, str], list[float]] = {}
            for _ in range(args.repeats):
                for threads in (1, 2):
                    th.set_num_threads(threads)
                    for name, part in (
                        ("round", lambda m=model: m.train(1, m.batch_size)),
                        ("chunk", lambda m=model: m.learn(chunk, reset_num_timesteps=False)),
                    ):
                        start = time.perf_counter()
                        part()
                        times.setdefault((threads, name), []).append(time.perf_counter() - start)
            med = {key: float(np.median(v)) for key, v in times.items()}
            row = {
                "algo": cls.__name__,
                "task": task,
                "round_ms": {t: 1000 * med[(t, "round")] for t in (1, 2)},
                "chunk_s": {t: med[(t, "chunk")] for t in (1, 2)},
            }
            rows.append(row)
            print(
                f"| {row['algo']} | {task} | {row['round_ms'][1]:.1f} | {row['round_ms'][2]:.1f} | "
                f"{row['chunk_s'][1]:.2f} | {row['chunk_s'][2]:.2f} |",
                flush=True,
            )
    note = f"medians of alternated repeats; a chunk is learn({chunk}) continuing the run"
    return {"device": args.device, "repeats": args.repeats, "chunk_env_steps": chunk, "note": note, "rows": rows}


# -- 11. narrow output layers as transposed products ------------------------------------------------------------
#: (members, rows, inputs, outputs) of the narrow layers: the critics' Q and the actors' logits of the peer
#: benchmark (batch 1024, 2 agents) and of spread (3 agents), spread's agent models on a batch (the target actions)
#: and on an agent-model batch, Rec-MADDPG's branched heads
NARROW_SHAPES = (
    (2, 1024, 64, 1),
    (2, 1024, 64, 5),
    (3, 1024, 64, 1),
    (3, 1024, 64, 10),
    (6, 1024, 64, 10),
    (6, 64, 64, 10),
    (3, 6400, 64, 1),
)


def bench_narrow(args: argparse.Namespace) -> dict[str, Any]:
    """The narrow layers' transposed products against ``th.baddbmm``, per layer and per update round."""
    import torch as th
    from peers import make_ours

    from sb3_marl.common import stacked
    from sb3_marl.zoo.config import ALGOS

    th.set_num_threads(args.threads)
    repeats = max(args.repeats, 3)
    narrow_max = stacked.NARROW_OUTPUT_MAX
    th.manual_seed(0)
    layer_rows = []
    print("| members, rows, in, out | forward: baddbmm (ms) | affine (ms) | fwd + bwd: baddbmm (ms) | affine (ms) |")
    print("|---|---:|---:|---:|---:|")
    for shape in NARROW_SHAPES:
        g, n, k, m = shape
        x = th.randn(g, n, k, requires_grad=True)
        weight = th.randn(g, k, m, requires_grad=True)
        bias = th.randn(g, m, requires_grad=True)
        grad_out = th.randn(g, n, m)

        def forward(fn, x=x, weight=weight, bias=bias) -> None:
            with th.no_grad():
                fn(x, weight, bias)

        def both(fn, x=x, weight=weight, bias=bias, grad_out=grad_out) -> None:
            th.autograd.grad(fn(x, weight, bias), [x, weight, bias], grad_out)

        fns = {"baddbmm": lambda x, w, b: th.baddbmm(b.unsqueeze(1), x, w), "affine": stacked.affine}
        parts = {
            "forward": lambda fn: [forward(fn) for _ in range(20)],
            "both": lambda fn: [both(fn) for _ in range(20)],
        }
        for fn in fns.values():  # warm-up
            for part in parts.values():
                part(fn)
        med = alternated_medians(fns, parts, 5 * repeats, "cpu")
        row = {"shape": list(shape), **{f"{p}_{f}_ms": med[(f, p)] / 20 for f in fns for p in parts}}
        layer_rows.append(row)
        print(
            f"| {g}, {n}, {k}, {m} | {row['forward_baddbmm_ms']:.3f} | {row['forward_affine_ms']:.3f} "
            f"| {row['both_baddbmm_ms']:.3f} | {row['both_affine_ms']:.3f} |",
            flush=True,
        )

    models: dict[str, Any] = {}
    peer = make_ours(0)
    peer.learn(peer.learning_starts + 100)
    models["MADDPG, peer settings (speaker_listener)"] = peer
    for label, algo in (("MADDPG", "maddpg"), ("Rec-MADDPG", "rec_maddpg")):
        cls = ALGOS[algo]
        model = cls(
            next(iter(cls.policy_aliases)),
            "spread",
            seed=0,
            use_agent_models=True,
            compile_agent_models=False,
            device="cpu",
        )
        model.learn(model.learning_starts)
        models[f"{label}, thesis settings (spread)"] = model
    round_rows = []
    print()
    print("| model | round, baddbmm (ms) | round, affine (ms) | speed-up |")
    print("|---|---:|---:|---:|")
    try:
        for label, model in models.items():
            variants = {"baddbmm": 0, "affine": narrow_max}

            def one_round(width: int, model=model) -> None:
                stacked.NARROW_OUTPUT_MAX = width
                model.train(1, model.batch_size)

            for width in variants.values():
                one_round(width)
            med = alternated_medians(variants, {"round": one_round}, repeats, "cpu")
            row = {"model": label, **{f"round_{v}_ms": med[(v, "round")] for v in variants}}
            round_rows.append(row)
            print(
                f"| {label} | {row['round_baddbmm_ms']:.1f} | {row['round_affine_ms']:.1f} "
                f"| {row['round_baddbmm_ms'] / row['round_affine_ms']:.2f}x |",
                flush=True,
            )
    finally:
        stacked.NARROW_OUTPUT_MAX = narrow_max
    for model in models.values():
        model.env.close()
    return {"threads": args.threads, "repeats": repeats, "layers": layer_rows, "rounds": round_rows}


# -- 12. how the cost grows with the number of agents (issue 55) ---------------------------------------------------
def scaling_exponent(ns: list[int], values: list[float]) -> float:
    """The least-squares slope of ``log(value)`` against ``log(N)``: ``value ~ N ** slope``."""
    return float(np.polyfit(np.log(ns), np.log(values), 1)[0])


def bench_scaling(args: argparse.Namespace) -> dict[str, Any]:
    """Both algorithms at the thesis settings (the ``spread`` entry of the zoo's YAML, agent models on) on mpe2's
    ``simple_spread`` with ``N`` agents (and ``N`` landmarks), on the batched simulator: the matrix-product FLOPs
    of one update round, its median time, and the env steps/s of ``learn()`` over ``--learn-rounds`` update
    rounds after ``learning_starts`` (collection, storage and updates; no evaluation). The agent-model rounds are
    compiled, as in the zoo's long runs."""
    import torch as th
    from torch.utils.flop_counter import FlopCounterMode

    from sb3_marl.common.utils import flush_denormals, keep_freed_memory
    from sb3_marl.envs import make_vec_env
    from sb3_marl.envs.registry import mpe2_task
    from sb3_marl.zoo.config import ALGOS

    th.set_num_threads(args.threads)
    flush_denormals()
    keep_freed_memory()
    task = mpe2_task("simple_spread")
    ns = [int(n) for n in args.agents.split(",")]
    print(f"{task}, {args.threads} thread(s)")
    print("| algo | N | critic input | GFLOP a round | round (ms) | learn() env steps/s |")
    print("|---|---:|---:|---:|---:|---:|")
    rows = []
    for algo in args.algos.split(","):
        for n in ns:
            policy, n_envs, hp = thesis_settings(algo, "spread", agent_models=True)
            env = make_vec_env(task, n_envs=n_envs, seed=0, N=n)
            model = ALGOS[algo](policy, env, seed=0, device=args.device, compile_agent_models=True, **hp)
            with warnings.catch_warnings():  # "no update will be made": this fills the buffer only
                warnings.simplefilter("ignore", UserWarning)
                model.learn(model.learning_starts)
            model.train(1, model.batch_size)  # warm-up (the agent-model rounds compile here)
            with FlopCounterMode(display=False) as counter:
                model.train(1, model.batch_size)
            med = alternated_medians(
                {n: model}, {"round": lambda m: m.train(1, m.batch_size)}, args.repeats, args.device
            )
            steps = args.learn_rounds * model.train_freq.frequency
            start = time.perf_counter()
            model.learn(steps, reset_num_timesteps=False)
            rate = steps / (time.perf_counter() - start)
            row = {
                "algo": algo,
                "n_agents": n,
                "critic_input": int(model.policy.critic_input_dim(0)),
                "gflop_per_round": counter.get_total_flops() / 1e9,
                "round_ms": med[(n, "round")],
                "learn_steps_per_s": rate,
            }
            rows.append(row)
            print(
                f"| {algo} | {n} | {row['critic_input']} | {row['gflop_per_round']:.3f} | {row['round_ms']:.1f} | "
                f"{rate:,.0f} |",
                flush=True,
            )
            env.close()
        algo_rows = [r for r in rows if r["algo"] == algo]
        for key in ("gflop_per_round", "round_ms"):
            slope = scaling_exponent([r["n_agents"] for r in algo_rows], [r[key] for r in algo_rows])
            print(f"{algo}: {key} ~ N^{slope:.2f}")
    exponents = {
        algo: {
            key: scaling_exponent(
                [r["n_agents"] for r in rows if r["algo"] == algo], [r[key] for r in rows if r["algo"] == algo]
            )
            for key in ("gflop_per_round", "round_ms", "learn_steps_per_s")
        }
        for algo in args.algos.split(",")
    }
    note = (
        f"{task} (N agents, N landmarks) on the batched simulator; thesis settings of the zoo's spread entry, agent "
        "models on and compiled; FLOPs of one round by torch.utils.flop_counter; round: median of --repeats; learn: "
        "env steps/s of learn() over --learn-rounds rounds after learning_starts, no evaluation; exponents: "
        "least-squares slopes of log(value) against log(N)"
    )
    return {
        "task": task,
        "threads": args.threads,
        "device": args.device,
        "repeats": args.repeats,
        "learn_rounds": args.learn_rounds,
        "note": note,
        "rows": rows,
        "exponents": exponents,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("what", choices=[*SECTIONS, "all", "_run", "_denormals"])
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument(
        "--device", default="cpu", help="torch device of updates, rec-floor, compile, recurrent-actor (e.g. cuda)"
    )
    parser.add_argument("--seconds", type=float, default=1.5, help="seconds per env measurement")
    parser.add_argument("--steps", type=int, default=1_500_000, help="env steps of each timed run")
    parser.add_argument("--n-envs", type=int, default=None, help="env copies of the timed runs (default: YAML's)")
    parser.add_argument("--algos", default="maddpg", help="algorithms of the timed runs and of compile")
    parser.add_argument("--tasks", default=",".join(TASKS), help="tasks of compile and recurrent-actor")
    parser.add_argument("--agent-models", default="off,on", help="agent models in the timed runs (off, on)")
    parser.add_argument("--repeats", type=int, default=10, help="update rounds per timing")
    parser.add_argument("--agents", default="3,6,12", help="scaling: the numbers of agents N of simple_spread")
    parser.add_argument("--learn-rounds", type=int, default=20, help="scaling: update rounds of the timed learn()")
    parser.add_argument("--naive-ref", default=NAIVE_REF, help="git commit of the naive (per-agent) networks")
    parser.add_argument("--results", default=RESULT_FILE, help="JSON file the sections are written to")
    parser.add_argument(
        "--checkpoint-dir",
        default=os.path.join(RESULTS, "run_checkpoints"),
        help="folder of the timed runs' checkpoints (rerunning the same command resumes an interrupted run)",
    )
    parser.add_argument(
        "--checkpoint-freq", type=int, default=250_000, help="env steps between checkpoints of a timed run (0: none)"
    )
    parser.add_argument("--trained", default=None, help="denormals: checkpoint folder of the trained model")
    # internal: one timed run in this process (--algo and --task also name the denormals section's model)
    parser.add_argument("--algo", default="maddpg")
    parser.add_argument("--task", default="spread")
    parser.add_argument("--models", default="on")
    parser.add_argument("--mode", default="flush", choices=["keep", "flush"])  # internal: _denormals
    args = parser.parse_args(argv)
    if args.what == "_denormals":
        row = denormal_rounds(args.threads, args.algo, args.task, args.trained, args.repeats, args.mode)
        print(json.dumps(row))
        return 0
    if args.what == "_run":
        row = one_run(
            args.algo,
            args.task,
            args.steps,
            args.n_envs,
            args.models == "on",
            args.threads,
            run_dir=args.checkpoint_dir,
            checkpoint_freq=args.checkpoint_freq,
        )
        print(json.dumps(row))
        return 0
    print(f"machine: {machine()}")
    sections = {"env": bench_env, "run": bench_run, "updates": bench_updates, "rec-floor": bench_rec_floor}
    sections["denormals"] = bench_denormals
    sections["compile"] = bench_compile
    sections["recurrent-actor"] = bench_recurrent_actor
    sections["sampling"] = bench_sampling
    sections["floor"] = bench_floor
    sections["threads"] = bench_threads
    sections["narrow"] = bench_narrow
    sections["scaling"] = bench_scaling
    sections["round-parts"] = bench_round_parts
    for name, fn in sections.items():
        if args.what == name or (args.what == "all" and name not in NOT_IN_ALL):
            print(f"\n## {name}")
            save_section(name, fn(args), args.results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
