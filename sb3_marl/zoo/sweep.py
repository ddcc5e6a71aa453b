"""Run a grid of zoo runs: ``python -m sb3_marl.zoo.sweep --tasks speaker_listener --algos maddpg,rec_maddpg``.

As in the thesis (§4.2), noise kinds vary one at a time: the cells are one no-noise cell, one cell per
``--other-obs-sigma`` level and one per ``--other-act-tau`` level (their union, not their product), for every
task, algorithm and seed. Each cell is a normal zoo run named after its parameters
(``<log-folder>/<algo>/<task>_<noise>_s<seed>``) that can be inspected, resumed or rendered on its own. Any
other flag is passed to every zoo run (e.g. ``-n 300000 --eval-freq 5000``).

``--thesis-code-compat`` adds an axis of the thesis code's items (docs/deviations.md): selections separated by
``;``, each a name or comma-separated names (``--thesis-code-compat "tasks;noise;noise,algorithm"``; in a grid
file a list of selections, ``[[tasks], [noise], [noise, algorithm]]``). Each cell then runs with
``-params thesis_code_compat:<selection>`` and is named ``<task>_<noise>_code-<names joined by +>_s<seed>``
(``code-all`` for ``true``); ``sweep_results.csv`` records the selection.

``--combine-noise`` (grid key ``combine_noise: true``) pairs the levels instead: a cell for every obs sigma with every
action tau, both noises at once (the thesis's future work; named ``<task>_obs<sigma>+act<tau>_s<seed>``, its noise
kind ``obs+act<tau>`` and its level the sigma, so that a report plots success against sigma at each tau).

``--skip-no-noise`` leaves out the no-noise cell. A ``--grid`` YAML file may hold
``groups:``, a list of grids run one after the other in that order (a campaign ordered by what its cells
decide); within a grid, runs go seed by seed, so a sweep stopped part-way holds whole seeds of every cell.
Several sweeps may share one log folder: ``sweep_results.csv`` keeps the rows of runs that the current sweep does
not include.

``--env-backend batched|mpe2`` is the zoo's ``--backend`` (env simulation) for every run.
``--backend ray [--address ...]`` runs one Ray task per run (``pip install 'sb3-marl[ray]'``); the log folder
must then be storage that every node sees. Rerunning the same sweep skips finished runs and resumes interrupted
ones; a failing run is recorded with its error and the others go on. ``<log-folder>/sweep_results.csv`` (one row
per run) is rewritten atomically after every run.
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import yaml

from sb3_marl.common.thesis_code_items import select_items, selection_label
from sb3_marl.zoo.cli import ALGO_NAMES, BACKENDS, task_problem
from sb3_marl.zoo.common import RUN_FILE, UserError, import_gym_packages, task_folder_name
from sb3_marl.zoo.run_lock import describe, holder_of

RESULTS_FILE = "sweep_results.csv"
#: the noise kind of a cell with both noises: ``obs+act<tau>`` (its level the obs sigma)
COMBINED = "obs+act"
COLUMNS = (
    "task",
    "algo",
    "noise_kind",
    "noise_level",
    "seed",
    "thesis_code_compat",
    "run_dir",
    "status",
    "final_success",
    "final_return",
    "wall_time",
    "updates",
    "error",
)


@dataclass
class Cell:
    """One run of the grid."""

    task: str
    algo: str
    #: "none", "obs" (other_obs_sigma), "act" (other_act_tau) or "obs+act<tau>" (both: the sigma is the level, the
    #: tau fixed in the kind, so that a report plots success against sigma at each tau)
    noise_kind: str
    noise_level: float
    seed: int
    #: the selection of the thesis code's items the run gets as ``thesis_code_compat``; None: the grid's default
    code_items: list[str] | bool | None = None
    results: dict[str, Any] = field(default_factory=dict)

    @property
    def compat_label(self) -> str:
        """The selection in the run's name and the results table (``""`` when the cell has none)."""
        return "" if self.code_items is None else selection_label(self.code_items)

    @property
    def name(self) -> str:
        noise = "none" if self.noise_kind == "none" else f"{self.noise_kind}{self.noise_level:g}"
        if self.noise_kind.startswith(COMBINED):  # obs0.4+act5
            noise = f"obs{self.noise_level:g}+act{self.noise_kind.removeprefix(COMBINED)}"
        code = f"_code-{self.compat_label}" if self.compat_label else ""
        return f"{task_folder_name(self.task)}_{noise}{code}_s{self.seed}"

    def run_dir(self, log_folder: str) -> str:
        return os.path.join(log_folder, self.algo, self.name)

    def zoo_args(self) -> list[str]:
        args = ["--task", self.task, "--algo", self.algo, "--seed", str(self.seed)]
        if self.noise_kind == "obs":
            args += ["--other-obs-sigma", str(self.noise_level)]
        elif self.noise_kind == "act":
            args += ["--other-act-tau", str(self.noise_level)]
        elif self.noise_kind.startswith(COMBINED):
            args += [
                "--other-obs-sigma",
                str(self.noise_level),
                "--other-act-tau",
                self.noise_kind.removeprefix(COMBINED),
            ]
        if self.code_items is not None:
            value = yaml.safe_dump(self.code_items, default_flow_style=True).strip().removesuffix("\n...")
            args += ["-params", f"thesis_code_compat:{value}"]
        return args


