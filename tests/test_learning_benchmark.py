"""benchmarks/learning.py: each seed is a zoo run; one killed after a checkpoint resumes to the straight run."""

from __future__ import annotations

import json
import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))
import learning  # noqa: E402


class Killed(BaseException):
    """A kill -9 after a checkpoint: not an exception the zoo handles (it writes no checkpoint of its own)."""


def job(algo: str, results_dir: str, **extra) -> dict:
    # 3,000 env steps on spread under action noise with agent models, updates from step 1,000 on with small
    # batches, an evaluation (5 episodes) and a checkpoint every 1,000 steps
    small = {"learning_starts": 1000, "batch_size": 64 if algo == "maddpg" else 8, "compile_agent_models": False}
    return dict(
        algo=algo,
        task="spread",
        seed=3,
        timesteps=3000,
        n_envs=4,
        eval_freq=1000,
        eval_episodes=5,
        checkpoint_freq=1000,
        agent_models=True,
        threads=1,
        tag="",
        backend="auto",
        other_obs_sigma=0.0,
        other_act_tau=5.0,
        overrides=small,
        results_dir=results_dir,
        **extra,
    )


def kill_after_checkpoint(monkeypatch, step: int) -> None:
    from sb3_marl.zoo import checkpoint as ckpt

    save = ckpt.save_checkpoint

    def save_then_die(model, run_dir, *args, **kwargs):
        written = save(model, run_dir, *args, **kwargs)
        if model.num_timesteps >= step:
            raise Killed
        return written

    monkeypatch.setattr(ckpt, "save_checkpoint", save_then_die)


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["maddpg", "rec_maddpg_lstm_actor"])
def test_a_seed_killed_after_a_checkpoint_resumes_to_the_straight_run(tmp_path, monkeypatch, algo):
    straight = learning.run_seed(job(algo, str(tmp_path / "straight")))
    assert straight["finished"] and straight["segments"] == 1

    resumed_dir = str(tmp_path / "resumed")
    with monkeypatch.context() as patch:
        kill_after_checkpoint(patch, 2000)
        with pytest.raises(Killed):
            learning.run_seed(job(algo, resumed_dir))
    run_dir = learning.run_folder(job(algo, resumed_dir))
    assert run_dir.endswith(os.path.join("learning_runs", algo, f"learning_{algo}_spread_act5_s3"))
    assert learning.zoo_command(job(algo, resumed_dir), run_dir)[:2] == ["--resume", run_dir]
    resumed = learning.run_seed(job(algo, resumed_dir))

    def numbers(result: dict) -> list[tuple]:
        return [(e["timesteps"], e["success_rate"], e["mean_return"]) for e in result["evaluations"]]

    assert [e[0] for e in numbers(straight)] == [1000, 2000, 3000]
    # the updates between 2,000 and 3,000 (trained weights, exploration and noise draws) give the same returns
    assert numbers(resumed) == numbers(straight)
    assert resumed["finished"] and resumed["commit"] is not None and resumed["machine"]
    with open(os.path.join(resumed_dir, f"learning_{algo}_spread_act5_s3.json")) as f:
        assert json.load(f) == resumed
    assert learning.run_seed(job(algo, resumed_dir)) == resumed  # a finished seed is skipped


def test_a_damaged_checkpoint_is_reported(tmp_path, monkeypatch, capfd):
    with monkeypatch.context() as patch:
        kill_after_checkpoint(patch, 1000)
        with pytest.raises(Killed):
            learning.run_seed(job("maddpg", str(tmp_path)))
    run_dir = learning.run_folder(job("maddpg", str(tmp_path)))
    for name in os.listdir(run_dir):
        if name.startswith("replay_buffer") and name.endswith(".pkl"):
            path = os.path.join(run_dir, name)
            with open(path, "rb") as f:
                head = f.read(100)
            with open(path, "wb") as f:
                f.write(head)
    argv = ["--algo", "maddpg", "--task", "spread", "--other-act-tau", "5", "--seeds", "3", "--timesteps", "3000"]
    argv += ["--n-envs", "4", "--eval-freq", "1000", "--eval-episodes", "5", "--checkpoint-freq", "1000"]
    assert learning.main([*argv, "--workers", "1", "--results-dir", str(tmp_path)]) == 2
    err = capfd.readouterr().err  # the zoo's message comes from the seed's worker process
    assert "is damaged" in err and "the zoo exited with 2" in err


def test_the_whole_vector_action_noise_is_the_code_s_item_of_the_zoo_run(tmp_path):
    from sb3_marl.zoo.config import parse_key_values

    params = {}
    for wholevec in (True, False):
        argv = learning.zoo_command(job("maddpg", str(tmp_path), whole_vector_action_noise=wholevec), None)
        params[wholevec] = parse_key_values(argv[argv.index("-params") + 1 :], "-params")["thesis_code_compat"]
    assert params == {True: ["whole_action_noise"], False: False}


def test_no_observed_actions_is_a_zoo_run_whose_critics_read_no_other_action(tmp_path, capsys):
    from sb3_marl.zoo.config import parse_key_values

    unobserved = {**job("maddpg", str(tmp_path), no_observed_actions=True), "other_act_tau": None}
    argv = learning.zoo_command(unobserved, None)
    params = parse_key_values(argv[argv.index("-params") + 1 :], "-params")
    assert params["critic_inputs"] == "observations" and params["use_agent_models"] is False
    assert os.path.basename(learning.seed_stem(unobserved)) == "learning_maddpg_spread_noact_s3"
    plain = learning.zoo_command(job("maddpg", str(tmp_path)), None)
    assert "critic_inputs" not in parse_key_values(plain[plain.index("-params") + 1 :], "-params")
    # action noise has no action to act on: one message naming both, exit 2, nothing run
    with pytest.raises(SystemExit) as exit_info:
        learning.main(["--no-observed-actions", "--other-act-tau", "5", "--results-dir", str(tmp_path / "r")])
    assert exit_info.value.code == 2
    assert "--no-observed-actions" in capsys.readouterr().err and not (tmp_path / "r").exists()
