"""The tables of docs/benchmarks.md and docs/zoo.md, generated from ``benchmarks/results/*.json``.

A doc holds each generated table between ``<!-- table: NAME -->`` and ``<!-- /table -->``; this script rewrites
what lies between them from the results files (the command that reproduces a table is part of it), so a table
never drifts from its data::

    python benchmarks/tables.py           # rewrite the tables of the docs
    python benchmarks/tables.py --check   # exit 1, naming them, when a doc's tables differ from the results
    python benchmarks/tables.py --print floor

Every table has the commit and the machine of its figures as columns; ``<= abc1234`` is a figure whose results
file was added by that commit without recording the code it ran (that commit's code or an earlier one's).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import re
import statistics
import sys
from collections.abc import Callable
from typing import Any

from learning import noise_tag

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(REPO, "benchmarks", "results")
DOCS = (os.path.join(REPO, "docs", "benchmarks.md"), os.path.join(REPO, "docs", "zoo.md"))
BLOCK = re.compile(r"(<!-- table: (?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- /table -->)", re.S)
ALGO_NAMES = {"maddpg": "MADDPG", "MADDPG": "MADDPG", "rec_maddpg": "Rec-MADDPG", "RecMADDPG": "Rec-MADDPG"}
ALGO_NAMES["rec_maddpg_lstm_actor"] = "Rec-MADDPG, LSTM actors"

#: a column: its header, the cell of a record (a key of it, or a function of it), and a format of numbers (which
#: align right); ``None``: the cell as it is, aligned left
Column = tuple[str, "str | Callable[[dict[str, Any]], Any]", "str | None"]


def load(name: str) -> Any:
    with open(os.path.join(RESULTS, name)) as f:
        return json.load(f)


def machine_text(machine: dict[str, Any] | str | None) -> str:
    """The CPU, its cores and torch's version, from a results file's machine record (a dict or a line)."""
    if not machine:
        return "not recorded"
    if isinstance(machine, str):
        parts = [p.strip() for p in machine.split(",")]
        cpu, cores = parts[0], next((p for p in parts if p.endswith("cores")), "")
        torch = next((p for p in parts if p.startswith("torch")), "")
    else:
        cpu, cores, torch = machine["cpu"], f"{machine['cores']} cores", f"torch {machine['torch']}"
    cpu = cpu.replace("(R)", "").replace(" Processor", "")
    return ", ".join(p for p in (cpu, cores, torch) if p)


def commit_text(commit: str | None) -> str:
    """A recorded commit as a table cell: ``abc1234``, ``abc1234+changes`` (uncommitted changes on top of it)."""
    if not commit:
        return "not recorded"
    commit = commit.split(" ")[0]
    if commit.startswith("<="):
        return f"<= `{commit[2:]}`"
    base, plus, rest = commit.partition("+")
    return f"`{base}`{plus}{rest}"


def command(*lines: str) -> list[str]:
    return ["```bash", *lines, "```", ""]


def table(header: list[str], rows: list[list[Any]], right: set[int] | None = None) -> list[str]:
    """A Markdown table; the columns in ``right`` align right (numbers)."""
    right = right or set()
    align = ["---:" if k in right else "---" for k in range(len(header))]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(align) + "|"]
    lines += ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    return lines


def grid(records: list[dict[str, Any]], columns: list[Column], commit: Any = None, machine: Any = None) -> list[str]:
    """:func:`table` of ``records`` by ``columns``, then the commit and the machine: each record's own (keys
    ``commit``, ``machine``) or the given ones (``False``: no such column)."""
    columns = list(columns)

    def meta(key: str, default: Any, text: Callable[[Any], str]) -> Callable[[dict[str, Any]], str]:
        def cell(record: dict[str, Any]) -> str:
            value = record.get(key, default)
            return "" if value == "" else text(value)  # "": a summary row's empty cell

        return cell

    if commit is not False:
        columns.append(("commit", meta("commit", commit, commit_text), None))
    if machine is not False:
        columns.append(("machine", meta("machine", machine, machine_text), None))

    def cell(record: dict[str, Any], field: Any, fmt: str | None) -> Any:
        value = field(record) if callable(field) else record[field]
        return value if fmt is None else format(value, fmt)

    rows = [[cell(r, field, fmt) for _, field, fmt in columns] for r in records]
    return table([c[0] for c in columns], rows, {k for k, c in enumerate(columns) if c[2] is not None})


def section_records(file: str, key: str, **extra: Any) -> list[dict[str, Any]]:
    """The rows of one section of a results file of ``throughput.py``, each with the section's commit, the file's
    machine and ``extra`` (for tables that join several sections)."""
    data = load(file)
    meta = {**extra, "commit": data["commits"][key], "machine": data["machine"]}
    return [{**r, **meta} for r in data[key]["rows"]]


def section_table(lines: list[str], columns: list[Column], key: str, file: str = "throughput.json") -> list[str]:
    """A table of one section of a results file of ``throughput.py`` (its rows, its commit, the file's machine),
    below the command ``lines``."""
    data = load(file)
    return [*command(*lines), *grid(data[key]["rows"], columns, data["commits"].get(key), data["machine"])]


def algo(r: dict[str, Any]) -> str:
    return ALGO_NAMES[r["algo"]]


# -- speed against a peer ----------------------------------------------------------------------------------------
def peers() -> list[str]:
    rows = load("peers.json")["rows"]
    ours = {r["seed"]: r for r in rows if r["library"] == "sb3_marl"}
    theirs = {r["seed"]: r for r in rows if r["library"] == "agilerl"}
    records = [
        {
            "seed": seed,
            "ours": ours[seed]["env_steps_per_s"],
            "theirs": theirs[seed]["env_steps_per_s"],
            "ours_return": ours[seed]["final_greedy_return"],
            "theirs_return": theirs[seed]["final_greedy_return"],
            "peer": f"AgileRL {theirs[seed]['version']}",
            "commit": ours[seed].get("commit"),
            "machine": ours[seed].get("machine"),
        }
        for seed in sorted(set(ours) & set(theirs))
    ]
    mean = {key: statistics.mean(r[key] for r in records) for key in ("ours", "theirs", "ours_return", "theirs_return")}
    records.append({**mean, "seed": "mean", "peer": "", "commit": "", "machine": ""})
    columns: list[Column] = [
        ("seed", "seed", None),
        ("sb3_marl env steps/s", "ours", ",.0f"),
        ("AgileRL env steps/s", "theirs", ",.0f"),
        ("ratio", lambda r: f"{r['ours'] / r['theirs']:.1f}x", ""),
        ("sb3_marl greedy return", "ours_return", ".2f"),
        ("AgileRL greedy return", "theirs_return", ".2f"),
        ("peer", "peer", None),
    ]
    return [
        *command("python benchmarks/peers.py both --steps 300000 --seed 0 --install   # then --seed 1, --seed 2"),
        *grid(records, columns),
    ]


# -- against the arithmetic floor ---------------------------------------------------------------------------------
FLOOR: list[Column] = [
    ("floor (ms)", "floor_ms", ".1f"),
    ("round, eager (ms)", "eager_round_ms", ".1f"),
    ("/ floor", lambda r: f"{r['eager_ratio']:.1f}x", ""),
    ("round, compiled agent models (ms)", "compiled_round_ms", ".1f"),
    ("/ floor", lambda r: f"{r['compiled_ratio']:.1f}x", ""),
]


def floor() -> list[str]:
    records = []
    for file, key, threads in (("throughput.json", "floor_84c05a1", 1), ("throughput_2threads.json", "floor", 2)):
        records += section_records(file, key, threads=threads)
    columns: list[Column] = [
        ("threads", "threads", "d"),
        ("task", "task", None),
        ("GFLOP a round", "gflop_per_round", ".3f"),
        ("th.mm GFLOP/s", "matmul_gflops", ".1f"),
        *FLOOR,
    ]
    return [
        *command(
            "python benchmarks/throughput.py floor --threads 1 --repeats 12",
            "python benchmarks/throughput.py floor --threads 2 --repeats 12 \\",
            "    --results benchmarks/results/throughput_2threads.json",
        ),
        *grid(records, columns),
    ]


def rec_floor() -> list[str]:
    columns: list[Column] = [
        ("task", "task", None),
        ("window", "window", "d"),
        ("floor (ms)", "floor_ms", ".1f"),
        ("round, eager (ms)", "round_ms", ".1f"),
        ("/ floor", lambda r: f"{r['ratio']:.2f}x", ""),
        ("round, compiled agent models (ms)", "compiled_round_ms", ".1f"),
        ("/ floor", lambda r: f"{r['compiled_ratio']:.2f}x", ""),
    ]
    records = []
    # one machine, three windows: 5484471, then eb3129f (the same library) twice, ten minutes apart
    for window, key in enumerate(("rec-floor_5484471", "rec-floor_eb3129f", "rec-floor_eb3129f_second_window"), 1):
        records += section_records("throughput.json", key, window=window)
    return [*command("python benchmarks/throughput.py rec-floor --threads 1 --repeats 10"), *grid(records, columns)]


# -- what each fast path gains -----------------------------------------------------------------------------------
def compile_gain() -> list[str]:
    columns: list[Column] = [
        ("algo", algo, None),
        ("task", "task", None),
        ("round, eager (ms)", "eager_round_ms", ".1f"),
        ("round, compiled (ms)", "compiled_round_ms", ".1f"),
        ("agent models, eager (ms)", "eager_models_ms", ".1f"),
        ("compiled (ms)", "compiled_models_ms", ".1f"),
        ("gain", lambda r: f"{r['eager_models_ms'] / r['compiled_models_ms']:.1f}x", ""),
        ("compile (s)", "compile_s", ".1f"),
    ]
    return section_table(
        [
            "TORCHINDUCTOR_CACHE_DIR=$(mktemp -d) \\",
            "    python benchmarks/throughput.py compile --algos maddpg,rec_maddpg --repeats 10",
        ],
        columns,
        "compile",
    )


def batched_networks() -> list[str]:
    records = []
    for file in ("throughput.json", "throughput_intel_xeon.json"):
        data = load(file)
        meta = {"naive_ref": data["updates"]["naive_ref"], "machine": data["machine"]}
        records += [{**r, **meta, "commit": data.get("commits", {}).get("updates")} for r in data["updates"]["rows"]]
    columns: list[Column] = [
        ("algo", algo, None),
        ("task", "task", None),
        ("per-agent networks (ms)", "naive_ms", ".1f"),
        ("stacked (ms)", "batched_ms", ".1f"),
        ("gain", lambda r: f"{r['naive_ms'] / r['batched_ms']:.1f}x", ""),
        ("agent models, per-agent (ms)", "naive_models_ms", ".1f"),
        ("stacked (ms)", "batched_models_ms", ".1f"),
        ("per-agent code", lambda r: f"`{r['naive_ref']}`", None),
    ]
    return [*command("python benchmarks/throughput.py updates --threads 1"), *grid(records, columns)]


def narrow_layers() -> list[str]:
    data = load("throughput.json")
    section, commit, machine = data["narrow"], data["commits"]["narrow"], data["machine"]
    layers: list[Column] = [
        ("members, rows, in, out", lambda r: ", ".join(str(d) for d in r["shape"]), None),
        ("forward, `baddbmm` (ms)", "forward_baddbmm_ms", ".3f"),
        ("`affine` (ms)", "forward_affine_ms", ".3f"),
        ("forward + backward, `baddbmm` (ms)", "both_baddbmm_ms", ".3f"),
        ("`affine` (ms)", "both_affine_ms", ".3f"),
    ]
    rounds: list[Column] = [
        ("update round, 1 thread", "model", None),
        ("`baddbmm` (ms)", "round_baddbmm_ms", ".1f"),
        ("`affine` (ms)", "round_affine_ms", ".1f"),
        ("gain", lambda r: f"{r['round_baddbmm_ms'] / r['round_affine_ms']:.2f}x", ""),
    ]
    return [
        *command("python benchmarks/throughput.py narrow --repeats 30"),
        *grid(section["layers"], layers, commit, machine),
        "",
        *grid(section["rounds"], rounds, commit, machine),
    ]


def batches_on_device() -> list[str]:
    columns: list[Column] = [
        ("algo", algo, None),
        ("main batch (ms)", "main_ms", ".2f"),
        ("20 agent-model batches (ms)", "models_ms", ".2f"),
        ("update round (ms)", "round_ms", ".1f"),
    ]
    return section_table(["python benchmarks/throughput.py sampling --repeats 40"], columns, "sampling")


def threads() -> list[str]:
    columns: list[Column] = [
        ("algo", algo, None),
        ("task", "task", None),
        ("round, 1 thread (ms)", lambda r: r["round_ms"]["1"], ".1f"),
        ("2 threads (ms)", lambda r: r["round_ms"]["2"], ".1f"),
        ("3,200 env steps, 1 thread (s)", lambda r: r["chunk_s"]["1"], ".2f"),
        ("2 threads (s)", lambda r: r["chunk_s"]["2"], ".2f"),
        ("gain", lambda r: f"{r['chunk_s']['1'] / r['chunk_s']['2']:.2f}x", ""),
    ]
    return section_table(
        [
            "python benchmarks/throughput.py threads --algos maddpg,rec_maddpg --tasks speaker_listener,spread \\",
            "    --repeats 3",
        ],
        columns,
        "threads",
    )


def recurrent_actors() -> list[str]:
    columns: list[Column] = [
        ("task", "task", None),
        ("round, MLP actors (ms)", "mlp_round_ms", ".1f"),
        ("round, recurrent actors (ms)", "recurrent_round_ms", ".1f"),
        ("ratio", lambda r: f"{r['round_ratio']:.2f}x", ""),
        ("act, MLP (ms)", "mlp_act_ms", ".2f"),
        ("act, recurrent (ms)", "recurrent_act_ms", ".2f"),
    ]
    return section_table(["python benchmarks/throughput.py recurrent-actor --threads 1"], columns, "recurrent-actor")


def denormals() -> list[str]:
    section = load("throughput_intel_xeon.json")["denormals"]
    trained = f"trained ({section['checkpoint_steps']:,} env steps)"
    columns: list[Column] = [
        ("model", lambda r: trained if r["model"] == "trained" else r["model"], None),
        ("denormals", lambda r: "kept" if r["mode"] == "keep" else "flushed to zero", None),
        ("median round (ms)", lambda r: statistics.median(r["round_ms"]), ".1f"),
        ("rounds (ms)", lambda r: ", ".join(f"{x:.0f}" for x in r["round_ms"]), None),
    ]
    command_lines = [
        "python benchmarks/throughput.py denormals --trained <a checkpoint folder> --algo rec_maddpg \\",
        "    --threads 2 --repeats 4",
    ]
    return section_table(command_lines, columns, "denormals", "throughput_intel_xeon.json")


def card_line() -> list[str]:
    section = load("card_line.json")["train_rec_maddpg"]
    steps = section["steps"]
    records = [
        {"run": f'`RecMADDPG("MlpLstm", "spread", seed=0).learn({steps:_})`', "s": section["card_s"]},
        {
            "run": f"`python -m sb3_marl.zoo --task spread -n {steps} --eval-freq 0 --save-freq 0`",
            "s": section["zoo_s"],
        },
    ]
    columns: list[Column] = [
        ("run", "run", None),
        ("wall times (s)", lambda r: ", ".join(f"{s:.1f}" for s in r["s"]), None),
        ("median (s)", lambda r: statistics.median(r["s"]), ".1f"),
    ]
    return [
        *command("python benchmarks/card_line.py train --algo rec_maddpg --repeats 3"),
        *grid(records, columns, section["commit"], section["machine"]),
    ]


# -- env throughput ------------------------------------------------------------------------------------------------
def env_throughput() -> list[str]:
    copies = [(f"batched, {n}", f"batched_{n}", ",.0f") for n in (1, 16, 256, 1024)]
    columns: list[Column] = [
        ("task", "task", None),
        ("mpe2, 1 env", "mpe2_1", ",.0f"),
        *copies,
        ("batched 256 / mpe2", lambda r: f"{r['speedup_256']:.0f}x", ""),
    ]
    return section_table(["python benchmarks/throughput.py env"], columns, "env")


def collect_loop() -> list[str]:
    section = load("card_line.json")["collect"]
    columns: list[Column] = [
        ("env copies", "n_envs", "d"),
        ("env steps/s (each run)", lambda r: ", ".join(f"{s:,.0f}" for s in r["steps_per_s"]), None),
    ]
    return [
        *command("python benchmarks/card_line.py collect --threads 1"),
        *grid(section["rows"], columns, section["commit"], section["machine"]),
    ]


def subproc_env() -> list[str]:
    data = load("subproc_env.json")
    pairs: dict[tuple[int, bool], dict[str, float]] = {}
    for r in data["rows"]:
        pairs.setdefault((r["n_envs"], r["updates"]), {})[r["vec_env"]] = r["env_steps_per_s"]
    records = [
        {
            "n_envs": n,
            "updates": "the thesis's rate" if updates else "none",
            **rates,
            "ratio": rates["subproc"] / rates["dummy"],
        }
        for (n, updates), rates in sorted(pairs.items())
    ]
    columns: list[Column] = [
        ("env copies", "n_envs", "d"),
        ("updates", "updates", None),
        ("dummy: env steps/s", "dummy", ",.0f"),
        ("subproc: env steps/s", "subproc", ",.0f"),
        ("subproc / dummy", lambda r: f"{r['ratio']:.1f}x", ""),
    ]
    return [*command("python benchmarks/subproc_env.py"), *grid(records, columns, data["commit"], data["machine"])]


def round_parts() -> list[str]:
    records = section_records("throughput.json", "round-parts")
    # in the order of a round, as throughput.py's ROUND_PARTS (MADDPG's rows have no "Q own action")
    parts = max((list(r["parts_ms"]) for r in records), key=len)

    def part_ms(part: str) -> Callable[[dict[str, Any]], str]:
        return lambda r: f"{r['parts_ms'][part]:.1f}" if part in r["parts_ms"] else "-"

    columns: list[Column] = [
        ("algo", algo, None),
        ("task", "task", None),
        *((f"{part} (ms)" if part == "agent models" else part, part_ms(part), "") for part in parts),
        ("round", "round_ms", ".1f"),
    ]
    lines = "python benchmarks/throughput.py round-parts --algos maddpg,rec_maddpg --threads 1 --repeats 10"
    return [*command(lines), *grid(records, columns)]


# -- whole runs ----------------------------------------------------------------------------------------------------
def whole_runs() -> list[str]:
    records = []
    for file in ("throughput.json", "throughput_intel_xeon.json"):
        data = load(file)
        records += [{"commit": None, **r, **r["split_s"], "machine": data["machine"]} for r in data["run"]]

    def models(r: dict[str, Any]) -> str:
        return ("on" if r["agent_models"] else "off") + (", compiled" if r.get("compiled_agent_models") else "")

    parts = ("env", "inference", "storage", "updates", "evaluation", "other")
    columns: list[Column] = [
        ("algo", algo, None),
        ("agent models", models, None),
        ("threads", "threads", "d"),
        ("wall", lambda r: f"{r['wall_s']:,.0f} s ({r['wall_s'] / 60:.1f} min)", ""),
        *((f"{part} (s)" if part == "env" else part, part, ",.0f") for part in parts),
        ("update rounds", "update_rounds", ","),
        ("peak RSS", lambda r: f"{r['peak_rss_mb']:,.0f} MB", ""),
        ("final success (seed 0)", "final_success", ".2f"),
    ]
    return [
        *command("python benchmarks/throughput.py run --algos maddpg,rec_maddpg --agent-models off,on --threads 1"),
        *grid(records, columns),
    ]


# -- memory and disk ---------------------------------------------------------------------------------------------
def replay_memory() -> list[str]:
    def noise(r: dict[str, Any]) -> str:
        return "none" if not r["sigma"] and r["tau"] is None else f"sigma {r['sigma']}, tau {r['tau']}"

    columns: list[Column] = [
        ("buffer", "buffer", None),
        ("task", "task", None),
        ("noise stored", noise, None),
        ("transitions held", "transitions", ","),
        ("arrays (GB)", lambda r: r["array_bytes"] / 1e9, ".2f"),
    ]
    return [*command("python benchmarks/memory.py"), *grid(load("memory.json"), columns, False, False)]


def checkpoint_size() -> list[str]:
    data = load("checkpoint_size.json")
    columns: list[Column] = [
        ("algo", "algo", None),
        ("env steps", "env_steps", ","),
        ("buffer before (MB)", lambda r: r["before_buffer_bytes"] / 1e6, ",.1f"),
        ("write before (s)", "before_write_s", ""),
        ("buffer after (MB)", lambda r: r["after_buffer_bytes"] / 1e6, ",.1f"),
        ("whole checkpoint after (MB)", lambda r: r["after_checkpoint_bytes"] / 1e6, ",.1f"),
        ("write after (s)", "after_write_s", ""),
        ("verify + load (s)", "after_verify_and_load_s", ""),
    ]
    return [*command(data["command"].strip()), *grid(data["rows"], columns, data["commit"], data["machine"])]


# -- learning ------------------------------------------------------------------------------------------------------
def setting(run: dict[str, Any]) -> str:
    """A learning run's settings as a row label."""
    parts = [ALGO_NAMES[run["algo"]], run["task"]]
    if run.get("other_obs_sigma"):
        parts.append(f"obs sigma {run['other_obs_sigma']:g}")
    if run.get("other_act_tau"):
        parts.append(f"act tau {run['other_act_tau']:g}")
    if run.get("thesis_code_compat"):
        parts.append("thesis_code_compat")
    if run.get("whole_vector_action_noise"):
        parts.append("whole-vector action noise")
    if run.get("no_observed_actions"):
        parts.append("no observed actions (critic_inputs observations, no agent models)")
    elif not run.get("agent_models", True):
        parts.append("no agent models")
    parts.append(f"{run['n_envs']} env cop{'y' if run['n_envs'] == 1 else 'ies'}")
    return ", ".join(parts)


def seeds_of(runs: list[dict[str, Any]], cell: Callable[[dict[str, Any]], str]) -> str:
    return " / ".join(cell(r) for r in runs)


def first_at_least(run: dict[str, Any], level: float = 0.9) -> str:
    hit = next((e["timesteps"] for e in run["evaluations"] if e["success_rate"] >= level), None)
    return "-" if hit is None else f"{hit:,}"


def result_tag(path: str, run: dict[str, Any]) -> str:
    """The ``--tag`` of a learning result: its file name past ``learning_<algo>_<task><noise>``, before ``_s<seed>``."""
    stem = re.sub(r"_s[0-9]+\.json$", "", os.path.basename(path))
    base = f"learning_{run['algo']}_{run['task']}{noise_tag(run)}"
    return stem[len(base) :] if stem.startswith(base) else ""


def learning_groups(pattern: str = "learning_*_s[0-9].json", exclude: str = "_nenvs") -> list[dict[str, Any]]:
    """The seeds of ``benchmarks/learning.py``'s results by setting and ``--tag`` (a row is one command's seeds;
    files named with ``exclude`` left out: the n_envs study has its own table)."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for path in sorted(glob.glob(os.path.join(RESULTS, pattern))):
        if exclude not in os.path.basename(path):
            run = load(os.path.basename(path))
            tag = result_tag(path, run)
            label = setting(run) + (f", `--tag {tag}`" if tag else "")
            groups.setdefault(label, []).append(run)
    records = []
    for label, runs in sorted(groups.items()):
        runs.sort(key=lambda r: r["seed"])
        commits = ", ".join(sorted({commit_text(r.get("commit")) for r in runs}))
        machines = "; ".join(sorted({machine_text(r.get("machine")) for r in runs}))
        records.append({"setting": label, "runs": runs, "commits": commits, "machines": machines})
    return records


def final(run: dict[str, Any]) -> float:
    return run["evaluations"][-1]["success_rate"]


def learning() -> list[str]:
    columns: list[Column] = [
        ("setting (thesis hyperparameters, agent models on)", "setting", None),
        ("seeds", lambda g: seeds_of(g["runs"], lambda r: str(r["seed"])), None),
        (
            "env steps",
            lambda g: " / ".join(f"{s:,}" for s in sorted({r["evaluations"][-1]["timesteps"] for r in g["runs"]})),
            None,
        ),
        ("final success", lambda g: seeds_of(g["runs"], lambda r: f"{final(r):.2f}"), None),
        ("mean", lambda g: statistics.mean(final(r) for r in g["runs"]), ".2f"),
        (
            "mean of the last 10 evaluations",
            lambda g: seeds_of(
                g["runs"], lambda r: f"{statistics.mean(e['success_rate'] for e in r['evaluations'][-10:]):.2f}"
            ),
            None,
        ),
        ("first evaluation >= 0.9", lambda g: seeds_of(g["runs"], first_at_least), None),
        ("final return", lambda g: seeds_of(g["runs"], lambda r: f"{r['evaluations'][-1]['mean_return']:.2f}"), None),
        ("commit", "commits", None),
        ("machine", "machines", None),
    ]
    return [
        *command(
            "python benchmarks/learning.py --algo maddpg --task reference --other-act-tau 5 --seeds 0,1,2",
            "python benchmarks/learning.py --algo rec_maddpg_lstm_actor --task spread --other-obs-sigma 0.6 \\",
            "    --seeds 0,1,2",
            "# each row: its algo, task and noise flags; --thesis-code-compat, --whole-vector-action-noise, --n-envs N",
        ),
        *grid(learning_groups(), columns, False, False),
    ]


def n_envs_curves() -> list[str]:
    data = load("n_envs_curves_maddpg_speaker_listener.json")
    runs = [load(os.path.basename(p)) for p in glob.glob(os.path.join(RESULTS, "learning_*_nenvs*_s[0-9].json"))]
    commit = ", ".join(sorted({commit_text(run.get("commit")) for run in runs}))
    machine = ", ".join(sorted({machine_text(run.get("machine")) for run in runs}))

    def at(k: int) -> Callable[[dict[str, Any]], str]:
        def cell(r: dict[str, Any]) -> str:
            column = [seed[k] for seed in r["success"]]  # success: seeds x steps
            return f"{statistics.mean(column):.2f} ({'/'.join(f'{x:.2f}' for x in column)})"

        return cell

    def welch(r: dict[str, Any]) -> str:
        test = data["welch"].get(f"{r['n_envs']}_vs_1")
        return f"p = {test['p']:.2f}" if test else ""

    columns: list[Column] = [
        ("n_envs", "n_envs", "d"),
        ("seeds", lambda r: len(r["success"]), "d"),
        *((f"{s // 1000}k", at(k), None) for k, s in enumerate(data["steps"])),
        ("first >= 0.9", lambda r: " / ".join("-" if f is None else f"{f // 1000}k" for f in r["first_0.9"]), None),
        ("final vs n_envs 1 (Welch)", welch, None),
        ("commit", lambda r: commit, None),
        ("machine", lambda r: machine, None),
    ]
    return [
        *command(
            "for n in 1 16 32; do python benchmarks/learning.py --algo maddpg --task speaker_listener --seeds 0,1,2 \\",
            "    --timesteps 600000 --n-envs $n --tag _nenvs$n; done",
            "python benchmarks/n_envs_curves.py --n-envs 1,16,32",
        ),
        *grid(data["rows"], columns, False, False),
    ]


# -- how the cost grows with the number of agents --------------------------------------------------------------------
def scaling() -> list[str]:
    data = load("throughput.json")
    section, before = data["scaling"], data["scaling_2dc2c58"]
    round_before = {(r["algo"], r["n_agents"]): r["round_ms"] for r in before["rows"]}
    columns: list[Column] = [
        ("algorithm", algo, None),
        ("N", "n_agents", "d"),
        ("critic input", "critic_input", "d"),
        ("GFLOP a round", "gflop_per_round", ".3f"),
        ("round (ms)", "round_ms", ",.1f"),
        ("learn() env steps/s", "learn_steps_per_s", ",.0f"),
        (
            f"round at `{data['commits']['scaling_2dc2c58'].split('+')[0]}` (ms)",
            lambda r: f"{round_before[(r['algo'], r['n_agents'])]:,.1f}",
            "",
        ),
    ]
    exponents = [
        {
            "algo": name,
            "flops": e["gflop_per_round"],
            "round": e["round_ms"],
            "rate": e["learn_steps_per_s"],
        }
        for name, e in section["exponents"].items()
    ]
    exponent_columns: list[Column] = [
        ("algorithm", algo, None),
        ("FLOPs ~ N^", "flops", ".2f"),
        ("round time ~ N^", "round", ".2f"),
        ("env steps/s ~ N^", "rate", ".2f"),
    ]
    return [
        *command(
            f"python benchmarks/throughput.py scaling --algos maddpg,rec_maddpg --agents 3,6,12 "
            f"--repeats {section['repeats']} --learn-rounds {section['learn_rounds']}"
        ),
        *grid(section["rows"], columns, data["commits"]["scaling"], data["machine"]),
        "",
        *grid(exponents, exponent_columns, False, False),
    ]


# -- the future-work options' first results ----------------------------------------------------------------------
def future_work() -> list[str]:
    data = load("future_work.json")
    records = []
    for result in data["options"].values():
        for row in result["rows"]:
            teams = sorted(k[len("final_return_") :] for k in row if k.startswith("final_return_"))
            if teams:  # mixed tasks: each team's mean return, untrained -> last evaluation
                score = "; ".join(
                    f"{t}: {row[f'first_return_{t}']:.1f} -> {row[f'final_return_{t}']:.1f}" for t in teams
                )
            else:
                score = f"{row['first_success']:.2f} -> {row['final_success']:.2f}"
            records.append(
                {
                    "option": result["what"],
                    "algo": row["algo"],
                    "run": row["run"],
                    "score": score,
                    "steps": row["last_step"],
                }
            )
    columns: list[Column] = [
        ("option", "option", None),
        ("algorithm", algo, None),
        ("run", "run", None),
        ("env steps", "steps", ",d"),
        ("untrained -> last evaluation (success rate; mixed tasks: mean return by team)", "score", None),
    ]
    return [
        *command("python benchmarks/future_work.py -f LOG_FOLDER   # the four sweeps, 2 seeds each"),
        *grid(records, columns, data["commit"], data["machine"]),
    ]


#: every generated table, by the name its doc marks it with
TABLES: dict[str, Callable[[], list[str]]] = {
    "peers": peers,
    "floor": floor,
    "rec-floor": rec_floor,
    "round-parts": round_parts,
    "scaling": scaling,
    "compile": compile_gain,
    "batched-networks": batched_networks,
    "narrow-layers": narrow_layers,
    "batches-on-device": batches_on_device,
    "threads": threads,
    "recurrent-actors": recurrent_actors,
    "denormals": denormals,
    "card-line": card_line,
    "env": env_throughput,
    "collect": collect_loop,
    "subproc": subproc_env,
    "whole-runs": whole_runs,
    "memory": replay_memory,
    "checkpoint-size": checkpoint_size,
    "learning": learning,
    "future-work": future_work,
    "n-envs": n_envs_curves,
}


def render(name: str) -> str:
    return "\n".join(TABLES[name]()).rstrip("\n") + "\n"


def update(path: str, check: bool = False) -> list[str]:
    """Rewrite the generated tables of the doc ``path`` (with ``check``: only compare); the names of those that
    were stale. An unknown table name is an error."""
    with open(path) as f:
        text = f.read()
    stale: list[str] = []

    def replace(match: re.Match) -> str:
        name = match["name"]
        if name not in TABLES:
            raise SystemExit(f"{path}: unknown table {name!r}; known: {', '.join(TABLES)}")
        body = render(name)
        if body != match["body"]:
            stale.append(name)
        return match.group(1) + body + match.group(4)

    new = BLOCK.sub(replace, text)
    if stale and not check:
        with open(path, "w") as f:
            f.write(new)
    return stale


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="only compare: exit 1 when a table is stale")
    parser.add_argument("--print", dest="name", choices=sorted(TABLES), help="print one table")
    args = parser.parse_args(argv)
    if args.name:
        print(render(args.name), end="")
        return 0
    stale = {path: update(path, check=args.check) for path in DOCS}
    for path, names in stale.items():
        if names:
            verb = "stale" if args.check else "rewritten"
            print(f"{os.path.relpath(path, REPO)}: {verb}: {', '.join(names)}")
    return 1 if args.check and any(stale.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