def parse_list(text: str | None, cast: type, flag: str, parser: argparse.ArgumentParser) -> list:
    if not text:
        return []
    try:
        return [cast(x) for x in text.split(",") if x.strip()]
    except ValueError:
        parser.error(f"{flag} must be a comma-separated list of {cast.__name__}s, got {text!r}")


def grid(
    tasks: list[str],
    algos: list[str],
    seeds: list[int],
    sigmas: list[float],
    taus: list[float],
    no_noise: bool = True,
    compat: list[Any] | None = None,
    combine: bool = False,
) -> list[Cell]:
    """The union of a no-noise cell (unless ``no_noise`` is False), the obs-noise levels and the action-noise
    levels (with ``combine``: every pair of them, both noises at once), per task, algo, selection of the thesis
    code's items (``compat``; none: the default) and seed, seed by seed (all cells of seed 0 first)."""
    noises = [("none", 0.0)] if no_noise else []
    if combine:
        noises += [(f"{COMBINED}{t:g}", s) for t in taus for s in sigmas if s > 0]
    else:
        noises += [("obs", s) for s in sigmas if s > 0] + [("act", t) for t in taus]
    return [
        Cell(t, a, kind, level, s, code_items=c)
        for s in seeds
        for t in tasks
        for kind, level in noises
        for c in (compat or [None])
        for a in algos
    ]


def final_figures(run_dir: str) -> tuple[float, float]:
    """Success rate and mean return of the last evaluation of a run (NaN when it has none)."""
    path = os.path.join(run_dir, "evaluations.npz")
    if not os.path.exists(path):
        return float("nan"), float("nan")
    with np.load(path) as data:
        if len(data["timesteps"]) == 0:
            return float("nan"), float("nan")
        return float(data["successes"][-1].mean()), float(data["results"][-1].mean())


def run_updates(run_dir: str) -> int | None:
    """The update rounds a finished run made (``run.yml``'s ``n_updates``; None for runs that predate it)."""
    try:
        with open(os.path.join(run_dir, RUN_FILE)) as f:
            value = (yaml.safe_load(f) or {}).get("n_updates")
    except (OSError, yaml.YAMLError):
        return None
    return None if value is None else int(value)


def run_status(run_dir: str) -> str:
    """``finished``, ``interrupted`` (a folder to resume) or ``new``."""
    run_file = os.path.join(run_dir, RUN_FILE)
    if not os.path.exists(run_file):
        return "new"
    with open(run_file) as f:
        return "finished" if (yaml.safe_load(f) or {}).get("finished") else "interrupted"


