"""benchmarks/learning.py: a seed interrupted after a checkpoint resumes to what a straight run computes."""

from __future__ import annotations

import json
import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))
import learning  # noqa: E402


def job(algo: str, **extra) -> dict:
    # 3,000 env steps on spread under action noise with agent models, updates from step 1,000 on with small
    # batches, an evaluation (5 episodes) and a checkpoint every 1,000 steps
    small = {"learning_starts": 1000, "batch_size": 64 if algo == "maddpg" else 8}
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
        **extra,
    )


@pytest.mark.parametrize("algo", ["maddpg", "rec_maddpg_lstm_actor"])
def test_resumed_seed_computes_the_straight_run(tmp_path, algo):
    straight = learning.run_seed(job(algo, results_dir=str(tmp_path)))

    resumed_dir = str(tmp_path / "resumed")
    os.makedirs(resumed_dir)
    assert learning.run_seed(job(algo, stop_after=2000, results_dir=resumed_dir)) is None
    stem = os.path.join(resumed_dir, f"learning_{algo}_spread_act5_s3")
    assert os.path.exists(os.path.join(f"{stem}_ckpt", "replay_buffer.pkl"))
    # an evaluation after the checkpoint that the interruption lost: recomputed, not kept
    with open(f"{stem}.json") as f:
        partial = json.load(f)
    partial["evaluations"].append(dict(partial["evaluations"][-1], timesteps=2500, success_rate=-1.0))
    with open(f"{stem}.json", "w") as f:
        json.dump(partial, f)
    resumed = learning.run_seed(job(algo, results_dir=resumed_dir))

    def numbers(result: dict) -> list[tuple]:
        return [(e["timesteps"], e["success_rate"], e["mean_return"]) for e in result["evaluations"]]

    assert [e[0] for e in numbers(straight)] == [1000, 2000, 3000]
    # the updates between 2,000 and 3,000 (trained weights, exploration and noise draws) give the same returns
    assert numbers(resumed) == numbers(straight)
    assert resumed["finished"] and os.path.exists(f"{stem}_model.zip") and not os.path.exists(f"{stem}_ckpt")
    assert learning.run_seed(job(algo, results_dir=resumed_dir)) == resumed  # a finished seed is skipped


def test_damaged_checkpoint_is_reported(tmp_path, capsys):
    assert learning.run_seed(job("maddpg", stop_after=1000, results_dir=str(tmp_path))) is None
    buffer = tmp_path / "learning_maddpg_spread_act5_s3_ckpt" / "replay_buffer.pkl"
    buffer.write_bytes(buffer.read_bytes()[:100])
    argv = ["--algo", "maddpg", "--task", "spread", "--other-act-tau", "5", "--seeds", "3", "--timesteps", "3000"]
    argv += ["--n-envs", "4", "--eval-freq", "1000", "--eval-episodes", "5", "--checkpoint-freq", "1000"]
    assert learning.main([*argv, "--workers", "1", "--results-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "replay_buffer.pkl is damaged" in err and "no intact checkpoint" in err
