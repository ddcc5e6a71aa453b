"""The zoo: training CLI, run layout, TensorBoard, checkpoints and exact resume, errors, enjoy."""

from __future__ import annotations

import glob
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch as th
import yaml
from stable_baselines3.common.save_util import load_from_zip_file

from sb3_marl import MADDPG, RecMADDPG
from sb3_marl.zoo import cli, enjoy, train
from sb3_marl.zoo.config import (
    ConfigError,
    default_config_file,
    parse_policy_kwargs,
    schedule_of,
    task_hyperparams,
    validate_hyperparams,
)

FAST = ["--n-envs", "8", "-params", "learning_starts:300", "batch_size:8", "buffer_size:400", "model_gradient_steps:2"]
FAST_MADDPG = [
    "--n-envs",
    "8",
    "-params",
    "learning_starts:300",
    "batch_size:32",
    "buffer_size:5000",
    "model_gradient_steps:2",
]


@pytest.mark.slow
def test_a_wheel_install_ships_the_hyperparameters(tmp_path):
    # Built and installed outside the repository, the zoo must still find its YAML files (package data).
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    pip = [sys.executable, "-m", "pip", "-q", "--disable-pip-version-check"]
    subprocess.run(
        [*pip, "wheel", "--no-deps", "--no-build-isolation", repo, "-w", str(tmp_path / "wheel")],
        check=True,
        capture_output=True,
    )
    (wheel,) = glob.glob(str(tmp_path / "wheel" / "*.whl"))
    subprocess.run([*pip, "install", "--no-deps", "--target", str(tmp_path / "site"), wheel], check=True)
    probe = (
        "import os, sb3_marl.zoo.config as c; print(c.__file__); "
        "print(c.task_hyperparams(c.default_config_file('rec_maddpg'), 'spread')['batch_size'])"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe],
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(tmp_path / "site")},
        check=True,
        capture_output=True,
        text=True,
    ).stdout.split()
    assert out[0].startswith(str(tmp_path / "site"))
    assert out[1] == "256"


def zoo(tmp_path, *args: str) -> int:
    return cli.main(["-f", str(tmp_path / "logs"), "-v", "0", *args])


@pytest.mark.parametrize("task", ["speaker_listener", "reference", "spread"])
def test_train_writes_the_run_layout(tmp_path, task):
    rc = zoo(
        tmp_path,
        "--task",
        task,
        "-n",
        "2000",
        "--seed",
        "1",
        "--eval-freq",
        "1000",
        "--eval-episodes",
        "4",
        "--save-freq",
        "1000",
        *FAST,
    )
    assert rc == 0
    run = tmp_path / "logs" / "rec_maddpg" / f"{task}_1"
    for name in (
        f"{task}.zip",
        "best_model.zip",
        "evaluations.npz",
        "monitor.csv",
        "command.txt",
        "run.yml",
        f"{task}/config.yml",
        f"{task}/args.yml",
        "rl_model_1000_steps.zip",
    ):
        assert (run / name).exists(), name
    assert not glob.glob(str(run / "replay_buffer*"))  # a finished run deletes its buffers (rl_zoo3 keeps none)
    assert not glob.glob(str(run / "*.tmp*"))  # nothing half-written is left
    data = np.load(run / "evaluations.npz")
    assert data["timesteps"].tolist() == [1000, 2000]
    assert data["results"].shape == data["ep_lengths"].shape == data["successes"].shape == (2, 4)
    first, columns = (run / "monitor.csv").read_text().splitlines()[:2]
    assert first.startswith("#") and json.loads(first[1:])["env_id"] == task  # SB3's Monitor header
    header = columns.split(",")
    model = RecMADDPG.load(run / f"{task}.zip")
    assert header == ["r", "l", "t", "env", "is_success", *[f"return_{n}" for n in model.agent_spec.names]]
    config = yaml.safe_load((run / task / "config.yml").read_text())
    assert config["batch_size"] == 8 and config["use_agent_models"] is True and config["n_timesteps"] == 2000
    assert model.num_timesteps == 2000 and model.batch_size == 8
    # a second run gets the next number
    assert zoo(tmp_path, "--task", task, "-n", "200", "--eval-freq", "0", "--save-freq", "0", *FAST) == 0
    assert (tmp_path / "logs" / "rec_maddpg" / f"{task}_2" / f"{task}.zip").exists()


