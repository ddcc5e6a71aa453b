"""benchmarks/peers.py on our side: the shared evaluation loop, the update schedule, the results table and the
command line. AgileRL's side runs only where AgileRL is importable (its venv: ``benchmarks/.peers_venv``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from mpe2 import simple_speaker_listener_v4

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))
import peers  # noqa: E402


@pytest.fixture(scope="module")
def model():
    return peers.make_ours(seed=0, n_envs=2)


def plain_greedy_return(model, n_episodes: int, seed: int) -> float:
    """The greedy mean-agent return written out: the joint action cut into the agents' soft vectors by hand."""
    env = simple_speaker_listener_v4.parallel_env(continuous_actions=True, max_cycles=25)
    names = env.possible_agents
    sizes = [env.action_space(name).shape[0] for name in names]
    returns = []
    for episode in range(n_episodes):
        observations, _ = env.reset(seed=10_000 + 1_000 * seed + episode)
        episode_return, steps = 0.0, 0
        while env.agents:
            joint, _ = model.predict({n: observations[n] for n in names}, deterministic=True)
            parts = np.split(np.asarray(joint, dtype=np.float32), np.cumsum(sizes)[:-1])
            observations, rewards, _, _, _ = env.step(dict(zip(names, parts)))
            episode_return += sum(rewards[n] for n in names) / len(names)
            steps += 1
        assert steps == 25
        returns.append(episode_return)
    env.close()
    return float(np.mean(returns))


def test_greedy_return_of_a_fresh_model_equals_a_plain_loop(model):
    returns = peers.greedy_returns(peers.ours_act(model), n_episodes=3, seed=1)
    assert len(returns) == 3 and len(set(returns)) == 3  # three different episodes
    assert np.mean(returns) == pytest.approx(plain_greedy_return(model, 3, seed=1), rel=1e-9, abs=1e-9)
    # deterministic: the same episodes give the same returns
    assert peers.greedy_returns(peers.ours_act(model), n_episodes=3, seed=1) == returns


def test_greedy_returns_average_the_agents_rewards():
    # a constant policy: the speaker says nothing, the listener does not move
    def still(observations):
        return {"speaker_0": np.zeros(3, np.float32), "listener_0": np.array([1, 0, 0, 0, 0], np.float32)}

    returns = peers.greedy_returns(still, n_episodes=2, seed=0)
    env = simple_speaker_listener_v4.parallel_env(continuous_actions=True, max_cycles=25)
    observations, _ = env.reset(seed=10_000)
    first = 0.0
    while env.agents:
        _, rewards, _, _, _ = env.step(still(observations))
        first += np.mean(list(rewards.values()))
    env.close()
    assert returns[0] == pytest.approx(first)


def test_update_rounds_follow_our_schedule(model):
    # 300k env steps: rounds at 25,600, 25,700, ..., 300,000
    assert peers.updates_due(0, 300_000, 100, 25_600) == 2745
    # counted per vector step of 8 (AgileRL's copies) or 32 (ours), the same rounds
    for n_envs in (8, 32):
        counted = sum(peers.updates_due(s, s + n_envs, 100, 25_600) for s in range(0, 300_000, n_envs))
        assert counted == 2745
    # the rule of MADDPG.learn
    assert model.learning_starts == 25_600 and model.train_freq.frequency == 100
    for before, after in [(0, 25_599), (25_500, 25_632), (25_600, 25_700), (40_000, 40_099), (99_968, 100_000)]:
        assert peers.updates_due(before, after, 100, 25_600) == model._updates_due(before, after)


def row(library: str, seed: int, steps: int, wall_s: float = 2.0, update_s: float | None = 1.5) -> dict:
    return peers.make_row(library, "1.0", seed, steps, 4, wall_s, 3, [-20.0, -30.0], update_s=update_s)


def test_rows_and_the_markdown_table():
    ours = row("sb3_marl", 0, 3000)
    assert ours["env_steps_per_s"] == 1500.0 and ours["final_greedy_return"] == -25.0 and ours["eval_episodes"] == 2
    assert ours["greedy_return_std"] == 5.0 and ours["torch_threads"] >= 1
    assert {"machine", "commit", "n_envs", "wall_s", "version", "learning_starts"} <= set(ours)
    assert ours["update_s"] == 1.5
    table = peers.markdown_table([ours, row("agilerl", 0, 3000, wall_s=6.0, update_s=None)]).splitlines()
    assert len(table) == 4 and table[0].startswith("| library | version | seed | env steps | n_envs |")
    assert table[2] == "| sb3_marl | 1.0 | 0 | 3,000 | 4 | 2.0 | 1.5 | 1,500 | -25.00 (2) |"
    assert table[3].startswith("| agilerl | 1.0 | 0 | 3,000 | 4 | 6.0 | - | 500 |")  # rows of before update_s


