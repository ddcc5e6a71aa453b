"""The timed runs of benchmarks/throughput.py: an interrupted run resumes from its checkpoint and computes what a
straight run computes."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))
import machine_info  # noqa: E402
import throughput  # noqa: E402


@pytest.mark.parametrize("algo", ["maddpg", "rec_maddpg"])
def test_timed_run_resumes_to_the_straight_run(tmp_path, algo):
    # 3,000 env steps on spread with the thesis settings, but updates from step 1,000 on (every 100 env steps) and
    # smaller batches; an evaluation every 1,000 steps. Interrupted after the checkpoint at 2,000.
    small = {"learning_starts": 1000, "batch_size": 64 if algo == "maddpg" else 8}
    kwargs = dict(algo=algo, task="spread", steps=3000, n_envs=4, agent_models=True, threads=1, overrides=small)
    straight = throughput.one_run(**kwargs)
    run_dir = str(tmp_path / "run")
    assert throughput.one_run(**kwargs, run_dir=run_dir, checkpoint_freq=1000, stop_after=2000) is None
    assert os.path.exists(os.path.join(run_dir, "replay_buffer.pkl"))
    resumed = throughput.one_run(**kwargs, run_dir=run_dir, checkpoint_freq=1000)
    assert resumed["segments"] == 2 and straight["segments"] == 1
    assert resumed["evaluations"] == straight["evaluations"] == 3
    assert resumed["update_rounds"] == straight["update_rounds"] == 21  # at env steps 1,000, 1,100, ..., 3,000
    assert resumed["final_success"] == straight["final_success"]
    assert resumed["wall_s"] > 0 and resumed["checkpoint_s"] > 0 and straight["checkpoint_s"] == 0
    # every part of the split was timed in both segments' sum
    parts = {"env", "inference", "storage", "updates", "evaluation", "other"}
    assert set(resumed["split_s"]) == set(straight["split_s"]) == parts


@pytest.mark.parametrize("algo", ["maddpg", "rec_maddpg"])
def test_round_parts_partition_the_round_and_leave_its_update_alike(algo):
    import torch as th

    from sb3_marl.zoo.config import ALGOS

    plain_cls = ALGOS[algo]
    policy, _, hp = throughput.thesis_settings(algo, "spread", agent_models=True)
    hp.update(learning_starts=400, batch_size=32 if algo == "maddpg" else 4, model_batch_size=8)
    timer = throughput.Timer()
    timed = throughput.round_parts_algorithm(plain_cls, timer)(policy, "spread", n_envs=4, seed=3, **hp)
    timed.semantics = throughput.TimedSemantics(timed.semantics, timer)
    timed.learn(500)
    plain = plain_cls(policy, "spread", n_envs=4, seed=3, **hp)  # seeds the global generators anew, as timed's did
    plain.learn(500)
    timer.seconds.clear()
    th.manual_seed(7)
    start = throughput.time.perf_counter()
    timer.call("rest", timed.train, 2, timed.batch_size)
    round_s = throughput.time.perf_counter() - start
    th.manual_seed(7)
    plain.train(2, plain.batch_size)
    # the timed class computes the same update as the plain one
    for a, b in zip(timed.policy.parameters(), plain.policy.parameters()):
        assert th.equal(a, b)
    # every part ran, none counts another's time (exclusive parts add up to the whole round)
    parts = set(throughput.ROUND_PARTS) - ({"Q own action"} if algo == "maddpg" else set())
    assert set(timer.seconds) == parts and all(timer.seconds[p] > 0 for p in parts)
    assert sum(timer.seconds.values()) == pytest.approx(round_s, rel=1e-3)


@pytest.mark.slow
def test_timed_run_rows_replace_only_their_own_settings(tmp_path):
    results = tmp_path / "results.json"
    other = {"algo": "rec_maddpg", "agent_models": True, "n_envs": 32, "threads": 2, "steps": 1_500_000, "wall_s": 1}
    same_before = {"algo": "maddpg", "agent_models": False, "n_envs": 4, "threads": 1, "steps": 2000, "wall_s": -1}
    results.write_text(json.dumps({"run": [other, same_before], "env": {"rows": []}}))
    checkpoints = tmp_path / "checkpoints"
    argv = ["run", "--algos", "maddpg", "--agent-models", "off", "--steps", "2000", "--n-envs", "4"]
    argv += ["--results", str(results), "--checkpoint-dir", str(checkpoints), "--checkpoint-freq", "1000"]
    assert throughput.main(argv) == 0
    written = json.loads(results.read_text())
    assert written["env"] == {"rows": []}  # other sections stay
    assert written["commits"] == {"run": machine_info.code_commit()}  # only the section written names its commit
    rows = written["run"]
    assert rows[0] == other and len(rows) == 2
    assert throughput.row_key(rows[1]) == throughput.row_key(same_before) and rows[1]["wall_s"] > 0
    assert rows[1]["evaluations"] == 2 and rows[1]["update_rounds"] == 0  # learning starts at 1024 x 25 steps
    assert rows[1]["commit"] == machine_info.code_commit()
    assert not os.listdir(checkpoints)  # the finished run's checkpoint folder is removed


def test_code_commit_names_head_and_marks_changed_code(tmp_path, monkeypatch):
    monkeypatch.setattr(machine_info, "REPO", str(tmp_path))
    assert machine_info.code_commit() is None  # not a git checkout

    def git(*args: str) -> str:
        ident = ["-c", "user.name=t", "-c", "user.email=t@t"]
        return subprocess.run(["git", "-C", str(tmp_path), *ident, *args], capture_output=True, text=True).stdout

    git("init", "-q")
    (tmp_path / "sb3_marl").mkdir()
    (tmp_path / "sb3_marl" / "algo.py").write_text("x = 1\n")
    (tmp_path / "results.json").write_text("{}")
    git("add", ".")
    git("commit", "-q", "-m", "first")
    head = git("rev-parse", "--short", "HEAD").strip()
    assert len(head) >= 7
    (tmp_path / "results.json").write_text('{"run": []}')  # results are not code
    assert machine_info.code_commit() == head
    (tmp_path / "sb3_marl" / "new.py").write_text("y = 2\n")
    assert machine_info.code_commit() == head + "+changes"
    (tmp_path / "sb3_marl" / "new.py").unlink()
    (tmp_path / "sb3_marl" / "algo.py").write_text("x = 2\n")
    assert machine_info.code_commit() == head + "+changes"
    monkeypatch.setenv("PATH", str(tmp_path / "no-git-here"))  # a machine without git
    assert machine_info.code_commit() is None


@pytest.mark.slow
def test_denormals_section_times_a_checkpointed_and_a_new_model_in_both_float_modes(tmp_path, capsys):
    # a checkpoint at 1,024 env steps (32 copies, as in the YAML the section builds its envs from)
    run_dir = str(tmp_path / "run")
    small = {"learning_starts": 500, "batch_size": 64}
    kwargs = dict(algo="maddpg", task="spread", steps=2000, n_envs=32, agent_models=True, threads=1, overrides=small)
    assert throughput.one_run(**kwargs, run_dir=run_dir, checkpoint_freq=1000, stop_after=1000) is None
    results = tmp_path / "results.json"
    argv = ["denormals", "--trained", run_dir, "--algo", "maddpg", "--repeats", "2", "--results", str(results)]
    assert throughput.main(argv) == 0
    section = json.loads(results.read_text())["denormals"]
    assert section["checkpoint_steps"] == 1024
    # the process that keeps denormals really keeps them in all its threads, the default one flushes them
    assert section["keep_flushes"] is False and section["flush_flushes"] is True
    assert [(r["model"], r["mode"]) for r in section["rows"]] == [
        ("trained", "keep"),
        ("new", "keep"),
        ("trained", "flush"),
        ("new", "flush"),
    ]
    assert all(len(r["round_ms"]) == 2 and min(r["round_ms"]) > 0 for r in section["rows"])
    assert "| trained (1,024 env steps) |" in capsys.readouterr().out


def test_denormals_section_names_a_folder_without_checkpoint(tmp_path):
    with pytest.raises(SystemExit, match="denormals needs --trained DIR.*got '.*empty'"):
        throughput.main(["denormals", "--trained", str(tmp_path / "empty"), "--results", str(tmp_path / "r.json")])


def _finished_run(folder, algo, name, success, steps=(1000, 2000)):
    run_dir = os.path.join(folder, algo, name)
    os.makedirs(os.path.join(run_dir, name.split("_")[0]), exist_ok=True)
    with open(os.path.join(run_dir, "run.yml"), "w") as f:
        f.write("finished: true\n")
    with open(os.path.join(run_dir, "replay_buffer.pkl"), "wb") as f:
        f.write(b"big")
    n = len(steps)
    np.savez(
        os.path.join(run_dir, "evaluations.npz"),
        timesteps=np.array(steps),
        results=np.full((n, 4), -1.0),
        ep_lengths=np.full((n, 4), 25),
        successes=np.stack(
            [np.full(4, 0.0)] * (n - 1) + [np.array([1.0] * int(4 * success) + [0.0] * (4 - int(4 * success)))]
        ),
    )
    return run_dir


def test_campaign_sync_restore_status_and_report(tmp_path, monkeypatch):
    import campaign

    thesis_dir = tmp_path / "thesis"
    monkeypatch.setattr(campaign, "THESIS_DIR", str(thesis_dir))
    monkeypatch.setattr(campaign, "RUNS", str(thesis_dir / "runs"))
    monkeypatch.setattr(campaign, "README", str(tmp_path / "README.md"))  # no block of the repository's README
    logs = str(tmp_path / "logs")
    for seed in range(3):
        _finished_run(logs, "maddpg", f"speaker_listener_obs0.6_s{seed}", 0.25)
        _finished_run(logs, "rec_maddpg", f"speaker_listener_obs0.6_s{seed}", 1.0 if seed else 0.75)
    os.makedirs(os.path.join(logs, "maddpg", "speaker_listener_obs1_s0"))
    with open(os.path.join(logs, "maddpg", "speaker_listener_obs1_s0", "run.yml"), "w") as f:
        f.write("finished: false\n")
    assert campaign.cell_key("speaker_listener_obs0.6_s2") == ("speaker_listener", "obs", 0.6)
    assert campaign.cell_key("spread_none_s0") == ("spread", "none", 0.0)
    assert campaign.cell_key("reference_act5_s1") == ("reference", "act", 5.0)

    assert campaign.main(["sync", "-f", logs]) == 0
    kept = thesis_dir / "runs" / "rec_maddpg" / "speaker_listener_obs0.6_s1"
    assert (kept / "evaluations.npz").exists() and (kept / "run.yml").exists()
    assert not (kept / "replay_buffer.pkl").exists()  # checkpoints and buffers stay out of the repository
    progress = (thesis_dir / "progress.md").read_text()
    total = len(campaign.campaign_runs(logs))  # the grid's runs (docs/results/thesis/campaign.yml)
    assert total >= 42 and f"6 of {total} finished" in progress
    assert "| maddpg | speaker_listener_obs1_s0 | unfinished |" in progress
    # a finished run's trajectory: success at 250k ... (the test's runs evaluate at 100k steps, success 0 then)
    assert "| rec_maddpg | speaker_listener_obs0.6_s1 | finished |" in progress

    fresh = str(tmp_path / "new_machine")  # a new machine: the committed runs come back as finished
    assert campaign.restore(fresh) == 6
    assert sweep_status(os.path.join(fresh, "maddpg", "speaker_listener_obs0.6_s0")) == "finished"

    assert campaign.main(["report"]) == 0
    table = (thesis_dir / "comparison.md").read_text()
    row = next(line for line in table.splitlines() if line.startswith("| speaker_listener | obs sigma = 0.6"))
    assert "0.25 [" in row and "0.92 [" in row and "(3 seeds: 0.25, 0.25, 0.25)" in row and row.endswith("| agrees |")
    assert "| speaker_listener | obs sigma = 1 |" in table and "not yet run" in table
    assert (thesis_dir / "report" / "report.md").exists()


def test_the_thesis_reports_tables_are_those_of_its_runs():
    """Every generated block of README.md and docs/results/thesis/README.md, and comparison.md, recomputed from the
    committed runs: a run added or a verdict rule changed without `campaign.py report` fails here."""
    import campaign

    assert campaign.main(["report", "--check"]) == 0


def test_report_check_names_a_stale_block_and_report_rewrites_it(tmp_path, monkeypatch, capsys):
    import campaign
    import thesis_tables

    text = "intro\n<!-- generated: cells -->\nold\n<!-- end: cells -->\noutro\n"
    path = tmp_path / "README.md"
    path.write_text(text)
    assert thesis_tables.write_blocks(str(path), {"cells": "old"}, check=True) == []
    assert thesis_tables.write_blocks(str(path), {"cells": "new"}, check=True) == ["cells"]
    assert path.read_text() == text  # a check writes nothing
    assert thesis_tables.write_blocks(str(path), {"cells": "new"}, check=False) == ["cells"]
    assert path.read_text() == "intro\n<!-- generated: cells -->\nnew\n<!-- end: cells -->\noutro\n"
    with pytest.raises(ValueError, match="no block 'other'"):
        thesis_tables.write_blocks(str(path), {"other": "x"}, check=True)
    # the whole report: a stale README block makes --check exit 1 and name it
    readme = tmp_path / "main_readme.md"
    readme.write_text(open(campaign.README).read().replace("| task | noise | MADDPG |", "| task | noise | MADDGP |"))
    monkeypatch.setattr(campaign, "README", str(readme))
    capsys.readouterr()
    assert campaign.main(["report", "--check"]) == 1
    assert "main_readme.md: results" in capsys.readouterr().err


def test_the_success_bound_of_table_b2_against_hand_computed_samples():
    """Table B.2's spread p = 0.261 with MADDPG's 10 runs at 0: the largest Rec-MADDPG mean is reached by runs at
    1.00, 0.196 and eight zeros (Welch p of that sample: 0.261); one run at 1 and nine at 0 gives p = 0.343."""
    import thesis_tables
    from scipy.stats import ttest_ind

    bound = thesis_tables.success_bound(0.261, 10)
    sample = [1.0, 10 * bound - 1.0] + [0.0] * 8
    assert ttest_ind(sample, [0.0] * 10, equal_var=False).pvalue == pytest.approx(0.261, abs=5e-4)
    assert bound == pytest.approx(0.1196, abs=5e-4)
    assert ttest_ind([1.0] + [0.0] * 9, [0.0] * 10, equal_var=False).pvalue == pytest.approx(0.343, abs=1e-3)
    assert thesis_tables.max_sd(0.2, 10) == pytest.approx(np.std([1, 1] + [0] * 8, ddof=1))  # two at 1: 0.42
    # any spread of MADDPG's runs loosens the bound
    assert thesis_tables.success_bound(0.261, 10, other_mean=0.02, other_sd=0.03) > bound


def sweep_status(run_dir):
    from sb3_marl.zoo.sweep import run_status

    return run_status(run_dir)


def test_campaign_qerror_semantics_labels():
    """The Q-error table keeps the ablation's selections apart from the code's whole semantics and the text's."""
    import campaign

    assert campaign.semantics_label(None) == "text"
    assert campaign.semantics_label(False) == "text"
    assert campaign.semantics_label(True) == "code"
    assert campaign.semantics_label(["noise"]) == "code: noise"
    assert campaign.semantics_label(["noise", "algorithm"]) == "code: noise+algorithm"
    assert campaign.semantics_label("tasks") == "code: tasks"