def run_cell(cell: Cell, log_folder: str, passthrough: list[str], threads: int) -> Cell:
    """Run (or resume, or skip) one cell as its own zoo process and record its outcome."""
    run_dir = cell.run_dir(log_folder)
    status = run_status(run_dir)
    start = time.time()
    if status == "finished":
        cell.results.update(status="skipped (finished)")
    else:
        if status == "interrupted":
            cmd = ["--resume", run_dir]
        else:
            cmd = [*cell.zoo_args(), "--run-name", cell.name, "-f", log_folder, *passthrough]
        proc = subprocess.run(
            [sys.executable, "-m", "sb3_marl.zoo", *cmd, "--threads", str(threads), "-v", "0"],
            capture_output=True,
            text=True,
        )
        if proc.returncode == 0:
            cell.results.update(status="finished")
        else:
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
            cell.results.update(status=f"failed (exit {proc.returncode})", error=" | ".join(tail))
    success, ret = final_figures(run_dir)
    cell.results.update(run_dir=run_dir, final_success=success, final_return=ret, wall_time=time.time() - start)
    cell.results["updates"] = run_updates(run_dir)
    return cell


def read_results(path: str) -> list[dict[str, str]]:
    """The rows of a results table (none when it does not exist or cannot be read)."""
    try:
        with open(path, newline="") as f:
            return [row for row in csv.DictReader(f) if row.get("run_dir")]
    except (OSError, csv.Error, UnicodeDecodeError):
        return []


def write_results(cells: list[Cell], path: str, kept: list[dict[str, str]] | None = None) -> None:
    """One row per cell, after the ``kept`` rows of runs that are not among the cells; a cell not run yet keeps
    its ``kept`` row, if it has one."""
    old = {(row.get("algo", ""), os.path.basename(os.path.normpath(row["run_dir"]))): row for row in kept or []}
    rows = []
    for cell in cells:
        row = {k: v for k, v in asdict(cell).items() if k in COLUMNS}
        row["thesis_code_compat"] = cell.compat_label
        row.update({k: cell.results.get(k, "") for k in COLUMNS if k not in row})
        previous = old.pop((cell.algo, cell.name), None)
        rows.append(previous if previous is not None and not cell.results else row)
    tmp = f"{path}.tmp"
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows([*old.values(), *rows])
    os.replace(tmp, path)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m sb3_marl.zoo.sweep", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--grid", default=None, metavar="FILE", help="YAML grid (its keys replace the flags)")
    parser.add_argument(
        "--tasks", default="speaker_listener", help="comma-separated tasks (own ones too: a name or 'module:function')"
    )
    parser.add_argument(
        "--gym-packages",
        nargs="+",
        default=[],
        metavar="MODULE",
        help="modules imported first, in the sweep and in every run (e.g. ones that register own tasks)",
    )
    parser.add_argument("--algos", default="maddpg,rec_maddpg", help=f"of {', '.join(ALGO_NAMES)}")
    seeds = parser.add_mutually_exclusive_group()
    seeds.add_argument("--seeds", default=None, help="comma-separated seeds, e.g. 0,1,2")
    seeds.add_argument("--n-seeds", type=int, default=None, help="seeds 0..N-1")
    parser.add_argument("--other-obs-sigma", default="", help="obs-noise levels, e.g. 0.2,0.4")
    parser.add_argument("--other-act-tau", default="", help="action-noise levels, e.g. 2,5")
    parser.add_argument(
        "--thesis-code-compat",
        default=None,
        help="selections of the thesis code's items, separated by ';' (e.g. 'tasks;noise,algorithm;true')",
    )
    parser.add_argument(
        "--combine-noise",
        action="store_true",
        help="both noises at once: a cell for every pair of --other-obs-sigma and --other-act-tau levels (instead "
        "of one kind at a time)",
    )
    parser.add_argument("--skip-no-noise", action="store_true", help="leave out the no-noise cell")
    parser.add_argument("-f", "--log-folder", default=os.path.join("logs", "sweep"))
    parser.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 1)))
    parser.add_argument("--backend", default="local", choices=("local", "ray"), help="local process pool or Ray")
    parser.add_argument("--address", default=None, help="Ray cluster address (default: a local Ray)")
    parser.add_argument(
        "--gpus-per-run",
        type=float,
        default=0.0,
        help="GPUs each run takes (fractions share one GPU; Ray's num_gpus); > 0 runs them with --device cuda",
    )
    parser.add_argument(
        "--env-backend",
        default=None,
        choices=BACKENDS,
        help="env simulation of every run (the zoo's --backend; default: the zoo's, auto)",
    )
    return parser


