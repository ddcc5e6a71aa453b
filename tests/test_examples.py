"""Run every example script as a subprocess with the smallest arguments and check its output."""

from __future__ import annotations

import pathlib
import subprocess
import sys

import pytest

EXAMPLES = pathlib.Path(__file__).resolve().parents[1] / "examples"
TIMEOUT_S = 120


def run_example(script: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(EXAMPLES / script), *args],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        cwd=EXAMPLES.parent,
    )


def check_ok(result: subprocess.CompletedProcess, *expected: str) -> None:
    assert result.returncode == 0, f"exit code {result.returncode}\nstdout:\n{result.stdout}\nstderr:\n{result.stderr}"
    for text in expected:
        assert text in result.stdout, f"{text!r} not in the output:\n{result.stdout}"


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["maddpg", "rec_maddpg", "rec_maddpg_lstm_actor"])
def test_api_train_evaluate_save(algo, tmp_path):
    result = run_example(
        "api_train_evaluate_save.py",
        "--algo",
        algo,
        "--timesteps",
        "600",
        "--n-envs",
        "2",
        "--eval-episodes",
        "2",
        "--save",
        str(tmp_path / "model"),
    )
    check_ok(result, "trained 600 env steps", "mean return over 2 episodes", "success rate over 2 episodes")
    assert "reloaded model on 10 observations: identical" in result.stdout
    assert (tmp_path / "model.zip").is_file()


@pytest.mark.slow
def test_step_parallel_env_with_gif(tmp_path):
    gif = tmp_path / "episode.gif"
    result = run_example("step_parallel_env.py", "--timesteps", "300", "--gif", str(gif))
    check_ok(result, "step  1: rewards speaker_0=", "episode of 25 steps", "episode succeeded: ", "wrote 26 frames")
    assert gif.stat().st_size > 0


@pytest.mark.slow
def test_noise_sweep():
    result = run_example(
        "noise_sweep.py", "--timesteps", "300", "--eval-episodes", "2", "--sigmas", "0,0.4", "--taus", "5"
    )
    check_ok(result, "3 cells", "noise kind", "success rate", "mean return")
    table = result.stdout.splitlines()
    assert any(line.startswith("none ") for line in table)
    assert any(line.startswith("other_obs_sigma  0.4") for line in table)
    assert any(line.startswith("other_act_tau    5") for line in table)


@pytest.mark.slow
def test_custom_pettingzoo_env():
    result = run_example("custom_pettingzoo_env.py", "--timesteps", "300", "--eval-episodes", "2")
    check_ok(
        result,
        "a simple_adversary_v3 ParallelEnv instance",
        'make_vec_env("simple_adversary_v3", n_envs=4)',
        "supersuit.frame_stack_v1(simple_adversary_v3, 2)",
        "mean episode return per agent over 2 episodes: adversary_0=",
    )
    assert result.stdout.count("adversary_0       16  (5,)") == 1  # the stacked observation of the adversary


def test_bad_input_is_a_clear_error():
    result = run_example("noise_sweep.py", "--taus", "0")
    assert result.returncode != 0
    assert "--taus: other_act_tau must be > 0" in result.stderr
    assert "Traceback" not in result.stderr
