"""Own tasks: a researcher's ParallelEnv (examples/own_task.py) through the library, train, resume, enjoy, sweep
and report, by its factory ``own_task:make_env`` and by the name ``--gym-packages own_task`` registers."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
import torch as th
import yaml
from pettingzoo import ParallelEnv
from stable_baselines3.common.save_util import load_from_zip_file

from sb3_marl import MADDPG
from sb3_marl.envs import (
    is_known_task,
    known_tasks,
    make_parallel_env,
    make_vec_env,
    register_task,
    task_factory,
)
from sb3_marl.zoo import cli, enjoy, report, sweep
from sb3_marl.zoo.common import task_folder_name

EXAMPLES = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "examples")
SMALL = ["-params", "learning_starts:200", "batch_size:16", "buffer_size:2000", "train_freq:50"]


@pytest.fixture(autouse=True)
def own_task_importable(monkeypatch):
    """examples/ on the path, as a researcher's package would be (subprocesses too, through PYTHONPATH)."""
    monkeypatch.syspath_prepend(EXAMPLES)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([EXAMPLES, os.environ.get("PYTHONPATH", "")]))


def zoo(tmp_path, *args: str) -> int:
    return cli.main(["-f", str(tmp_path / "logs"), "-v", "0", *args])


def test_an_entry_point_and_a_registered_name_build_the_same_task():
    env = make_parallel_env("own_task:make_env", n_targets=4)
    assert type(env).__name__ == "PointerEnv" and env.n_targets == 4
    import own_task  # registers "pointer"

    assert "pointer" in known_tasks() and is_known_task("own_task:make_env") and not is_known_task("own_task")
    assert task_factory("pointer") is own_task.make_env
    assert task_folder_name("own_task:make_env") == "own_task-make_env"
    vec = make_vec_env("pointer", n_envs=3, seed=0, n_targets=4)
    assert vec.num_envs == 3  # the pointer hears one of 4 messages and the time left
    assert [space.shape for space in vec.observation_space.values()] == [(4,), (5,)]
    # the library takes the name as it takes a thesis task's
    model = MADDPG("MlpPolicy", "pointer", n_envs=2, learning_starts=50, batch_size=8, train_freq=25, seed=0)
    model.learn(200)
    assert model.agent_spec.names == ("guide", "pointer") and model._n_updates > 0


@pytest.mark.parametrize(
    "task, kwargs, message",
    [
        ("no_such_module:make_env", {}, "cannot import module 'no_such_module'"),
        ("own_task:no_such_function", {}, "has no function 'no_such_function'"),
        ("own_task:make_env", {"n_agents": 3}, "does not take 'n_agents'"),
    ],
)
def test_a_bad_own_task_is_a_message_naming_it(task, kwargs, message):
    with pytest.raises(ValueError, match=r".*".join(map(__import__("re").escape, message.split("*")))):
        make_parallel_env(task, **kwargs)


def test_register_task_refuses_built_in_names_and_factories_of_other_things(monkeypatch):
    from sb3_marl.envs import registry

    monkeypatch.setattr(registry, "_REGISTERED", dict(registry._REGISTERED))  # the test's task leaves with it
    with pytest.raises(ValueError, match="built-in task"):
        register_task("spread", lambda: None)
    with pytest.raises(ValueError, match="without '/' or ':'"):
        register_task("a:b", lambda: None)
    register_task("not_a_parallel_env", lambda: object())
    with pytest.raises(TypeError, match="returned object, expected a PettingZoo ParallelEnv"):
        make_parallel_env("not_a_parallel_env")
    assert issubclass(type(make_parallel_env("own_task:make_env")), ParallelEnv)


@pytest.mark.parametrize("algo", ["maddpg", "rec_maddpg"])
def test_zoo_trains_an_entry_point_and_records_it(tmp_path, algo):
    args = ["--task", "own_task:make_env", "--algo", algo, "--env-kwargs", "n_targets:4", "max_cycles:6"]
    rc = zoo(tmp_path, *args, "-n", "600", "--n-envs", "4", "--eval-freq", "300", "--eval-episodes", "5", *SMALL)
    assert rc == 0
    run = tmp_path / "logs" / algo / "own_task-make_env_1"
    for name in ("own_task-make_env.zip", "best_model.zip", "evaluations.npz", "own_task-make_env/config.yml"):
        assert (run / name).exists(), name
    recorded = yaml.safe_load((run / "run.yml").read_text())
    assert recorded["task"] == "own_task:make_env" and recorded["env_kwargs"] == {"n_targets": 4, "max_cycles": 6}
    assert recorded["n_updates"] > 0
    data = np.load(run / "evaluations.npz")
    assert data["ep_lengths"].tolist() == [[6] * 5] * 2  # max_cycles:6 reached the env
    assert set(np.unique(data["successes"])) <= {0.0, 1.0}  # the env's is_success reached the evaluation


