"""Sweeps and their report: the grid, the local pool, skipping and failures, the statistics, the figures."""

from __future__ import annotations

import argparse
import csv
import os

import numpy as np
import pytest
import torch as th
import yaml
from gymnasium import spaces
from scipy import stats
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv
from toy_envs import FiveStepEnv

from sb3_marl import MADDPG, RecMADDPG
from sb3_marl.envs import MultiAgentEnv
from sb3_marl.zoo import cli, qerror, report, sweep
from sb3_marl.zoo.stats import bootstrap_ci, welch_t_test


def test_bootstrap_ci_by_hand():
    sample = [0.2, 0.5, 0.9, 1.0, 0.4]
    mean, low, high = bootstrap_ci(sample, n_resamples=10_000, seed=7)
    # the same resamples by hand: indices from a seeded generator, then the pivotal (basic) interval
    rng = np.random.default_rng(7)
    means = np.asarray(sample)[rng.integers(0, 5, size=(10_000, 5))].mean(axis=1)
    q_low, q_high = np.quantile(means, [0.025, 0.975])
    assert mean == pytest.approx(0.6)
    assert low == pytest.approx(2 * 0.6 - q_high) and high == pytest.approx(2 * 0.6 - q_low)
    assert low < mean < high
    assert bootstrap_ci(sample, seed=7) == bootstrap_ci(sample, seed=7)  # seeded
    assert bootstrap_ci([0.3, 0.3, 0.3]) == (pytest.approx(0.3), pytest.approx(0.3), pytest.approx(0.3))
    with pytest.raises(ValueError, match="at least one value"):
        bootstrap_ci([])


def test_welch_t_test_equals_scipy_and_the_formula():
    a, b = [0.9, 1.0, 0.8, 0.95], [0.1, 0.4, 0.3]
    t, p = welch_t_test(a, b)
    expected = stats.ttest_ind(a, b, equal_var=False)
    assert (t, p) == (pytest.approx(expected.statistic), pytest.approx(expected.pvalue))
    va, vb = np.var(a, ddof=1) / 4, np.var(b, ddof=1) / 3
    assert t == pytest.approx((np.mean(a) - np.mean(b)) / np.sqrt(va + vb))
    assert np.isnan(welch_t_test([1.0], [0.0, 1.0])[1])
    assert np.isnan(welch_t_test([1.0, 1.0], [1.0, 1.0])[1])


def test_grid_is_the_union_of_the_noise_kinds():
    cells = sweep.grid(["spread"], ["maddpg", "rec_maddpg"], [0, 1, 2], [0.2, 0.4], [2.0, 5.0])
    kinds = sorted({(c.noise_kind, c.noise_level) for c in cells})
    assert kinds == [("act", 2.0), ("act", 5.0), ("none", 0.0), ("obs", 0.2), ("obs", 0.4)]
    assert len(cells) == 5 * 2 * 3
    names = {c.name for c in cells}
    assert "spread_obs0.4_s2" in names and "spread_act5_s0" in names and "spread_none_s1" in names
    act = next(c for c in cells if c.noise_kind == "act")
    assert act.zoo_args()[-2:] == ["--other-act-tau", "2.0"]


FAST = [
    "--n-envs",
    "8",
    "-n",
    "1200",
    "--eval-freq",
    "400",
    "--eval-episodes",
    "3",
    "--save-freq",
    "0",
    "-params",
    "learning_starts:300",
    "batch_size:16",
    "buffer_size:1000",
    "model_gradient_steps:1",
]


@pytest.mark.slow
def test_env_backend_reaches_every_run(tmp_path):
    folder = str(tmp_path / "sweep")
    args = ["--tasks", "speaker_listener", "--algos", "maddpg", "--seeds", "0", "-f", folder, "--workers", "1"]
    assert sweep.main([*args, "--env-backend", "mpe2", *FAST, "-n", "400"]) == 0
    with open(os.path.join(folder, "maddpg", "speaker_listener_none_s0", "run.yml")) as f:
        assert yaml.safe_load(f)["backend"] == "mpe2"


def _results(folder):
    with open(os.path.join(folder, "sweep_results.csv")) as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["local", "ray"])
