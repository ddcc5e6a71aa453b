"""``-optimize``: Optuna studies on a tiny budget, their storage, pruning, processes, reports and search spaces."""

from __future__ import annotations

import csv
import os
import sys

import pytest
import yaml

optuna = pytest.importorskip("optuna", reason="-optimize needs Optuna (pip install 'sb3-marl[tune]')")

from optuna.trial import FixedTrial  # noqa: E402

from sb3_marl.zoo import cli, optimize, train  # noqa: E402
from sb3_marl.zoo.hyperparams_opt import NET_ARCHS, sample_maddpg_params, sample_rec_maddpg_params  # noqa: E402

EXAMPLES = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "examples")
TINY = ["-n", "600", "--n-envs", "4", "--eval-episodes", "4", "-params", "learning_starts:100", "buffer_size:2000"]
TASK = ["--gym-packages", "own_task", "--task", "pointer", "--algo", "maddpg"]


@pytest.fixture(autouse=True)
def own_task_importable(monkeypatch):
    monkeypatch.syspath_prepend(EXAMPLES)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([EXAMPLES, os.environ.get("PYTHONPATH", "")]))


def tune(tmp_path, *args: str) -> int:
    return cli.main(["-f", str(tmp_path / "logs"), "-optimize", "--seed", "0", *TASK, *TINY, *args])


def trials(tmp_path, study: str = "maddpg_pointer") -> list[dict[str, str]]:
    with open(tmp_path / "logs" / "maddpg" / "optimize" / study / "trials.csv") as f:
        return list(csv.DictReader(f))


def test_a_study_continues_from_its_storage_and_its_best_entry_trains(tmp_path, capsys):
    assert tune(tmp_path, "--n-trials", "2", "--n-evaluations", "2") == 0
    assert [row["state"] for row in trials(tmp_path)] == ["COMPLETE", "COMPLETE"]
    # the same command continues the study (its journal file in the study's folder)
    assert tune(tmp_path, "--n-trials", "1", "--n-evaluations", "2") == 0
    rows = trials(tmp_path)
    assert [row["number"] for row in rows] == ["0", "1", "2"] and all(row["evaluations"] == "2" for row in rows)
    assert "the study maddpg_pointer holds 2 finished trial(s)" in capsys.readouterr().out
    drawn = [
        {k: v for k, v in row.items() if k not in ("number", "state", "value", "duration_s", "evaluations")}
        for row in rows
    ]
    assert drawn[2] not in drawn[:2]  # the continued study (same --seed) draws anew, not trial 0's values again
    # --max-total-trials counts every call's trials
    assert tune(tmp_path, "--n-trials", "5", "--n-evaluations", "2", "--max-total-trials", "3") == 0
    assert len(trials(tmp_path)) == 3 and "0 trial(s) of 600 env steps" in capsys.readouterr().out
    best_file = tmp_path / "logs" / "maddpg" / "optimize" / "maddpg_pointer" / "best.yml"
    text = best_file.read_text()
    best = max(rows, key=lambda row: float(row["value"]))
    assert f"# best trial {best['number']} of study maddpg_pointer" in text
    assert "--gym-packages own_task --task pointer --algo maddpg -conf" in text
    entry = yaml.safe_load(text)["pointer"]
    assert entry["learning_rate"] == pytest.approx(float(best["learning_rate"]))
    assert entry["policy_kwargs"]["net_arch"] == NET_ARCHS[best["net_arch"]]
    assert entry["learning_starts"] == 100 and "compile_agent_models" not in entry  # -params kept; length decides
    # the zoo trains it as it is
    args = ["-f", str(tmp_path / "logs"), "-v", "0", *TASK, "-conf", str(best_file), "--eval-freq", "0"]
    assert cli.main(args) == 0
    config = yaml.safe_load((tmp_path / "logs" / "maddpg" / "pointer_1" / "pointer" / "config.yml").read_text())
    assert config["learning_rate"] == pytest.approx(entry["learning_rate"]) and config["n_timesteps"] == 600


def test_a_pruned_trial_stops_at_its_evaluation_and_a_study_of_another_task_is_refused(tmp_path, monkeypatch, capsys):
    calls = []

    def prune_the_second_trial(trial):
        calls.append(trial.number)
        return trial.number == 1

    monkeypatch.setattr(optuna.trial.Trial, "should_prune", prune_the_second_trial)
    assert tune(tmp_path, "--n-trials", "2", "--n-evaluations", "3", "--sampler", "random") == 0
    rows = trials(tmp_path)
    assert [(row["state"], row["evaluations"]) for row in rows] == [("COMPLETE", "3"), ("PRUNED", "1")]
    assert calls == [0, 0, 0, 1]  # asked after every evaluation, and no more once pruned
    assert "trial 1: pruned at evaluation 1" in capsys.readouterr().out
    # the same study name for another task
    args = ["-f", str(tmp_path / "logs"), "-optimize", "--task", "own_task:make_env", "--algo", "maddpg"]
    assert cli.main([*args, *TINY, "--study-name", "maddpg_pointer", "--n-trials", "1"]) == 2
    err = capsys.readouterr().err
    assert "study 'maddpg_pointer'" in err and "start another with --study-name" in err and "Traceback" not in err