def local_gpu_workers(gpus_per_run: float, parser: argparse.ArgumentParser) -> int:
    """How many runs of ``gpus_per_run`` GPUs the local machine holds at once (an error when it has no GPU)."""
    import torch as th

    count = th.cuda.device_count() if th.cuda.is_available() else 0
    if count == 0:
        parser.error(f"--gpus-per-run {gpus_per_run:g}: this machine has no CUDA device")
    workers = max(1, int(count / gpus_per_run))
    print(f"{count} GPU(s), {gpus_per_run:g} per run: at most {workers} run(s) at a time")
    return workers


def run_local(cells: list[Cell], args: argparse.Namespace, passthrough: list[str], threads: int, on_done) -> None:
    with ThreadPoolExecutor(max_workers=args.workers) as pool:
        futures = [pool.submit(run_cell, c, args.log_folder, passthrough, threads) for c in cells]
        for future in as_completed(futures):
            on_done(future.result())


def run_ray(cells: list[Cell], args: argparse.Namespace, passthrough: list[str], threads: int, on_done) -> None:
    """One Ray task per run; ``--log-folder`` must be storage that every node sees."""
    try:
        import ray
    except ImportError:
        raise SystemExit("error: --backend ray needs ray: pip install 'sb3-marl[ray]'") from None
    if args.address:
        ray.init(address=args.address, log_to_driver=False)
    else:
        ray.init(num_cpus=args.workers * threads, include_dashboard=False, log_to_driver=False)
    try:
        # Ray hides the GPUs from a task that asks for none: num_gpus makes them visible to the run
        remote = ray.remote(num_cpus=threads, num_gpus=args.gpus_per_run)(run_cell)
        pending = {remote.remote(c, args.log_folder, passthrough, threads): i for i, c in enumerate(cells)}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            index = pending.pop(done[0])
            cells[index] = ray.get(done[0])  # the task's copy carries the results
            on_done(cells[index])
    finally:
        ray.shutdown()


GRID_KEYS = (
    "tasks",
    "algos",
    "seeds",
    "n_seeds",
    "other_obs_sigma",
    "other_act_tau",
    "thesis_code_compat",
    "combine_noise",
    "skip_no_noise",
)