def test_tiny_sweep_end_to_end_with_rerun_failure_and_report(tmp_path, capsys, backend):
    if backend == "ray":
        pytest.importorskip("ray", reason="the Ray backend is an optional extra: pip install 'sb3-marl[ray]'")
    folder = str(tmp_path / "sweep")
    grid = "--tasks speaker_listener --algos maddpg,rec_maddpg --seeds 0,1 --other-obs-sigma 0.4".split()
    args = [*grid, "-f", folder, "--workers", "2", "--backend", backend, *FAST]
    # one run folder is broken beforehand (an interrupted run that cannot be resumed): it must fail alone
    broken = os.path.join(folder, "rec_maddpg", "speaker_listener_obs0.4_s1")
    os.makedirs(broken)
    with open(os.path.join(broken, "run.yml"), "w") as f:
        yaml.safe_dump({"finished": False, "hyperparams": {"bad_key": 1}}, f)
    assert sweep.main(args) == 1
    assert f"8 runs on {backend}" in capsys.readouterr().out
    rows = _results(folder)
    assert len(rows) == 8  # 2 seeds x 2 levels (none, obs 0.4) x 2 algos
    failed = [r for r in rows if r["status"].startswith("failed")]
    assert [r["run_dir"] for r in failed] == [broken] and "bad_key" in failed[0]["error"]
    for row in rows:
        if row not in failed:
            assert row["status"] == "finished" and 0.0 <= float(row["final_success"]) <= 1.0
            assert os.path.exists(os.path.join(row["run_dir"], "speaker_listener.zip"))

    # a rerun skips the finished runs (and records the broken one again)
    assert sweep.main(args) == 1
    statuses = sorted(r["status"] for r in _results(folder))
    assert statuses.count("skipped (finished)") == 7

    capsys.readouterr()
    assert report.main([folder]) == 0
    out_dir = os.path.join(folder, "report")
    table = open(os.path.join(out_dir, "report.md")).read()
    assert "| none | 0 | maddpg | 2 |" in table and "| obs | 0.4 | rec_maddpg | 1 |" in table
    one_seed = next(line for line in table.splitlines() if line.startswith("| obs | 0.4 | rec_maddpg | 1 |"))
    assert one_seed.endswith("| - | - |") and "nan" not in table  # no test with a single seed
    with open(os.path.join(out_dir, "report.csv")) as f:
        cells = list(csv.DictReader(f))
    assert len(cells) == 4 and "p_final_return_vs_rec_maddpg" in cells[0]
    none_maddpg = next(c for c in cells if c["algo"] == "maddpg" and c["noise_kind"] == "none")
    finals = [float(r["final_return"]) for r in rows if r["algo"] == "maddpg" and r["noise_kind"] == "none"]
    assert float(none_maddpg["final_return"]) == pytest.approx(np.mean(finals))
    for name in (
        "curves_speaker_listener_obs.png",
        "final_success_speaker_listener_obs.png",
        "final_return_speaker_listener_obs.png",
    ):
        assert os.path.getsize(os.path.join(out_dir, name)) > 5000


def _curve_run(seed: int, timesteps: np.ndarray, success: np.ndarray) -> dict:
    return {
        "task": "reference",
        "algo": "maddpg",
        "noise_kind": "act",
        "noise_level": 5.0,
        "seed": seed,
        "timesteps": timesteps,
        "success_curve": success,
        "final_success": float(success[-1]),
        "final_return": -float(seed),
        "last10_success": float(success[-10:].mean()),
        "last10_return": 0.0,
    }