def test_tensorboard_tags(tmp_path, capsys):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    rc = cli.main(
        [
            "-f",
            str(tmp_path / "logs"),
            "--task",
            "speaker_listener",
            "--algo",
            "maddpg",
            "-n",
            "1500",
            "--eval-freq",
            "500",
            "--eval-episodes",
            "3",
            "-P",
            *FAST_MADDPG,
        ]
    )
    assert rc == 0
    out = capsys.readouterr().out
    tb_root = tmp_path / "logs" / "tensorboard"
    assert f"tensorboard --logdir {tb_root}" in out and "Logs: " in out and "final evaluation" in out
    (event_dir,) = glob.glob(str(tb_root / "speaker_listener" / "MADDPG_1"))
    tags = set(EventAccumulator(event_dir).Reload().Tags()["scalars"])
    expected = {
        "eval/success_rate",
        "eval/mean_reward",
        "rollout/ep_rew_mean",
        "rollout/success_rate",
        "time/fps",
        "rollout/listener_0/ep_rew_mean",
        "train/listener_0/critic_loss",
        "train/speaker_0/actor_loss",
        "eval/speaker_0/mean_reward",
        "train/speaker_0/model_kl",
    }
    assert expected <= tags, expected - tags


COMMON = "-n 4000 --seed 3 --eval-freq 1000 --eval-episodes 4 --save-freq 1000 -v 0".split()
RESUME_CASES = {
    "rec_maddpg": ["--task", "reference", "--algo", "rec_maddpg", *COMMON, *FAST, "other_obs_sigma:0.3"],
    # an mpe2 original (general-sum), with both noises and agent models
    "maddpg": ["--task", "simple_adversary_v3", "--algo", "maddpg", *COMMON, *FAST_MADDPG]
    + ["other_act_tau:2", "other_obs_sigma:0.2", "use_agent_models:true"],
    # 6 env copies: the checkpoints fall mid-episode, where the actors' hidden states must travel with them
    "rec_maddpg_lstm_actor": ["--task", "reference", "--algo", "rec_maddpg_lstm_actor", *COMMON, "--n-envs", "6"]
    + [*FAST[2:], "other_obs_sigma:0.3"],
}


def _cli(tmp_path, *args):
    return [sys.executable, "-m", "sb3_marl.zoo", "-f", str(tmp_path / "logs"), *args]


def _params(path):
    _, params, _ = load_from_zip_file(str(path), device="cpu")
    return list(params["policy"].values())


def _checkpointed(run_dir, step: int) -> bool:
    """A checkpoint at ``step`` env steps or later is written (its state file comes last)."""
    return any(int(p.name.split("_")[2]) >= step for p in run_dir.glob("rl_model_*_steps.state.pkl"))


@pytest.mark.slow
@pytest.mark.parametrize("algo", list(RESUME_CASES))
def test_resume_after_kill_gives_the_results_of_a_straight_run(tmp_path, algo):
    args = RESUME_CASES[algo]
    task = args[1]
    subprocess.run(_cli(tmp_path, *args, "--run-name", "straight"), check=True, timeout=300)
    proc = subprocess.Popen(_cli(tmp_path, *args, "--run-name", "killed"))
    killed = tmp_path / "logs" / algo / "killed"
    deadline = time.time() + 240
    while not _checkpointed(killed, 2000) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (killed / f"{task}.zip").exists(), "the run finished before it could be killed"
    subprocess.run(_cli(tmp_path, "--resume", str(killed)), check=True, timeout=300)
    straight = tmp_path / "logs" / algo / "straight"
    a, b = np.load(straight / "evaluations.npz"), np.load(killed / "evaluations.npz")
    for key in ("timesteps", "results", "ep_lengths", "successes"):
        np.testing.assert_array_equal(a[key], b[key])
    for p, q in zip(_params(straight / f"{task}.zip"), _params(killed / f"{task}.zip")):
        assert th.equal(p, q)
    assert len((straight / "monitor.csv").read_text().splitlines()) == len(
        (killed / "monitor.csv").read_text().splitlines()
    )
    # a finished run is not trained again
    out = subprocess.run(_cli(tmp_path, "--resume", str(killed)), capture_output=True, text=True, check=True)
    assert "already finished" in out.stdout


