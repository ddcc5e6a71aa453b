"""The restructurings' safety net: short zoo runs whose evaluations and final weights must stay bit-identical.

::

    python benchmarks/safety_net.py -o before.json                       # in one checkout
    python benchmarks/safety_net.py -o after.json --compare before.json  # in the other: exit 1 on any difference

Each case is a zoo run of 3,000 env steps (4 env copies, updates from step 500 on with small batches, an evaluation
of 5 episodes every 1,000 steps), run by this checkout's library in its own process with 1 torch thread. The file
holds, per case, a SHA-256 of ``evaluations.npz``'s arrays and of the final model's policy weights. The cases cover
both algorithms under the thesis text and the thesis code, both noises, with and without agent models, compiled
agent models and LSTM actors.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import subprocess
import sys
import tempfile
import zipfile

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMALL = ["learning_starts:500", "train_freq:50", "model_batch_size:16", "model_gradient_steps:2"]
#: name -> (task, algo, zoo flags)
CASES: dict[str, tuple[str, str, list[str]]] = {
    "maddpg_text_obs_models": ("spread", "maddpg", ["--other-obs-sigma", "0.4", "-params", "batch_size:64"]),
    "maddpg_text_act_models": ("spread", "maddpg", ["--other-act-tau", "5", "-params", "batch_size:64"]),
    "maddpg_text_act_nomodels": (
        "reference",
        "maddpg",
        ["--other-act-tau", "5", "-params", "batch_size:64", "use_agent_models:False"],
    ),
    "maddpg_code_act_models": (
        "spread",
        "maddpg",
        ["--other-act-tau", "5", "-params", "batch_size:64", "thesis_code_compat:True"],
    ),
    "maddpg_code_obs_models": (
        "reference",
        "maddpg",
        ["--other-obs-sigma", "0.4", "-params", "batch_size:64", "thesis_code_compat:True"],
    ),
    "maddpg_compiled_models": (
        "spread",
        "maddpg",
        ["--other-act-tau", "5", "-params", "batch_size:64", "compile_agent_models:True"],
    ),
    "rec_text_obs_models": ("spread", "rec_maddpg", ["--other-obs-sigma", "0.4", "-params", "batch_size:8"]),
    "rec_text_act_nomodels": (
        "reference",
        "rec_maddpg",
        ["--other-act-tau", "5", "-params", "batch_size:8", "use_agent_models:False"],
    ),
    "rec_code_act_models": (
        "spread",
        "rec_maddpg",
        ["--other-act-tau", "5", "-params", "batch_size:8", "thesis_code_compat:True"],
    ),
    "rec_code_obs_nomodels": (
        "speaker_listener",
        "rec_maddpg",
        ["--other-obs-sigma", "0.4", "-params", "batch_size:8", "thesis_code_compat:True", "use_agent_models:False"],
    ),
    "rec_compiled_models": (
        "spread",
        "rec_maddpg",
        ["--other-act-tau", "5", "-params", "batch_size:8", "compile_agent_models:True"],
    ),
    "rec_lstm_actor_obs": ("spread", "rec_maddpg_lstm_actor", ["--other-obs-sigma", "0.4", "-params", "batch_size:8"]),
    "rec_lstm_actor_act_nomodels": (
        "reference",
        "rec_maddpg_lstm_actor",
        ["--other-act-tau", "5", "-params", "batch_size:8", "use_agent_models:False"],
    ),
}


def digest_run(run_dir: str, task: str) -> dict[str, str]:
    """SHA-256 of the run's evaluations and of its final model's policy weights (``policy.pth`` of the zip)."""
    evaluations = hashlib.sha256()
    with np.load(os.path.join(run_dir, "evaluations.npz")) as data:
        for key in sorted(data.files):
            evaluations.update(key.encode() + np.ascontiguousarray(data[key]).tobytes())
    import torch as th

    weights = hashlib.sha256()
    with zipfile.ZipFile(os.path.join(run_dir, f"{task}.zip")) as archive:
        state = th.load(io.BytesIO(archive.read("policy.pth")), map_location="cpu", weights_only=True)
    for key in sorted(state):
        weights.update(key.encode() + state[key].contiguous().numpy().tobytes())
    return {"evaluations": evaluations.hexdigest(), "weights": weights.hexdigest()}


def run_case(name: str, log_folder: str) -> dict[str, str]:
    task, algo, flags = CASES[name]
    extra_params = flags[flags.index("-params") + 1 :] if "-params" in flags else []
    flags = flags[: flags.index("-params")] if "-params" in flags else flags
    command = [sys.executable, "-m", "sb3_marl.zoo", "--task", task, "--algo", algo, "--seed", "0", "-n", "3000"]
    command += ["--n-envs", "4", "--eval-freq", "1000", "--eval-episodes", "5", "--threads", "1", "-v", "0"]
    command += ["-f", log_folder, "--run-name", name, *flags, "-params", *SMALL, *extra_params]
    env = {**os.environ, "PYTHONPATH": ROOT + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        return {"error": (proc.stderr or proc.stdout).strip().splitlines()[-1]}
    label = "rec_maddpg_lstm_actor" if algo == "rec_maddpg_lstm_actor" else algo
    return digest_run(os.path.join(log_folder, label, name), task)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-o", "--output", required=True, help="the JSON file of the digests")
    parser.add_argument("--compare", default=None, help="a digest file of another checkout: exit 1 where they differ")
    parser.add_argument("--cases", default=",".join(CASES), help="comma-separated case names")
    args = parser.parse_args(argv)
    names = [n for n in args.cases.split(",") if n]
    unknown = [n for n in names if n not in CASES]
    if unknown:
        parser.error(f"unknown cases {unknown}; accepted: {', '.join(CASES)}")
    with tempfile.TemporaryDirectory() as log_folder:
        digests = {}
        for name in names:
            digests[name] = run_case(name, log_folder)
            print(f"{name}: {digests[name]}", flush=True)
    with open(args.output, "w") as f:
        json.dump(digests, f, indent=1)
    if args.compare is None:
        return 0
    with open(args.compare) as f:
        before = json.load(f)
    differing = [n for n in names if n not in before or before[n] != digests[n] or "error" in digests[n]]
    print("identical" if not differing else f"differ: {', '.join(differing)}")
    return 1 if differing else 0


if __name__ == "__main__":
    sys.exit(main())