def grid_from_file(path: str, parser: argparse.ArgumentParser) -> dict[str, Any]:
    """A YAML grid: ``tasks``, ``algos``, ``seeds`` or ``n_seeds``, ``other_obs_sigma``, ``other_act_tau`` (lists),
    ``thesis_code_compat`` (a list of selections: each ``true`` or a list of names), ``combine_noise`` and
    ``skip_no_noise`` (bools) and
    ``zoo_args`` (a list of zoo flags passed to every run); or ``groups``, a list of
    such grids (without ``zoo_args``) run in their order, beside a top-level ``zoo_args``."""
    try:
        with open(path) as f:
            data = yaml.safe_load(f) or {}
    except (OSError, yaml.YAMLError) as err:
        parser.error(f"--grid {path}: {err}")

    def check(grid_data: Any, keys: set[str], where: str) -> None:
        if not isinstance(grid_data, dict) or set(grid_data) - keys:
            parser.error(f"--grid {path}: {where} must be a mapping with keys from {sorted(keys)}, got {grid_data!r}")

    def as_text(value: Any) -> str:
        return ",".join(str(v) for v in value) if isinstance(value, list) else str(value)

    def normalised(grid_data: dict[str, Any]) -> dict[str, Any]:
        kept = ("n_seeds", "zoo_args", "skip_no_noise", "thesis_code_compat", "combine_noise")
        return {k: (v if k in kept else as_text(v)) for k, v in grid_data.items()}

    if isinstance(data, dict) and "groups" in data:
        check(data, {"groups", "zoo_args"}, "a file with groups")
        if not isinstance(data["groups"], list) or not data["groups"]:
            parser.error(f"--grid {path}: groups must be a non-empty list of grids, got {data['groups']!r}")
        for i, group in enumerate(data["groups"]):
            check(group, set(GRID_KEYS), f"group {i + 1}")
        return {"groups": [normalised(g) for g in data["groups"]], "zoo_args": data.get("zoo_args", [])}
    check(data, {*GRID_KEYS, "zoo_args"}, "the grid")
    return normalised(data)


def cells_of(spec: argparse.Namespace, parser: argparse.ArgumentParser, gym_packages: list[str] = ()) -> list[Cell]:
    """The cells of one grid (flags or one group of a grid file), checked (``gym_packages``: imported already)."""
    tasks = parse_list(spec.tasks, str, "--tasks", parser)
    algos = parse_list(spec.algos, str, "--algos", parser)
    for task in tasks:
        problem = task_problem(task, list(gym_packages))
        if problem is not None:
            parser.error(problem)
    for algo in algos:
        if algo not in ALGO_NAMES:
            parser.error(f"unknown algo {algo!r}; accepted: {', '.join(ALGO_NAMES)}")
    if spec.n_seeds is not None:
        if not isinstance(spec.n_seeds, int) or spec.n_seeds < 1:
            parser.error(f"--n-seeds must be >= 1, got {spec.n_seeds}")
        seed_list = list(range(spec.n_seeds))
    else:
        seed_list = parse_list(spec.seeds or "0", int, "--seeds", parser)
    sigmas = parse_list(spec.other_obs_sigma, float, "--other-obs-sigma", parser)
    taus = parse_list(spec.other_act_tau, float, "--other-act-tau", parser)
    if any(s < 0 for s in sigmas):
        parser.error(f"--other-obs-sigma levels must be >= 0, got {sigmas}")
    if any(t <= 0 for t in taus):
        parser.error(f"--other-act-tau levels must be > 0, got {taus}")
    if not isinstance(spec.skip_no_noise, bool):
        parser.error(f"skip_no_noise must be true or false, got {spec.skip_no_noise!r}")
    compat = compat_selections(spec.thesis_code_compat, algos, parser)
    if not isinstance(spec.combine_noise, bool):
        parser.error(f"combine_noise must be true or false, got {spec.combine_noise!r}")
    if spec.combine_noise and not (any(s > 0 for s in sigmas) and taus):
        parser.error("--combine-noise pairs every --other-obs-sigma level with every --other-act-tau level: give both")
    return grid(
        tasks,
        algos,
        seed_list,
        sigmas,
        taus,
        no_noise=not spec.skip_no_noise,
        compat=compat,
        combine=spec.combine_noise,
    )