@pytest.mark.slow
def test_n_jobs_runs_the_trials_in_processes_on_one_storage(tmp_path, capsys):
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    assert tune(tmp_path, "--n-trials", "3", "--n-jobs", "2", "--storage", storage, "--study-name", "shared") == 0
    rows = trials(tmp_path, "shared")
    assert sorted(row["state"] for row in rows) == ["COMPLETE"] * 3
    study = optuna.load_study(study_name="shared", storage=storage)
    assert study.user_attrs == {"task": "pointer", "algo": "maddpg", "n_timesteps": 600, "metric": "return"}


def test_the_drawn_values_reach_the_model(tmp_path, monkeypatch):
    """A FixedTrial's values as the trained model's hyperparameters: rates, batch, networks, LSTM, agent models."""
    args = cli.build_parser().parse_args(
        ["-optimize", "--task", "own_task:make_env", "--algo", "rec_maddpg", "-n", "300", "--n-envs", "2"]
        + ["-params", "learning_starts:50", "buffer_size:100"]
    )
    algo, base, _, env_kwargs = train.resolve_hyperparams(args)
    tuning = optimize.Tuning(
        task=args.task, algo=algo, label="rec_maddpg", base=base, env_kwargs=env_kwargs, gym_packages=[],
        n_timesteps=300, n_evaluations=1, eval_episodes=2, metric="success", seed=0, device="cpu", backend="auto",
        storage="", study_name="s", sampler="tpe", pruner="none", n_startup_trials=0, max_total_trials=None,
        tensorboard_dir=None, verbose=0,
    )  # fmt: skip
    params = {
        "learning_rate": 0.002, "critic_learning_rate": 0.003, "gamma": 0.9, "tau": 0.05, "train_freq": 25,
        "gumbel_temperature": 0.5, "net_arch": "big", "use_agent_models": True, "model_learning_rate": 2e-4,
        "model_gradient_steps": 5, "batch_size": 32, "lstm_hidden_size": 128,
    }  # fmt: skip
    built = []
    real_build = optimize.build_model
    monkeypatch.setattr(optimize, "build_model", lambda *a, **k: built.append(real_build(*a, **k)) or built[-1])
    value = optimize.objective(tuning, FixedTrial(params))
    assert 0.0 <= value <= 1.0  # the success rate
    model = built[0]
    assert (model.learning_rate, model.critic_learning_rate, model.gamma, model.tau) == (0.002, 0.003, 0.9, 0.05)
    assert model.train_freq.frequency == 25 and model.batch_size == 32 and model.gumbel_temperature == 0.5
    assert model.use_agent_models and model.model_learning_rate == 2e-4 and model.model_gradient_steps == 5
    assert model.policy_kwargs["net_arch"] == [256, 256] and model.policy_kwargs["lstm_hidden_size"] == 128
    assert model.policy.actors.weights[1].shape[1:] == (256, 256)  # the agents' stacked actor layers
    assert model.policy.actor_optimizer.param_groups[0]["lr"] == 0.002  # reached the optimizers too
    assert model.policy.critic_optimizer.param_groups[0]["lr"] == 0.003


def test_search_spaces_draw_agent_model_settings_only_where_used_and_rec_maddpg_episodes():
    fixed = {"learning_rate": 1e-3, "critic_learning_rate": 1e-2, "gamma": 0.95, "tau": 0.01, "train_freq": 100}
    fixed |= {"gumbel_temperature": 1.0, "net_arch": "small", "use_agent_models": False, "batch_size": 1024}
    params = sample_maddpg_params(FixedTrial(fixed))
    assert params["use_agent_models"] is False and "model_learning_rate" not in params
    assert params["policy_kwargs"] == {"net_arch": [64, 64]} and params["batch_size"] == 1024
    rec = sample_rec_maddpg_params(FixedTrial({**fixed, "batch_size": 256, "lstm_hidden_size": 64}))
    assert rec["policy_kwargs"] == {"net_arch": [64, 64], "lstm_hidden_size": 64} and rec["batch_size"] == 256


def test_optimize_mistakes_are_one_message(tmp_path, monkeypatch, capsys):
    assert tune(tmp_path, "--n-trials", "0") == 2
    assert "--n-trials must be >= 1, got 0" in capsys.readouterr().err
    assert tune(tmp_path, "--n-evaluations", "601") == 2
    assert "--n-evaluations 601 is more than the trial's 600 env steps" in capsys.readouterr().err
    assert tune(tmp_path, "--resume", str(tmp_path)) == 2
    assert "takes no --resume" in capsys.readouterr().err
    # a trial that would make no update fails with one line, and the study goes on
    assert tune(tmp_path, "--n-trials", "1", "--study-name", "late", "-params", "learning_starts:600") == 0
    out = capsys.readouterr().out
    assert "trial 0: failed: learning_starts = 600" in out and "set -params learning_starts:N below -n" in out
    assert [row["state"] for row in trials(tmp_path, "late")] == ["FAIL"]
    monkeypatch.setitem(sys.modules, "optuna", None)  # as if not installed
    assert tune(tmp_path) == 2
    assert "-optimize needs Optuna: pip install 'sb3-marl[tune]'" in capsys.readouterr().err
