"""The rough edges a new user met (issue 53): mistakes answered before the heavy imports, own tasks in enjoy and as
AEC envs, the finished-run and wrong-algorithm messages."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch as th
from pettingzoo.utils.conversions import parallel_to_aec

from sb3_marl import MADDPG
from sb3_marl.envs import MultiAgentEnv, make_parallel_env, register_task
from sb3_marl.zoo import cli, enjoy
from sb3_marl.zoo.config import constructor_types
from sb3_marl.zoo.params import CONSTRUCTOR_TYPES, PARAM_TYPES, POLICY_KWARGS, RUN_KEYS

EXAMPLES = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "examples")
SMALL = ["-params", "learning_starts:200", "batch_size:16", "buffer_size:2000", "train_freq:50"]


@pytest.fixture(autouse=True)
def own_task_importable(monkeypatch):
    monkeypatch.syspath_prepend(EXAMPLES)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([EXAMPLES, os.environ.get("PYTHONPATH", "")]))


def zoo(tmp_path, *args: str) -> int:
    return cli.main(["-f", str(tmp_path / "logs"), "-v", "0", *args])


# -- 5. mistakes answered before torch is imported -----------------------------------------------------------------
@pytest.mark.parametrize(
    "args, message",
    [
        (["-params", "batch_size:abc"], "-params: batch_size must be int, got 'abc'"),
        (["-params", "no_such_key:1"], "-params: unknown key 'no_such_key'; accepted:"),
        (["-params", "learning_rate:lin_x"], "learning_rate must be int or float or 'lin_<value>'"),
        (["-params", "policy_kwargs:dict(net_arch=[0])"], "net_arch must be a list of positive integers"),
        (["-params", "policy_kwargs:dict(activation_fn=nn.Foo)"], "unknown activation_fn 'Foo'"),
        (["-params", "thesis_code_compat:[noise,foo]"], "thesis_code_compat: unknown name 'foo'"),
        (["--algo", "maddpg", "-params", "thesis_code_compat:target_from_h0"], "an item of Rec-MADDPG only"),
        (["-params", "n_timesteps:0"], "n_timesteps must be >= 1"),
        (["--device", "tpu"], "--device 'tpu' is not a torch device; accepted: auto, cpu, cuda, cuda:N, mps"),
    ],
)
def test_command_line_mistakes_are_answered_before_torch_is_imported(tmp_path, args, message):
    code = (
        "import sys; from sb3_marl.zoo.cli import main; rc = main(sys.argv[1:]); "
        "print('torch imported' if 'torch' in sys.modules else 'torch not imported'); sys.exit(rc)"
    )
    argv = ["--task", "spread", "-f", str(tmp_path / "logs"), *args]
    proc = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr and "Traceback" not in proc.stderr
    assert proc.stdout.strip() == "torch not imported"
    assert not (tmp_path / "logs").exists()


def test_the_light_parameter_table_is_the_constructors():
    assert CONSTRUCTOR_TYPES.keys() == constructor_types().keys()
    assert PARAM_TYPES == {**constructor_types(), **RUN_KEYS}  # what the YAML checks accepted before
    import inspect

    from sb3_marl.maddpg.policies import MADDPGPolicy
    from sb3_marl.rec_maddpg.policies import MlpLstmPolicy

    accepted = set(inspect.signature(MADDPGPolicy.__init__).parameters)
    accepted |= set(inspect.signature(MlpLstmPolicy.__init__).parameters)
    assert set(POLICY_KWARGS) <= accepted


@pytest.mark.skipif(th.cuda.is_available(), reason="checks the warning of a machine without CUDA")
def test_device_cuda_without_cuda_says_it_runs_on_the_cpu(tmp_path, capsys):
    args = ["--task", "speaker_listener", "--algo", "maddpg", "-n", "64", "--n-envs", "4", "--device", "cuda"]
    assert zoo(tmp_path, *args, "--eval-freq", "0") == 0
    err = capsys.readouterr().err
    assert "warning: --device cuda: torch sees no CUDA device here, so the run goes on on the CPU" in err


# -- 6. own tasks -------------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_enjoy_by_task_name_reads_the_runs_gym_packages(tmp_path):
    """A fresh process told nothing of own_task: enjoy --task pointer finds the run and imports what run.yml names."""
    args = ["--gym-packages", "own_task", "--task", "pointer", "--algo", "maddpg", "-n", "300", "--n-envs", "2"]
    assert zoo(tmp_path, *args, "--eval-freq", "0", *SMALL) == 0
    code = "import sys; from sb3_marl.zoo.enjoy import main; sys.exit(main(sys.argv[1:]))"
    argv = ["--algo", "maddpg", "--task", "pointer", "-f", str(tmp_path / "logs"), "-n", "2"]
    proc = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "2 deterministic episodes of pointer" in proc.stdout
    # an unknown task with no runs is still named as unknown
    proc = subprocess.run(
        [sys.executable, "-c", code, "--task", "no_such_task", "-f", str(tmp_path / "logs")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "unknown task 'no_such_task'" in proc.stderr


def make_without_render_mode(max_cycles: int = 6):
    import own_task

    return own_task.make_env(max_cycles=max_cycles)


def test_enjoy_gif_of_a_factory_without_render_mode_names_only_that_and_how_to_add_it(tmp_path, capsys):
    task = "test_rough_edges:make_without_render_mode"  # the entry point of the factory above
    assert zoo(tmp_path, "--task", task, "--algo", "maddpg", "-n", "100", "--n-envs", "2", "--eval-freq", "0") == 0
    capsys.readouterr()
    gif = str(tmp_path / "a.gif")
    assert enjoy.main(["--algo", "maddpg", "--task", task, "-f", str(tmp_path / "logs"), "--gif", gif]) == 2
    err = capsys.readouterr().err
    assert "does not take 'render_mode'" in err and "max_cycles" not in err.split("does not take")[1]
    assert "give the factory a render_mode=None argument and pass it on to the env" in err


def test_an_aec_env_is_taken_through_aec_to_parallel(monkeypatch):
    from sb3_marl.envs import registry

    monkeypatch.setattr(registry, "_REGISTERED", dict(registry._REGISTERED))
    aec = parallel_to_aec(make_parallel_env("speaker_listener"))
    env = MultiAgentEnv(aec)
    assert env.agent_spec.names == ("speaker_0", "listener_0")
    obs, _ = env.reset(seed=0)
    _, reward, *_ = env.step(env.action_space.sample())
    assert isinstance(reward, float)
    register_task("aec_task", lambda: parallel_to_aec(make_parallel_env("speaker_listener")))
    model = MADDPG("MlpPolicy", "aec_task", n_envs=2, learning_starts=50, batch_size=8, train_freq=25, seed=0)
    model.learn(100)
    assert model._n_updates > 0
    model = MADDPG("MlpPolicy", parallel_to_aec(make_parallel_env("speaker_listener")), learning_starts=10**6)
    assert model.agent_spec.names == ("speaker_0", "listener_0")


# -- 9. smaller ---------------------------------------------------------------------------------------------------
def test_a_wrong_algorithm_trained_agent_names_the_zoo_algo(tmp_path, capsys):
    assert zoo(tmp_path, "--task", "speaker_listener", "--algo", "maddpg", "-n", "64", "--eval-freq", "0") == 0
    model = tmp_path / "logs" / "maddpg" / "speaker_listener_1" / "speaker_listener.zip"
    capsys.readouterr()
    assert zoo(tmp_path, "--task", "speaker_listener", "--algo", "rec_maddpg", "-i", str(model), "-n", "64") == 2
    err = capsys.readouterr().err
    assert "holds a MADDPG model, not a RecMADDPG one: train it further with --algo maddpg" in err
    assert ".load" not in err


def test_resume_of_a_finished_run_with_n_says_how_to_train_further(tmp_path, capsys):
    assert zoo(tmp_path, "--task", "speaker_listener", "--algo", "maddpg", "-n", "64", "--eval-freq", "0") == 0
    run = tmp_path / "logs" / "maddpg" / "speaker_listener_1"
    capsys.readouterr()
    assert zoo(tmp_path, "--resume", str(run), "-n", "40000") == 0
    out = capsys.readouterr().out
    assert "already finished; nothing to do (-n 40,000 is not added to a finished run)" in out
    assert f"--algo maddpg --task speaker_listener -i {run / 'speaker_listener.zip'} -n N" in out


# -- 7. own envs in subprocesses ----------------------------------------------------------------------------------
class Killed(BaseException):
    """A kill -9 after a checkpoint."""


@pytest.mark.slow
def test_vec_env_subproc_runs_a_registered_own_task_records_it_and_resumes_exactly(tmp_path, monkeypatch):
    import numpy as np
    import yaml

    from sb3_marl.zoo import checkpoint as ckpt

    args = ["--gym-packages", "own_task", "--task", "pointer", "--algo", "maddpg", "-n", "600", "--n-envs", "2"]
    args += ["--seed", "1", "--eval-freq", "200", "--eval-episodes", "4", "--save-freq", "200", *SMALL]
    assert zoo(tmp_path, *args, "--run-name", "straight") == 0  # in one process
    save = ckpt.save_checkpoint

    def save_then_die(model, run_dir, *a, **k):
        written = save(model, run_dir, *a, **k)
        if model.num_timesteps >= 400:
            raise Killed
        return written

    with monkeypatch.context() as patch:
        patch.setattr(ckpt, "save_checkpoint", save_then_die)
        with pytest.raises(Killed):
            zoo(tmp_path, *args, "--vec-env", "subproc", "--run-name", "sub")
    run = tmp_path / "logs" / "maddpg" / "sub"
    assert yaml.safe_load((run / "run.yml").read_text())["vec_env"] == "subproc"
    assert zoo(tmp_path, "--resume", str(run)) == 0  # in subprocesses again, from the envs' states
    a, b = (np.load(tmp_path / "logs" / "maddpg" / name / "evaluations.npz") for name in ("straight", "sub"))
    for key in ("timesteps", "results", "successes"):
        np.testing.assert_array_equal(a[key], b[key])
    monitor = [
        (tmp_path / "logs" / "maddpg" / n / "monitor.csv").read_text().splitlines()[2:] for n in ("straight", "sub")
    ]
    assert [r.split(",")[:2] for r in monitor[0]] == [r.split(",")[:2] for r in monitor[1]]