def test_merge_replaces_only_rows_of_the_same_run():
    old = [row("sb3_marl", 0, 3000), row("sb3_marl", 1, 3000), row("agilerl", 0, 3000)]
    new = [row("sb3_marl", 0, 3000, wall_s=1.0)]
    merged = peers.merge_rows(old, new)
    assert len(merged) == 3 and merged[-1]["wall_s"] == 1.0
    assert [(r["library"], r["seed"]) for r in merged[:2]] == [("sb3_marl", 1), ("agilerl", 0)]


@pytest.mark.parametrize("argv", [["bogus"], [], ["ours", "--steps", "0"], ["both", "--eval-episodes", "0"]])
def test_bad_command_lines_exit_2(argv):
    with pytest.raises(SystemExit) as info:
        peers.main(argv)
    assert info.value.code == 2


def test_agilerl_side_without_agilerl_exits_2(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(peers, "agilerl_importable", lambda python=sys.executable: False)
    monkeypatch.setattr(peers, "DEFAULT_VENV", str(tmp_path / "no_venv"))
    monkeypatch.delenv(peers.REEXEC_MARK, raising=False)
    assert peers.main(["agilerl", "--steps", "8"]) == 2
    assert "--install" in capsys.readouterr().err
    assert peers.main(["agilerl", "--steps", "8", "--venv", str(tmp_path / "missing")]) == 2


def test_ours_subcommand_writes_its_row(tmp_path, capsys):
    out = tmp_path / "row.json"
    argv = ["ours", "--steps", "96", "--eval-episodes", "2", "--n-envs", "2", "--learning-starts", "64"]
    assert peers.main([*argv, "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["library"] == "sb3_marl" and result["env_steps"] == 96 and result["n_envs"] == 2
    assert result["update_rounds"] == 0  # no multiple of 100 reached
    assert result["update_s"] == 0.0 or 0 < result["update_s"] < result["wall_s"]
    assert result["eval_episodes"] == 2 and result["torch_threads"] == 1 and result["learning_starts"] == 64
    assert "| sb3_marl |" in capsys.readouterr().out


def test_agilerl_side_runs_where_agilerl_is_installed(tmp_path):
    pytest.importorskip("agilerl.algorithms", reason="agilerl is not importable here (its venv: peers.py --install)")
    # the first round once 1,100 transitions (at least a batch of 1,024) are stored, the second at 1,200
    result = peers.run_agilerl(steps=1200, seed=0, n_envs=4, eval_episodes=1, learning_starts=1100)
    assert result["library"] == "agilerl" and result["env_steps"] == 1200 and result["update_rounds"] == 2
    assert np.isfinite(result["final_greedy_return"]) and result["torch_threads"] == 1


@pytest.mark.slow
def test_agilerl_s_venv_made_from_a_venv_imports_that_venv_s_packages(tmp_path):
    """The user's case: the benchmark started from a venv (the README's install into one). ``venv
    --system-site-packages`` of it reaches the base interpreter's packages, not the venv's own; ``make_venv`` adds
    them after AgileRL's venv's own (its pins first). A probe module installed into the outer venv only stands for
    sb3_marl and SB3 there."""
    outer = tmp_path / "outer"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(outer)], check=True, timeout=120)
    outer_python = str(outer / "bin" / "python")
    outer_site = subprocess.run(
        [outer_python, "-c", "import site; print(site.getsitepackages()[0])"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    with open(os.path.join(outer_site, "peers_probe_module.py"), "w") as f:
        f.write("WHERE = 'the outer venv'\n")
    benchmarks = os.path.dirname(peers.__file__)
    inner = str(tmp_path / "inner")
    make = f"import sys; sys.path.insert(0, {benchmarks!r}); import peers; print(peers.make_venv({inner!r}))"
    inner_python = (
        subprocess.run([outer_python, "-c", make], capture_output=True, text=True, check=True, timeout=300)
        .stdout.strip()
        .splitlines()[-1]
    )
    code = "import json, sys, peers_probe_module; print(peers_probe_module.WHERE); print(json.dumps(sys.path))"
    probe = subprocess.run([inner_python, "-c", code], capture_output=True, text=True, timeout=120)
    assert probe.returncode == 0 and "the outer venv" in probe.stdout, probe.stderr
    paths = json.loads(probe.stdout.splitlines()[1])
    inner_site = [p for p in paths if p.startswith(str(tmp_path / "inner"))]
    assert inner_site and paths.index(inner_site[0]) < paths.index(outer_site)  # AgileRL's venv's own pins first