@pytest.mark.slow
def test_ctrl_c_writes_a_checkpoint_and_the_run_continues(tmp_path):
    args = [
        "--task",
        "speaker_listener",
        "--algo",
        "maddpg",
        "-n",
        "30000",
        "--save-freq",
        "0",
        "--eval-freq",
        "0",
        "--run-name",
        "stopped",
        "-v",
        "0",
        *FAST_MADDPG,
    ]
    # A shell starts background jobs (CI in the background too) with SIGINT ignored, and Python then keeps ignoring
    # it: give the child the default disposition so that it gets KeyboardInterrupt as under a terminal.
    proc = subprocess.Popen(
        _cli(tmp_path, *args),
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    run = tmp_path / "logs" / "maddpg" / "stopped"
    deadline = time.time() + 120
    while not (run / "monitor.csv").exists() and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "--resume" in err
    (state,) = glob.glob(str(run / "rl_model_*_steps.state.pkl"))
    step = int(os.path.basename(state).split("_")[2])
    assert step > 0
    assert not (run / "speaker_listener.zip").exists()
    assert cli.main(["--resume", str(run), "-v", "0"]) == 0  # continues to the same total
    model = MADDPG.load(run / "speaker_listener.zip")
    assert model.num_timesteps == 30000 and model._n_updates > 0


def test_trained_agent_continues_and_must_fit(tmp_path, capsys):
    assert zoo(tmp_path, "--task", "spread", "--algo", "maddpg", "-n", "500", "--eval-freq", "0", *FAST_MADDPG) == 0
    model_zip = str(tmp_path / "logs" / "maddpg" / "spread_1" / "spread.zip")
    assert (
        zoo(
            tmp_path,
            "--task",
            "spread",
            "--algo",
            "maddpg",
            "-n",
            "300",
            "--eval-freq",
            "0",
            "-i",
            model_zip,
            "--n-envs",
            "8",
        )
        == 0
    )
    continued = MADDPG.load(tmp_path / "logs" / "maddpg" / "spread_2" / "spread.zip")
    assert continued.num_timesteps == 504 + 304  # n_envs=8: 300 steps are 38 vector steps
    capsys.readouterr()
    assert zoo(tmp_path, "--task", "reference", "--algo", "maddpg", "-n", "300", "-i", model_zip) == 2
    assert "does not fit task 'reference'" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--task", "nope"], "unknown task 'nope'; known tasks: speaker_listener, reference, spread"),
        (["--task", "spread", "--n-envs", "0"], "--n-envs must be >= 1, got 0"),
        (["--task", "spread", "-params", "foo:1"], "-params: unknown key 'foo'; accepted:"),
        (["--task", "spread", "-params", "batch_size"], "-params expects key:value items"),
        (["--task", "spread", "-params", "batch_size:big"], "batch_size must be int, got 'big'"),
        (["--task", "spread", "--other-obs-sigma", "-1"], "other_obs_sigma must be a number >= 0, got -1.0"),
        (["--task", "spread", "--other-act-tau", "0"], "other_act_tau must be None (no action noise) or a number > 0"),
        (["--resume", "/"], "not a zoo run folder"),
        (["--task", "spread", "-i", "missing.zip"], "--trained-agent missing.zip: no such file"),
        (["--task", "spread", "--env-kwargs", "max_cycles:0"], "max_cycles must be a positive integer, got 0"),
    ],
)
def test_user_errors_exit_2_with_a_message(tmp_path, capsys, args, message):
    assert zoo(tmp_path, *args) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_unknown_algo_exits_2(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--task", "spread", "--algo", "ppo"])
    assert exc.value.code == 2
    choices = "'rec_maddpg', 'maddpg', 'rec_maddpg_lstm_actor'"
    assert f"invalid choice: 'ppo' (choose from {choices})" in capsys.readouterr().err


def test_yaml_errors_name_file_line_task_and_key(tmp_path, capsys):
    bad = tmp_path / "bad.yml"
    bad.write_text("spread:\n  batch_size: [1\n")
    assert zoo(tmp_path, "--task", "spread", "-conf", str(bad)) == 2
    assert f"{bad}, line 3: malformed YAML" in capsys.readouterr().err
    bad.write_text("spread:\n  batchsize: 3\n")
    with pytest.raises(ConfigError, match=f"{bad}, task spread: unknown key 'batchsize'"):
        task_hyperparams(str(bad), "spread")
    bad.write_text("spread:\n  use_agent_models: 1\n")
    with pytest.raises(ConfigError, match="task spread: use_agent_models must be bool, got 1"):
        task_hyperparams(str(bad), "spread")
    bad.write_text("default:\n  gamma: 2.0\n")
    assert zoo(tmp_path, "--task", "simple_v3", "-conf", str(bad), "-n", "10") == 2
    assert "gamma must be in [0, 1], got 2.0" in capsys.readouterr().err
    assert zoo(tmp_path, "--task", "spread", "-conf", str(tmp_path / "none.yml")) == 2
    assert "does not exist" in capsys.readouterr().err


def test_thesis_configs_and_policy_kwargs_parsing():
    for algo, batch, buffer in (("maddpg", 1024, 1_000_000), ("rec_maddpg", 256, 50_000)):
        for task in ("speaker_listener", "reference", "spread"):
            hp = task_hyperparams(default_config_file(algo), task)
            assert (hp["batch_size"], hp["buffer_size"], hp["n_timesteps"]) == (batch, buffer, 1_500_000)
            assert hp["use_agent_models"] is True and hp["gamma"] == 0.95 and hp["critic_learning_rate"] == 0.01
    assert parse_policy_kwargs("dict(net_arch=[32, 32], activation_fn=nn.Tanh)", "x") == {
        "net_arch": [32, 32],
        "activation_fn": th.nn.Tanh,
    }
    with pytest.raises(ConfigError, match="is not a dict"):
        parse_policy_kwargs("__import__('os').system('true')", "x")
    with pytest.raises(ConfigError, match="unknown activation_fn 'nn.Foo'"):
        validate_hyperparams({"policy_kwargs": {"activation_fn": "nn.Foo"}}, "x")


def test_enjoy_prints_episodes_and_writes_a_gif(tmp_path, capsys):
    assert (
        zoo(
            tmp_path,
            "--task",
            "speaker_listener",
            "--algo",
            "maddpg",
            "-n",
            "600",
            "--eval-freq",
            "300",
            "--eval-episodes",
            "2",
            "--save-freq",
            "300",
            *FAST_MADDPG,
        )
        == 0
    )
    capsys.readouterr()
    gif = tmp_path / "out.gif"
    logs = str(tmp_path / "logs")
    assert enjoy.main(["--algo", "maddpg", "--task", "speaker_listener", "-f", logs, "-n", "2", "--gif", str(gif)]) == 0
    out = capsys.readouterr().out
    assert "episode 1: return" in out and "episode 2: return" in out and "success rate" in out
    from PIL import Image

    with Image.open(gif) as image:
        assert image.n_frames >= 4 and image.size[0] > 0
    run = str(tmp_path / "logs" / "maddpg" / "speaker_listener_1")
    assert enjoy.main(["--folder", run, "--load-best", "-n", "1"]) == 0
    assert enjoy.main(["--folder", run, "--load-checkpoint", "304", "-n", "1"]) == 0  # 300 env steps: 38 x 8 envs
    capsys.readouterr()
    assert enjoy.main(["--folder", run, "--load-checkpoint", "7"]) == 2
    assert "rl_model_7_steps.zip does not exist; models in" in capsys.readouterr().err
    assert enjoy.main(["--algo", "maddpg", "--task", "spread", "-f", logs]) == 2
    assert "no runs of maddpg on spread" in capsys.readouterr().err


@pytest.mark.parametrize(
    "params", [["batch_size:-5"], ["learning_rate:-1"], ["buffer_size:10"], ["tau:2"], ["model_window:0"]]
)
def test_a_rejected_value_leaves_no_run_folder(tmp_path, capsys, params):
    assert zoo(tmp_path, "--task", "spread", "--algo", "maddpg", "-params", *params) == 2
    assert "Traceback" not in capsys.readouterr().err
    assert not os.path.exists(os.path.join(str(tmp_path), "logs", "maddpg"))  # nothing written, no number used
    assert zoo(tmp_path, "--task", "spread", "--algo", "maddpg", *FAST_MADDPG, "-n", "300", "--eval-freq", "0") == 0
    assert os.listdir(os.path.join(str(tmp_path), "logs", "maddpg")) == ["spread_1"]


def test_a_run_that_cannot_train_says_so_and_config_records_every_hyperparameter(tmp_path, capsys):
    assert zoo(tmp_path, "--task", "speaker_listener", "--algo", "maddpg", "-n", "640", "--eval-freq", "0") == 0
    err = capsys.readouterr().err
    assert "at or before learning_starts = 25,600 (the first update): it will not train" in err
    assert "-params learning_starts:N" in err
    with open(
        os.path.join(str(tmp_path), "logs", "maddpg", "speaker_listener_1", "speaker_listener", "config.yml")
    ) as f:
        config = yaml.safe_load(f)
    # the defaults the YAML does not name, resolved as the model ran with them
    assert config["learning_starts"] == 25_600 and config["critic_inputs"] == "joint"
    assert config["stats_window_size"] == 100 and config["fast_cpu"] is True and config["n_envs"] == 32
    assert config["batch_size"] == 1024 and config["policy_kwargs"]["activation_fn"] == "nn.ReLU"
    assert zoo(tmp_path, "--task", "speaker_listener", "--algo", "maddpg", *FAST_MADDPG, "-n", "400") == 0
    assert "it will not train" not in capsys.readouterr().err


def _unfinish(run_dir):
    """Mark a finished run as interrupted (as a crash after its last checkpoint would leave it)."""
    run_file = os.path.join(run_dir, "run.yml")
    with open(run_file) as f:
        run = yaml.safe_load(f)
    run["finished"] = False
    with open(run_file, "w") as f:
        yaml.safe_dump(run, f)


# --save-replay-buffer: these runs are "unfinished" afterwards, as if interrupted, and resumed from their buffers
SHORT = ["--task", "speaker_listener", "--algo", "maddpg", *FAST_MADDPG, "-n", "1200", "--eval-freq", "400"]
SHORT += ["--save-replay-buffer"]


def test_resume_passes_over_a_damaged_checkpoint_and_reports_it(tmp_path, capsys):
    assert zoo(tmp_path, *SHORT, "--save-freq", "400", "--seed", "1", "--run-name", "straight") == 0
    assert zoo(tmp_path, *SHORT, "--save-freq", "400", "--seed", "1", "--run-name", "damaged") == 0
    run_dir = str(tmp_path / "logs" / "maddpg" / "damaged")
    assert sorted(n for n in os.listdir(run_dir) if "replay_buffer" in n) == [
        "replay_buffer.pkl",
        "replay_buffer.prev.pkl",
    ]
    _unfinish(run_dir)
    with open(os.path.join(run_dir, "replay_buffer.pkl"), "r+b") as f:
        f.truncate(1000)  # the newest checkpoint's buffer (800 env steps), cut short
    capsys.readouterr()
    assert zoo(tmp_path, "--resume", run_dir) == 0
    err = capsys.readouterr().err
    assert "replay_buffer.pkl is damaged" in err and "resuming from the checkpoint before it" in err
    # continued exactly from the 400-step checkpoint: the straight run's results
    a, b = (np.load(tmp_path / "logs" / "maddpg" / name / "evaluations.npz") for name in ("straight", "damaged"))
    for key in ("timesteps", "results", "successes"):
        np.testing.assert_array_equal(a[key], b[key])

    _unfinish(run_dir)  # now both buffers are damaged: a clear error, exit 2, nothing lost
    for name in ("replay_buffer.pkl", "replay_buffer.prev.pkl"):
        with open(os.path.join(run_dir, name), "r+b") as f:
            f.truncate(1000)
    assert zoo(tmp_path, "--resume", run_dir) == 2
    err = capsys.readouterr().err
    assert "replay_buffer.prev.pkl is damaged" in err and "no intact checkpoint is left" in err
    assert "Traceback" not in err and os.path.exists(os.path.join(run_dir, "evaluations.npz"))


def test_resume_before_the_first_checkpoint_starts_over_into_a_new_tensorboard_run(tmp_path, capsys):
    assert zoo(tmp_path, *SHORT, "--save-freq", "0", "--run-name", "early") == 0
    run_dir = str(tmp_path / "logs" / "maddpg" / "early")
    _unfinish(run_dir)
    capsys.readouterr()
    assert zoo(tmp_path, "--resume", run_dir) == 0
    err = capsys.readouterr().err
    assert "has no checkpoint yet: starting it over from env step 0" in err
    tb = tmp_path / "logs" / "tensorboard" / "speaker_listener"
    assert sorted(os.listdir(tb)) == ["MADDPG_early", "MADDPG_early_restart1"]
    assert len(os.listdir(tb / "MADDPG_early")) == 1  # the first attempt's events file stays alone


def test_monitor_csv_reads_with_sb3_and_rl_zoo3(tmp_path, capsys):
    pytest.importorskip("pandas", reason="SB3's load_results needs pandas (the test extra installs it)")
    from stable_baselines3.common.monitor import load_results

    assert zoo(tmp_path, *SHORT, "--save-freq", "400", "--run-name", "run") == 0
    run_dir = tmp_path / "logs" / "maddpg" / "run"
    frame = load_results(str(run_dir))
    assert len(frame) >= 1200 // 25 - 8 and frame["l"].between(1, 25).all() and frame["l"].sum() <= 1200
    assert {"r", "l", "t", "env", "is_success", "return_speaker_0", "return_listener_0"} <= set(frame.columns)
    assert frame["t"].is_monotonic_increasing
    # a resumed run appends, its times still counted from the first start
    _unfinish(run_dir)
    assert zoo(tmp_path, "--resume", str(run_dir)) == 0
    resumed = load_results(str(run_dir))
    assert len(resumed) == len(frame) and resumed["t"].iloc[-1] >= frame["t"].iloc[-1]

    plot_train = pytest.importorskip(
        "rl_zoo3.plots.plot_train", reason="rl_zoo3 is optional: pip install rl_zoo3 to run its plot_train on our logs"
    )
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    argv = ["plot_train", "--algo", "maddpg", "--env", "run", "-f", str(tmp_path / "logs"), "-x", "steps", "-w", "10"]
    shown = []
    old_argv, old_show, sys.argv = sys.argv, plt.show, argv
    plt.show = lambda *a, **k: shown.append(len(plt.gca().lines))
    try:
        plot_train.plot_train()
    finally:
        sys.argv, plt.show = old_argv, old_show
        plt.close("all")
    assert shown == [1]  # one training curve, read from our monitor.csv


def test_console_prints_a_table_per_log_interval_an_eval_line_and_progress(tmp_path, capsys):
    args = ["--task", "speaker_listener", "--algo", "maddpg", *FAST_MADDPG, "-n", "1200", "--eval-freq", "400"]
    assert zoo(tmp_path, *args, "--log-interval", "400", "--save-freq", "0", "-v", "1") == 0
    out = capsys.readouterr().out.splitlines()
    tables = [line for line in out if line.startswith("|    total_timesteps")]
    steps = [int(line.split("|")[2]) for line in tables]
    assert steps == [400, 800, 1200]  # one table per interval, never two for one vector step
    evals = [line for line in out if line.startswith("eval at ")]
    assert [line.split(":")[0] for line in evals] == [
        "eval at 400 env steps",
        "eval at 800 env steps",
        "eval at 1,200 env steps",
    ]
    progress = [line for line in out if "env steps/s, ETA" in line]  # piped: plain lines, no bar
    assert [line.split(" ")[0] for line in progress] == ["400/1,200", "800/1,200", "1,200/1,200"]
    assert len(out) < 150  # three tables of ~35 lines, three eval lines, three progress lines, the header
    assert zoo(tmp_path, *args, "--log-interval", "0") == 2
    assert "--log-interval must be >= 1 env step, got 0" in capsys.readouterr().err


FRAME_STACK = {"supersuit.frame_stack_v1": {"stack_size": 3}}


def test_env_wrapper_from_yaml_frame_stacks_on_the_mpe2_backend_and_resumes(tmp_path, capsys):
    """rl_zoo3's ``env_wrapper`` key: SuperSuit's frame stack in one YAML entry, on the mpe2 path (the batched
    backend applies no wrappers, and the run says so); config.yml keeps it; resume starts new episodes, since a
    frame stack cannot save its state; enjoy rebuilds the wrapped env."""
    conf = tmp_path / "stacked.yml"
    conf.write_text(
        "spread:\n  n_envs: 4\n  learning_starts: 200\n  batch_size: 16\n  model_gradient_steps: 2\n"
        "  env_wrapper:\n    - supersuit.frame_stack_v1: {stack_size: 3}\n"
    )
    args = ["--task", "spread", "--algo", "maddpg", "-conf", str(conf), "-n", "600", "--eval-freq", "300"]
    args += ["--save-replay-buffer"]  # resumed below, as if it had been interrupted
    assert zoo(tmp_path, *args, "--eval-episodes", "2", "--save-freq", "300", "--run-name", "stacked", "-v", "1") == 0
    assert "Env: mpe2 backend (the batched backend cannot apply env_wrapper)" in capsys.readouterr().out
    run_dir = tmp_path / "logs" / "maddpg" / "stacked"
    model = MADDPG.load(run_dir / "spread.zip")
    assert model.observation_space["agent_0"].shape == (3 * 27,)  # three frames of spread's 27 values
    with open(run_dir / "spread" / "config.yml") as f:
        assert yaml.safe_load(f)["env_wrapper"] == [FRAME_STACK]
    with open(run_dir / "rl_model_300_steps.state.pkl", "rb") as f:
        assert __import__("pickle").load(f)["envs"] is None  # no env state claimed that it could not restore

    _unfinish(str(run_dir))
    capsys.readouterr()
    assert zoo(tmp_path, "--resume", str(run_dir)) == 0
    err = capsys.readouterr().err
    assert "the checkpoint at 300 env steps holds no env states" in err and "starts new episodes" in err
    assert "get_state() and set_state(state) methods" in err  # how an own env makes the resume exact
    assert np.load(run_dir / "evaluations.npz")["timesteps"].tolist() == [300, 600]
    assert enjoy.main(["--folder", str(run_dir), "-n", "1"]) == 0


@pytest.mark.parametrize(
    "params, backend, message",
    [
        (["env_wrapper:supersuit.no_such_wrapper_v0"], [], "env_wrapper 'supersuit.no_such_wrapper_v0' cannot be"),
        (["env_wrapper:frame_stack"], [], "env_wrapper entry 'frame_stack' is not a dotted name"),
        (["env_wrapper:{supersuit.frame_stack_v1: 3}"], [], "keyword arguments must be a mapping, got 3"),
        (["env_wrapper:{supersuit.frame_stack_v1: {stack_size: 3}}"], ["--backend", "batched"], "applies no Parallel"),
    ],
)
def test_a_bad_env_wrapper_exits_2_naming_it_and_writes_nothing(tmp_path, capsys, params, backend, message):
    assert zoo(tmp_path, "--task", "spread", "--algo", "maddpg", *backend, "-params", *params) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not os.path.exists(tmp_path / "logs" / "maddpg")


def test_long_runs_compile_the_agent_model_step_short_ones_do_not(tmp_path):
    parser = cli.build_parser()
    for n, expected in ((20_000, False), (299_999, False), (300_000, True), (1_500_000, True)):
        args = parser.parse_args(["--task", "spread", "-n", str(n), "-f", str(tmp_path)])
        assert train.resolve_run(args, parser)["hyperparams"]["compile_agent_models"] is expected
    args = parser.parse_args(["--task", "spread", "-params", "compile_agent_models:False", "-f", str(tmp_path)])
    assert train.resolve_run(args, parser)["hyperparams"]["compile_agent_models"] is False  # the user's choice wins
    assert os.listdir(tmp_path) == []  # resolving a run writes nothing


def test_a_compiling_run_says_so_in_its_header_and_an_eager_one_does_not(tmp_path, capsys):
    # no update round within 200 env steps: nothing compiles, only the header is under test
    common = ["--task", "spread", "--algo", "maddpg", "-n", "200", "--eval-freq", "0", "-f", str(tmp_path / "logs")]
    params = ["-params", "learning_starts:100000", "n_envs:2"]
    assert cli.main([*common, "--run-name", "c", *params, "compile_agent_models:True"]) == 0
    assert "Agent models: compiled update rounds" in capsys.readouterr().out
    assert cli.main([*common, "--run-name", "e", *params, "compile_agent_models:False"]) == 0
    assert "Agent models:" not in capsys.readouterr().out


@pytest.mark.parametrize(
    ("algo", "threads", "expected"),
    [
        ("maddpg", None, 1),  # a second thread does not speed MADDPG's updates up (docs/benchmarks.md)
        ("rec_maddpg", None, min(2, os.cpu_count() or 1)),
        ("rec_maddpg_lstm_actor", None, min(2, os.cpu_count() or 1)),
        ("maddpg", "3", 3),  # the user's choice, set before anything else runs
    ],
)
def test_torch_threads_default_by_algorithm(tmp_path, monkeypatch, capsys, algo, threads, expected):
    calls = []
    monkeypatch.setattr(train.th, "set_num_threads", calls.append)
    args = ["--task", "speaker_listener", "--algo", algo, "-n", "64", "--n-envs", "2", "--eval-freq", "0"]
    assert zoo(tmp_path, *args, *(["--threads", threads] if threads else [])) == 0
    assert calls == [expected]


def test_env_is_rl_zoo3s_name_for_task(tmp_path):
    assert zoo(tmp_path, "--env", "speaker_listener", "--algo", "maddpg", "-n", "64", "--eval-freq", "0") == 0
    assert (tmp_path / "logs" / "maddpg" / "speaker_listener_1" / "speaker_listener.zip").exists()


def test_the_progress_bar_ends_at_the_env_steps_asked_for(monkeypatch):
    from sb3_marl.common.off_policy import EnvStepProgressBar

    seen = []
    end = EnvStepProgressBar._on_training_end

    def record(self):
        seen.append((self.pbar.n, self.pbar.total, self.model.num_timesteps))
        end(self)

    monkeypatch.setattr(EnvStepProgressBar, "_on_training_end", record)
    model = MADDPG("MlpPolicy", "speaker_listener", n_envs=32, learning_starts=100, batch_size=32)
    model.learn(3000, progress_bar=True)
    ((n, total, steps),) = seen
    assert steps == 3008 and n == total == 3000  # 94 vector steps of 32: the bar stops at 3,000


def test_lin_schedules_reach_the_actors_critics_and_agent_models(tmp_path):
    """rl_zoo3's ``lin_X``: X times the progress remaining, for the actors' (SB3's learning_rate), the critics' and
    the agent models' optimizers alike, recorded in config.yml as given."""
    params = ["learning_rate:lin_0.001", "critic_learning_rate:lin_0.01", "model_learning_rate:lin_0.0001"]
    args = ["--task", "speaker_listener", "--algo", "maddpg", "-n", "2000", "--eval-freq", "0", "--run-name", "lin"]
    args += ["--n-envs", "8", "-params", "learning_starts:300", "batch_size:32", "model_gradient_steps:2", *params]
    assert zoo(tmp_path, *args) == 0
    run = tmp_path / "logs" / "maddpg" / "lin"
    config = yaml.safe_load((run / "speaker_listener" / "config.yml").read_text())
    assert (config["learning_rate"], config["critic_learning_rate"], config["model_learning_rate"]) == (
        "lin_0.001",
        "lin_0.01",
        "lin_0.0001",
    )
    loaded = MADDPG.load(run / "speaker_listener.zip")
    assert loaded.critic_lr_schedule(0.5) == pytest.approx(0.005)
    assert loaded.model_lr_schedule(0.5) == pytest.approx(5e-5)
    # the same schedules in the library: after learn, every optimizer is at X times the progress of the last update
    model = MADDPG(
        "MlpPolicy",
        "speaker_listener",
        n_envs=8,
        learning_starts=300,
        batch_size=32,
        model_gradient_steps=2,
        use_agent_models=True,
        **{k: schedule_of(v) for k, v in (p.split(":") for p in params)},
    )
    model.learn(2050)  # the last update at 2,000 env steps: progress remaining 1 - 2000 / 2050
    policy = model.policy
    actor, critic, agent_model = (
        opt.param_groups[0]["lr"] for opt in (policy.actor_optimizer, policy.critic_optimizer, policy.model_optimizer)
    )
    progress = actor / 0.001  # the progress remaining at the last update, by the actors' rate
    assert 0.0 < progress < 0.2
    assert progress == pytest.approx(1 - 2000 / 2050)
    assert critic == pytest.approx(0.01 * progress, rel=1e-9)
    assert agent_model == pytest.approx(1e-4 * progress, rel=1e-9)
    assert zoo(tmp_path, "--task", "speaker_listener", "-n", "10", "-params", "learning_rate:lin_fast") == 2


def test_the_command_line_names_agree_with_the_registries():
    from sb3_marl.envs import BACKENDS, MPE2_TASKS, THESIS_TASKS
    from sb3_marl.zoo import cli
    from sb3_marl.zoo.config import ALGOS, VARIANTS

    assert cli.ALGO_NAMES == (*ALGOS, *VARIANTS)
    assert cli.BACKENDS == BACKENDS and cli.THESIS_TASKS == THESIS_TASKS
    assert cli.mpe2_module_names() == MPE2_TASKS  # read from mpe2's folder, without importing it


@pytest.mark.parametrize(
    "module, args, message",
    [
        ("sb3_marl.zoo", ["--task", "sperad"], "unknown task 'sperad'"),
        ("sb3_marl.zoo", ["--task", "spread", "--n-envs", "0"], "--n-envs must be >= 1, got 0"),
        ("sb3_marl.zoo", ["--task", "spread", "-params", "lr=3"], "-params expects key:value items, got 'lr=3'"),
        ("sb3_marl.zoo", ["--task", "spread", "-optimize", "--n-jobs", "0"], "--n-jobs must be >= 1, got 0"),
        ("sb3_marl.zoo.enjoy", ["--task", "sperad"], "unknown task 'sperad'"),
        ("sb3_marl.zoo.enjoy", ["--task", "spread", "-n", "0"], "--n-episodes must be >= 1, got 0"),
        ("sb3_marl.zoo.sweep", ["--tasks", "sperad"], "unknown task 'sperad'"),
        ("sb3_marl.zoo.report", ["/nonexistent/sweep"], ""),
    ],
)
def test_a_mistake_is_answered_before_torch_and_the_tasks_are_imported(module, args, message):
    """Every zoo command checks its arguments before the heavy imports (torch, SB3, mpe2): a mistake costs no
    import of them."""
    code = (
        "import runpy, sys\n"
        f"sys.argv = [{module!r}, *{args!r}]\n"
        "try:\n"
        f"    runpy.run_module({module!r}, run_name='__main__')\n"
        "except SystemExit as e:\n"
        "    code = e.code\n"
        "heavy = sorted(m for m in ('torch', 'stable_baselines3', 'mpe2') if m in sys.modules)\n"
        "print('HEAVY', heavy, 'CODE', code)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert "HEAVY [] CODE 2" in proc.stdout, proc.stdout + proc.stderr
    assert message in proc.stderr and "Traceback" not in proc.stderr