def compat_selections(value: Any, algos: list[str], parser: argparse.ArgumentParser) -> list[Any] | None:
    """The selections of the thesis code's items of a grid (the flag's ``"a,b;c"`` or a grid file's list of
    selections), each checked for every algorithm of the grid; None where the grid has none."""
    if value is None or value == "":
        return None
    if isinstance(value, str):
        selections: list[Any] = [
            {"true": True, "false": False}.get(part.strip().lower(), [n.strip() for n in part.split(",") if n.strip()])
            for part in value.split(";")
            if part.strip()
        ]
    elif isinstance(value, list):
        selections = [v if isinstance(v, (bool, list)) else [v] for v in value]
    else:
        selections = [value]
    for selection in selections:
        for algo in algos:
            try:
                select_items(selection, recurrent=algo != "maddpg")
            except ValueError as err:
                parser.error(f"thesis_code_compat of --algos {algo}: {err}")
    return selections


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, passthrough = parser.parse_known_args(argv)
    if args.env_backend is not None:
        passthrough = [*passthrough, "--backend", args.env_backend]
    try:
        import_gym_packages(args.gym_packages)
    except UserError as err:
        parser.error(str(err))
    if args.gym_packages:
        passthrough = [*passthrough, "--gym-packages", *args.gym_packages]
    specs = [args]
    if args.grid:
        from_file = grid_from_file(args.grid, parser)
        passthrough = [str(a) for a in from_file.get("zoo_args", [])] + passthrough
        defaults = {k: parser.get_default(k) for k in GRID_KEYS}
        if "groups" in from_file:
            specs = [argparse.Namespace(**{**defaults, **group}) for group in from_file["groups"]]
        else:
            for key in GRID_KEYS:
                if key in from_file:
                    setattr(args, key, from_file[key])
    if args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    if args.gpus_per_run < 0:
        parser.error(f"--gpus-per-run must be >= 0, got {args.gpus_per_run}")
    if args.gpus_per_run > 0:
        if "--device" not in passthrough:
            passthrough = [*passthrough, "--device", "cuda"]
        if args.backend == "local":
            args.workers = min(args.workers, local_gpu_workers(args.gpus_per_run, parser))
    cells, seen = [], set()
    for spec in specs:
        for cell in cells_of(spec, parser, args.gym_packages):
            if (cell.algo, cell.name) not in seen:  # a cell in two groups runs once
                seen.add((cell.algo, cell.name))
                cells.append(cell)
    args.log_folder = os.path.abspath(args.log_folder)  # the runs may start in other folders (Ray workers)
    held = [
        f"{run_dir} (by {describe(holder)})"
        for run_dir in (cell.run_dir(args.log_folder) for cell in cells)
        if run_status(run_dir) != "finished" and (holder := holder_of(run_dir)) is not None
    ]
    if held:  # another process writes them: the sweep would resume them beside it
        parser.error(f"{len(held)} run folder(s) of the sweep are in use: {'; '.join(held)}")
    os.makedirs(args.log_folder, exist_ok=True)
    results_path = os.path.join(args.log_folder, RESULTS_FILE)
    kept = read_results(results_path)  # rows of other sweeps into this folder stay
    # threads per run so that workers x threads fits the cores, unless the zoo flags say
    threads = max(1, (os.cpu_count() or 1) // args.workers)
    if "--threads" in passthrough:
        k = passthrough.index("--threads")
        value = passthrough[k + 1] if k + 1 < len(passthrough) else ""
        if not value.isdigit() or int(value) < 1:
            parser.error(f"--threads must be an integer >= 1, got {value!r}")
        threads, passthrough = int(value), passthrough[:k] + passthrough[k + 2 :]
    print(
        f"{len(cells)} runs on {args.backend}, {args.workers} at a time, {threads} thread(s) each; "
        f"results: {results_path}"
    )

    def on_done(cell: Cell) -> None:
        untrained = cell.results.get("updates") == 0
        print(
            f"{cell.algo:>10} {cell.name}: {cell.results['status']}, final success {cell.results['final_success']:.2f}"
            + (": NO UPDATE MADE (the run ended before learning_starts)" if untrained else ""),
            flush=True,
        )
        write_results(cells, results_path, kept)

    (run_ray if args.backend == "ray" else run_local)(cells, args, passthrough, threads, on_done)
    write_results(cells, results_path, kept)
    failed = [c for c in cells if str(c.results.get("status", "")).startswith("failed")]
    print(f"done: {len(cells) - len(failed)} ok, {len(failed)} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