def test_learning_curves_of_runs_with_other_evaluation_grids_are_aligned_on_env_steps(tmp_path, monkeypatch):
    """A run evaluated every 25,000 env steps and one every 1,000 (the campaign's reference tau = 5 cell): the
    plotted mean is over the runs' evaluations at the same env steps, not at the same evaluation index."""
    coarse = _curve_run(0, np.array([25_024, 50_016, 75_008, 100_000]), np.array([0.1, 0.2, 0.3, 0.4]))
    fine_steps = np.arange(1_000, 100_001, 1_000)
    fine = _curve_run(1, fine_steps, fine_steps / 100_000)
    plotted = []

    def keep_lines(fig, path):
        plotted.extend((line.get_xdata(), line.get_ydata()) for ax in fig.axes for line in ax.get_lines())
        return path

    monkeypatch.setattr(report, "_save", keep_lines)
    runs = [coarse, fine]
    report.write_figures(runs, report.summarize(runs), str(tmp_path))
    steps, mean = plotted[0]  # the learning curve
    np.testing.assert_array_equal(steps, [25_024, 50_016, 75_008, 100_000])
    # the fine run's latest evaluation at or before each step: 25,000, 50,000, 75,000 and 100,000 env steps
    np.testing.assert_allclose(mean, [(0.1 + 0.25) / 2, (0.2 + 0.5) / 2, (0.3 + 0.75) / 2, (0.4 + 1.0) / 2])

    # a run that stopped early ends the grid where it ends; one that starts late gives its first evaluation
    stopped = _curve_run(2, fine_steps[:60], fine_steps[:60] / 100_000)  # last evaluation at 60,000
    late = _curve_run(3, np.array([40_000, 60_000, 80_000, 90_000, 100_000]), np.array([0.5, 0.6, 0.7, 0.8, 0.9]))
    steps, curves = report.aligned_curves([coarse, fine, stopped])
    np.testing.assert_array_equal(steps, [25_024, 50_016])
    np.testing.assert_allclose(curves, [[0.1, 0.2], [0.25, 0.5], [0.25, 0.5]])
    steps, curves = report.aligned_curves([late, coarse])
    np.testing.assert_array_equal(steps, coarse["timesteps"])
    np.testing.assert_allclose(curves, [[0.5, 0.5, 0.6, 0.9], [0.1, 0.2, 0.3, 0.4]])