@pytest.mark.slow
def test_gym_packages_register_a_task_that_the_yaml_keys_resume_and_enjoy_rebuild(tmp_path, capsys):
    conf = tmp_path / "own.yml"
    base = {"policy": "MlpPolicy", "n_envs": 4, "learning_starts": 200, "buffer_size": 2000, "train_freq": 50}
    conf.write_text(yaml.safe_dump({"pointer": {**base, "batch_size": 16}, "default": {**base, "batch_size": 8}}))
    common = ["--algo", "maddpg", "-conf", str(conf), "-n", "1200", "--eval-freq", "400", "--eval-episodes", "5"]
    common += ["--save-freq", "400", "--seed", "3", "--save-replay-buffer"]
    pointer = ["--gym-packages", "own_task", "--task", "pointer", "--env-kwargs", "n_targets:4", *common]
    assert zoo(tmp_path, *pointer, "--run-name", "straight") == 0
    assert zoo(tmp_path, *pointer, "--run-name", "resumed") == 0
    straight, resumed = tmp_path / "logs" / "maddpg" / "straight", tmp_path / "logs" / "maddpg" / "resumed"
    assert yaml.safe_load((straight / "pointer" / "config.yml").read_text())["batch_size"] == 16  # its own entry
    # the run as a crash after its 800-step checkpoint leaves it, resumed in a fresh process that was told nothing
    # about own_task: run.yml names the module and the task arguments
    for name in ("pointer.zip", "rl_model_1200_steps.zip"):
        (resumed / name).unlink(missing_ok=True)
    run = yaml.safe_load((resumed / "run.yml").read_text())
    assert run["gym_packages"] == ["own_task"]
    run["finished"] = False
    (resumed / "run.yml").write_text(yaml.safe_dump(run))
    evaluations = np.load(resumed / "evaluations.npz")
    np.savez(resumed / "evaluations.npz", **{k: evaluations[k][:2] for k in evaluations.files})
    code = "import sys; from sb3_marl.zoo.cli import main; sys.exit(main(sys.argv[1:]))"
    subprocess.run([sys.executable, "-c", code, "--resume", str(resumed), "-v", "0"], check=True, timeout=300)
    a, b = np.load(straight / "evaluations.npz"), np.load(resumed / "evaluations.npz")
    for key in ("timesteps", "results", "successes"):
        np.testing.assert_array_equal(a[key], b[key])
    for p, q in zip(*(load_from_zip_file(str(r / "pointer.zip"))[1]["policy"].values() for r in (straight, resumed))):
        assert th.equal(p, q)
    # another own task falls back on the file's default entry
    other = ["--task", "own_task:make_env", *common[:-3]]  # without --seed 3 --save-replay-buffer
    assert zoo(tmp_path, *other) == 0
    config = tmp_path / "logs" / "maddpg" / "own_task-make_env_1" / "own_task-make_env" / "config.yml"
    assert yaml.safe_load(config.read_text())["batch_size"] == 8
    # enjoy: by --task (after --gym-packages) and by --folder (the run's own modules imported)
    capsys.readouterr()
    args = ["--algo", "maddpg", "-f", str(tmp_path / "logs"), "-n", "3"]
    assert enjoy.main([*args, "--gym-packages", "own_task", "--task", "pointer", "--exp-id", "0"]) == 2
    assert "no runs of maddpg on pointer" in capsys.readouterr().err  # named runs have no number
    assert enjoy.main([*args, "--task", "own_task:make_env"]) == 0
    out = capsys.readouterr().out
    assert "own_task-make_env.zip: 3 deterministic episodes of own_task:make_env" in out
    assert out.count("episode ") == 3 and "success rate" in out
    assert enjoy.main([*args, "--folder", str(resumed)]) == 0
    assert "(guide=" in capsys.readouterr().out


@pytest.mark.slow
def test_sweep_and_report_take_own_tasks(tmp_path, capsys):
    folder = str(tmp_path / "sweep")
    flags = ["--gym-packages", "own_task", "--tasks", "pointer,own_task:make_env", "--algos", "maddpg"]
    flags += ["--seeds", "0,1", "--other-obs-sigma", "0.5", "-f", folder, "--workers", "2"]
    zoo_flags = ["-n", "400", "--n-envs", "4", "--eval-freq", "200", "--eval-episodes", "4", "--save-freq", "0"]
    assert sweep.main([*flags, *zoo_flags, *SMALL]) == 0
    out = capsys.readouterr().out
    assert "8 runs on local" in out and "done: 8 ok, 0 failed" in out
    assert os.path.isdir(os.path.join(folder, "maddpg", "own_task-make_env_obs0.5_s1"))
    run = yaml.safe_load(open(os.path.join(folder, "maddpg", "pointer_none_s0", "run.yml")))
    assert run["task"] == "pointer" and run["gym_packages"] == ["own_task"] and run["finished"]
    assert report.main([folder]) == 0
    table = open(os.path.join(folder, "report", "report.md")).read()
    assert "## pointer" in table and "## own_task:make_env" in table
    assert os.path.exists(os.path.join(folder, "report", "curves_own_task-make_env_obs.png"))


@pytest.mark.parametrize(
    "args, message",
    [
        (["--task", "no_such_module:make_env"], "cannot import module 'no_such_module'"),
        (["--task", "own_task:make_env", "--env-kwargs", "n_agents:3"], "does not take 'n_agents'"),
        (["--gym-packages", "no_such_package", "--task", "pointer"], "--gym-packages no_such_package: cannot import"),
        (["--gym-packages", "own_task", "--task", "pointr"], "unknown task 'pointr'"),
        (["--task", "pointer"], "unknown task 'pointer'"),  # not registered without --gym-packages
    ],
)
def test_own_task_mistakes_exit_2_with_one_message_and_write_nothing(tmp_path, capsys, args, message):
    code = "import sys; from sb3_marl.zoo.cli import main; sys.exit(main(sys.argv[1:]))"
    proc = subprocess.run(
        [sys.executable, "-c", code, "-f", str(tmp_path / "logs"), *args, "-n", "100"], capture_output=True, text=True
    )
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr and "Traceback" not in proc.stderr
    assert not os.path.exists(tmp_path / "logs" / "rec_maddpg")