def test_campaign_verdicts():
    import campaign

    def row(success, n=3, p=float("nan")):
        return {"final_success": success, "n_seeds": n, "p_final_success_vs_maddpg": p}

    assert campaign.verdict("rec_maddpg", row(0.9, p=0.01), row(0.3)) == "agrees"
    assert campaign.verdict("rec_maddpg", row(0.9, p=0.2), row(0.3)).startswith("agrees (direction")
    assert campaign.verdict("maddpg", row(0.9, p=0.01), row(0.3)) == (
        "differs (opposite; significant: p = 0.01 with 3 and 3 seeds)"
    )
    assert campaign.verdict("maddpg", row(0.9, p=0.2), row(0.3)).startswith("differs (opposite; not significant")
    assert campaign.verdict("maddpg", row(0.38, p=0.98), row(0.383)) == "differs (level: p = 0.98 with 3 and 3 seeds)"
    assert campaign.verdict("none", row(0.5, p=0.6), row(0.45)) == "agrees"
    assert campaign.verdict("rec_maddpg", row(0.9, n=2), row(0.3)) == "not yet run"
    assert campaign.verdict("rec_maddpg", None, row(0.3)) == "not yet run"
    # levels: both algorithms inside the thesis's range, or the cell differs whatever the direction
    assert campaign.verdict("none", row(0.97), row(1.0), levels=(0.9, 1.0)) == "agrees"
    assert campaign.verdict("none", row(0.5, p=0.6), row(0.45), levels=(0.9, 1.0)) == (
        "differs (MADDPG and Rec-MADDPG outside the thesis's 0.9-1)"
    )
    assert campaign.verdict("none", row(0.04), row(0.3), levels=(0.0, 0.1)).startswith("differs (MADDPG outside")
    # no comparison in the thesis: the levels decide, the direction is reported
    spread = campaign.THESIS_LEVELS[("spread", "none", 0.0)]
    assert campaign.THESIS[("spread", "none", 0.0)][0] == "any"
    assert campaign.verdict("any", row(0.24, p=0.3), row(0.45), levels=spread) == (
        "agrees (levels; the thesis compares the two only under noise; here MADDPG higher)"
    )
    assert campaign.verdict("any", row(1.0), row(0.45), levels=spread).startswith("differs (Rec-MADDPG outside")
    # the thesis's success test not significant: ours must not be either
    assert campaign.verdict("none", row(0.9, p=0.01), row(0.3)).startswith("differs (Rec-MADDPG significantly higher")
    # returns where the thesis states the better side (spread tau 5: Rec-MADDPG's, Table B.4)
    assert campaign.THESIS[("spread", "act", 5.0)][0] == "none"
    assert campaign.THESIS_RETURNS[("spread", "act", 5.0)] == "rec_maddpg"

    def with_returns(success, ret, p_s=float("nan"), p_r=float("nan")):
        return {**row(success, p=p_s), "final_return": ret, "p_final_return_vs_maddpg": p_r}

    level = campaign.verdict(
        "none", with_returns(0.48, -21.1, 0.97, 0.99), with_returns(0.47, -21.2), None, "rec_maddpg"
    )
    assert (
        level == "differs (returns level: p = 0.99 with 3 and 3 seeds; the thesis: Rec-MADDPG's significantly better)"
    )
    better = campaign.verdict(
        "none", with_returns(0.1, -8.0, 0.5, 0.001), with_returns(0.05, -20.0), None, "rec_maddpg"
    )
    assert better == "agrees"
    assert campaign.short_verdict(level) == "differs: returns level"
    assert campaign.cell_key("reference_act5_code-noise+algorithm_s2") == ("reference", "act", 5.0)


def test_listener_ablation_shuffles_the_speakers_message_and_nothing_else():
    import listener_ablation

    from sb3_marl.envs import make_vec_env

    # the slice is where the listener reads the speaker's message: a message sent is the one read there
    env = make_vec_env("speaker_listener", n_envs=3, seed=0)
    env.reset()
    actions = np.zeros((3, env.action_space.shape[0]), dtype=np.float32)
    actions[np.arange(3), [0, 1, 2]] = 1.0  # the speaker's 3 message entries come first
    obs = env.step(actions)[0]
    np.testing.assert_array_equal(obs["listener_0"][:, listener_ablation.MESSAGE], np.eye(3))

    seen = {}

    class Capture:
        def predict(self, observation, **kwargs):
            seen.update(observation)
            return None, None

    order = np.array([1, 2, 0])
    listener_ablation.ShuffledMessage(Capture(), order).predict(obs, deterministic=True)
    np.testing.assert_array_equal(seen["speaker_0"], obs["speaker_0"])
    np.testing.assert_array_equal(seen["listener_0"][:, :8], obs["listener_0"][:, :8])
    np.testing.assert_array_equal(seen["listener_0"][:, 8:], np.eye(3)[order])