def test_bad_sweep_arguments(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        sweep.main(["--tasks", "nope", "-f", str(tmp_path)])
    assert exc.value.code == 2 and "unknown task 'nope'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        sweep.main(["--other-act-tau", "0", "-f", str(tmp_path)])
    assert "--other-act-tau levels must be > 0" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        sweep.main(["--seeds", "a,b", "-f", str(tmp_path)])
    assert exc.value.code == 2 and "--seeds must be a comma-separated list of ints" in capsys.readouterr().err
    assert report.main([str(tmp_path / "nothing")]) == 2
    assert "not a sweep folder" in capsys.readouterr().err


class ConstantRewardEnv(FiveStepEnv):
    """Two agents, reward 1 each at every step, 5 steps: the true returns are known."""

    metadata = {"name": "constant_v0"}
    possible_agents = ["a", "b"]

    def observation_space(self, agent):
        return spaces.Box(-1, 1, (2,), np.float32)

    def action_space(self, agent):
        return spaces.Discrete(3)

    def reward(self, actions):
        return 1.0


@pytest.mark.parametrize("algo", [MADDPG, RecMADDPG])
def test_qerror_on_a_toy_case_with_known_returns(algo):
    env = DummyVecEnv([lambda: Monitor(MultiAgentEnv(ConstantRewardEnv())) for _ in range(3)])
    model = algo(list(algo.policy_aliases)[0], env, buffer_size=100, batch_size=4, seed=0, device="cpu")
    returns = np.array([sum(0.95**k for k in range(5 - t)) for t in range(5)])
    np.testing.assert_allclose(qerror.discounted_returns(np.ones((5, 2)), 0.95)[:, 0], returns)
    episodes = qerror.collect_episodes(model, env)
    assert len(episodes) == 3 and all(len(ep["actions"]) == 5 and len(ep["obs"]) == 6 for ep in episodes)
    critics = model.policy.critics  # critics that predict the constant 2.0 everywhere
    heads = (
        [(critics.weights[-1], critics.biases[-1])]
        if algo is MADDPG
        else [(c.head.weight, c.head.bias) for c in critics]
    )
    for weight, bias in heads:
        th.nn.init.zeros_(weight)
        th.nn.init.constant_(bias, 2.0)
    mse, by_steps = qerror.q_errors(model, episodes)
    assert mse == pytest.approx(np.mean((returns - 2.0) ** 2), rel=1e-5)
    # steps until the end: 0 is the last step (R = 1), 4 the first
    np.testing.assert_allclose(by_steps, (returns[::-1] - 2.0) ** 2, rtol=1e-5)


def test_qerror_cli_on_a_zoo_run(tmp_path, capsys):
    logs = str(tmp_path / "logs")
    assert (
        cli.main(
            [
                "-f",
                logs,
                "--task",
                "speaker_listener",
                "--algo",
                "maddpg",
                "-n",
                "400",
                "--eval-freq",
                "0",
                "--save-freq",
                "0",
                "-v",
                "0",
                "-params",
                "learning_starts:100",
                "batch_size:16",
            ]
        )
        == 0
    )
    run = os.path.join(logs, "maddpg", "speaker_listener_1")
    out = str(tmp_path / "q")
    assert qerror.main([run, run, "--episodes", "5", "-o", out]) == 0
    printed = capsys.readouterr().out
    assert "MSE" in printed and "mean MSE" in printed and "over 2 run(s)" in printed
    with open(os.path.join(out, "qerror.csv")) as f:
        (row,) = list(csv.DictReader(f))
    assert row["runs"] == "2" and float(row["mean_mse"]) > 0
    assert os.path.getsize(os.path.join(out, "qerror_vs_steps.png")) > 5000
    assert qerror.main([str(tmp_path)]) == 2


def test_grid_from_a_yaml_file(tmp_path):
    path = tmp_path / "grid.yml"
    path.write_text("tasks: [spread]\nalgos: [maddpg]\nn_seeds: 2\nother_obs_sigma: [0.2, 0.4]\nzoo_args: [-n, 1000]\n")
    parser = sweep.build_parser()
    grid = sweep.grid_from_file(str(path), parser)
    assert grid == {
        "tasks": "spread",
        "algos": "maddpg",
        "n_seeds": 2,
        "other_obs_sigma": "0.2,0.4",
        "zoo_args": ["-n", 1000],
    }
    path.write_text("task: spread\n")
    with pytest.raises(SystemExit):
        sweep.grid_from_file(str(path), parser)


def test_grid_file_groups_run_in_order_seed_by_seed_without_no_noise_cells(tmp_path, capsys):
    path = tmp_path / "campaign.yml"
    path.write_text(
        "zoo_args: [-n, '100']\n"
        "groups:\n"
        "  - {tasks: [speaker_listener], algos: [maddpg, rec_maddpg], seeds: [0, 1], other_obs_sigma: [0.6, 1.0],"
        " skip_no_noise: true}\n"
        "  - {tasks: [spread], algos: [maddpg], n_seeds: 1}\n"
    )
    parser = sweep.build_parser()
    spec = sweep.grid_from_file(str(path), parser)
    assert spec["zoo_args"] == ["-n", "100"]
    defaults = {k: parser.get_default(k) for k in sweep.GRID_KEYS}
    cells = [c for g in spec["groups"] for c in sweep.cells_of(argparse.Namespace(**{**defaults, **g}), parser)]
    assert [(c.algo, c.name) for c in cells] == [
        ("maddpg", "speaker_listener_obs0.6_s0"),
        ("rec_maddpg", "speaker_listener_obs0.6_s0"),
        ("maddpg", "speaker_listener_obs1_s0"),
        ("rec_maddpg", "speaker_listener_obs1_s0"),
        ("maddpg", "speaker_listener_obs0.6_s1"),
        ("rec_maddpg", "speaker_listener_obs0.6_s1"),
        ("maddpg", "speaker_listener_obs1_s1"),
        ("rec_maddpg", "speaker_listener_obs1_s1"),
        ("maddpg", "spread_none_s0"),
    ]
    assert [c.name for c in sweep.grid(["spread"], ["maddpg"], [0], [0.4], [], no_noise=False)] == ["spread_obs0.4_s0"]
    path.write_text("groups:\n  - {tasks: [spread], sigma: [0.6]}\n")
    with pytest.raises(SystemExit) as err:
        sweep.grid_from_file(str(path), parser)
    assert err.value.code == 2
    assert "group 1 must be a mapping with keys from" in capsys.readouterr().err


def test_results_table_keeps_the_rows_of_other_sweeps(tmp_path):
    path = str(tmp_path / "sweep_results.csv")
    first = sweep.grid(["spread"], ["maddpg"], [0, 1], [], [])
    for cell in first:
        cell.results.update(run_dir=cell.run_dir("/logs"), status="finished", final_success=0.5)
    sweep.write_results(first, path)
    # a second sweep into the same folder: one cell in common (not run yet here), one new
    second = sweep.grid(["spread"], ["maddpg"], [1, 2], [], [])
    second[1].results.update(run_dir=second[1].run_dir("/logs"), status="finished", final_success=0.25)
    sweep.write_results(second, path, kept=sweep.read_results(path))
    rows = {os.path.basename(r["run_dir"]) or r["seed"]: r for r in _results(str(tmp_path))}
    assert rows["spread_none_s0"]["final_success"] == "0.5"  # the other sweep's run
    assert rows["spread_none_s1"]["status"] == "finished"  # kept while this sweep has not run it
    assert rows["spread_none_s2"]["final_success"] == "0.25"
    assert len(rows) == 3
    assert sweep.read_results(str(tmp_path / "missing.csv")) == []


class _FakeRay:
    """Just enough of Ray to see what the sweep asks of it (no run is started)."""

    def __init__(self) -> None:
        self.remote_options: dict = {}
        self.passthrough: list = []
        self.results: dict = {}

    def init(self, **kwargs):
        pass

    def remote(self, **options):
        self.remote_options = options
        fake = self

        def wrap(fn):
            class Task:
                @staticmethod
                def remote(cell, log_folder, passthrough, threads):
                    fake.passthrough = passthrough
                    cell.results.update(status="finished", final_success=1.0, final_return=0.0)
                    token = object()
                    fake.results[token] = cell
                    return token

            return Task

        return wrap

    def wait(self, pending, num_returns=1):
        return pending[:1], pending[1:]

    def get(self, token):
        return self.results[token]

    def shutdown(self):
        pass


def test_gpus_per_run_reach_ray_and_the_runs_device(tmp_path, monkeypatch, capsys):
    """Ray hides GPUs from a task that asks for none: --gpus-per-run becomes num_gpus, and the runs get
    --device cuda; the local backend refuses it on a machine without CUDA (exit 2, the reason named)."""
    import sys as _sys

    from sb3_marl.zoo import sweep

    fake = _FakeRay()
    monkeypatch.setitem(_sys.modules, "ray", fake)
    args = ["--tasks", "spread", "--algos", "maddpg", "--seeds", "0", "-f", str(tmp_path / "s"), "--workers", "1"]
    assert sweep.main([*args, "--backend", "ray", "--gpus-per-run", "0.5"]) == 0
    assert fake.remote_options == {"num_cpus": fake.remote_options["num_cpus"], "num_gpus": 0.5}
    assert fake.passthrough[-2:] == ["--device", "cuda"]
    assert sweep.main([*args, "--backend", "ray", "--gpus-per-run", "0.5", "--device", "cuda:1"]) == 0
    assert fake.passthrough.count("--device") == 1 and "cuda:1" in fake.passthrough  # the user's device wins
    if not th.cuda.is_available():
        with pytest.raises(SystemExit) as excinfo:
            sweep.main([*args, "--gpus-per-run", "1"])
        assert excinfo.value.code == 2 and "this machine has no CUDA device" in capsys.readouterr().err


@pytest.mark.slow
def test_a_variant_runs_and_reports_as_an_algorithm_of_its_own(tmp_path, capsys):
    """rec_maddpg_lstm_actor (Rec-MADDPG with recurrent actors) beside rec_maddpg: its own run folders, results
    rows, report rows and test columns."""
    folder = str(tmp_path / "sweep")
    grid = "--tasks speaker_listener --algos rec_maddpg,rec_maddpg_lstm_actor --seeds 0,1".split()
    assert sweep.main([*grid, "-f", folder, "--workers", "2", *FAST, "-n", "600"]) == 0
    rows = _results(folder)
    assert sorted(r["algo"] for r in rows) == ["rec_maddpg"] * 2 + ["rec_maddpg_lstm_actor"] * 2
    with open(os.path.join(folder, "rec_maddpg_lstm_actor", "speaker_listener_none_s0", "run.yml")) as f:
        run = yaml.safe_load(f)
    assert run["algo"] == "rec_maddpg" and run["hyperparams"]["policy_kwargs"]["recurrent_actor"] is True
    capsys.readouterr()
    assert report.main([folder]) == 0
    table = open(os.path.join(folder, "report", "report.md")).read()
    assert "| none | 0 | rec_maddpg | 2 |" in table and "| none | 0 | rec_maddpg_lstm_actor | 2 |" in table
    with open(os.path.join(folder, "report", "report.csv")) as f:
        cells = {c["algo"]: c for c in csv.DictReader(f)}
    assert "p_final_return_vs_rec_maddpg_lstm_actor" in cells["rec_maddpg"]
