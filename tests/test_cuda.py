"""CUDA (issue 23): run where a GPU is available, skipped with the reason otherwise."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch as th

from sb3_marl import MADDPG, RecMADDPG
from sb3_marl.rec_maddpg.recurrent import StackedRecurrent
from sb3_marl.zoo import checkpoint as ckpt

pytestmark = pytest.mark.skipif(not th.cuda.is_available(), reason="no CUDA device on this machine")

SMALL = dict(n_envs=4, seed=0, learning_starts=100, batch_size=8, model_gradient_steps=2, use_agent_models=True)


@pytest.mark.parametrize("cls, policy", [(MADDPG, "MlpPolicy"), (RecMADDPG, "MlpLstm")])
def test_short_learn_on_cuda_and_predict_equal_after_load_on_cpu_and_back(tmp_path, cls, policy):
    model = cls(policy, "spread", device="cuda", other_obs_sigma=0.3, **SMALL).learn(600)
    assert all(p.device.type == "cuda" for p in model.policy.parameters())
    obs = model.get_env().reset()
    action, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "m")
    on_cpu = cls.load(tmp_path / "m", device="cpu")
    np.testing.assert_allclose(on_cpu.predict(obs, deterministic=True)[0], action, atol=1e-5)
    on_cpu.save(tmp_path / "c")
    back = cls.load(tmp_path / "c", device="cuda")
    np.testing.assert_allclose(back.predict(obs, deterministic=True)[0], action, atol=1e-5)


def test_rec_batched_critic_passes_equal_nn_lstm_on_cuda_in_float32():
    """cuDNN's LSTM runs in float32 (not TF32) inside RecurrentCritic.sequence, so the stacked bmm passes equal it
    to float32 rounding on any GPU generation."""
    model = RecMADDPG("MlpLstm", "spread", device="cuda", **SMALL).learn(600)
    critics = model.policy.critics
    x = th.randn(len(critics), 16, 25, critics[0].encoder[0].in_features, device="cuda")
    stacked = StackedRecurrent(critics)
    h, c = stacked.states(x)
    q_steps = stacked.step(x, h[:, :, :-1], c[:, :, :-1])
    with th.no_grad():
        q_lstm = th.stack([critic.sequence(xi)[0] for critic, xi in zip(critics, x)])
    th.testing.assert_close(q_steps, q_lstm, atol=1e-5, rtol=1e-4)


def test_checkpoints_restore_the_cuda_generators():
    th.cuda.manual_seed_all(3)
    th.randn(5, device="cuda")  # the generator is initialized and has moved
    state = {
        "torch_rng": th.get_rng_state(),
        "numpy_rng": np.random.get_state(),  # noqa: NPY002
        "python_rng": __import__("random").getstate(),
        "cuda_rng": th.cuda.get_rng_state_all(),
    }
    first = th.randn(5, device="cuda")
    ckpt.restore_rng(state)
    assert th.equal(th.randn(5, device="cuda"), first)


def test_batches_built_on_cuda_equal_the_ones_built_on_the_cpu():
    """The views, masks and padding are built on the device from the joint arrays: the same values there."""
    model = RecMADDPG("MlpLstm", "speaker_listener", device="cpu", other_obs_sigma=0.5, other_act_tau=2.0, **SMALL)
    model.learn(300)
    buf = model.replay_buffer
    rows, steps = np.flatnonzero(buf.lengths > 0)[:4], np.array([0, 2, 4, 1])
    on_cpu = (buf.episodes(rows), buf.transitions(rows, steps))
    buf.device = th.device("cuda")
    on_cuda = (buf.episodes(rows), buf.transitions(rows, steps))
    for cpu_batch, cuda_batch in zip(on_cpu, on_cuda):
        for a, b in zip(cpu_batch, cuda_batch):
            if a is not None:
                assert b.device.type == "cuda" and th.equal(a, b.cpu())


def test_resume_on_cuda_with_deterministic_kernels_gives_the_results_of_a_straight_run(tmp_path):
    """Exact continuation on a GPU: the CUDA generators travel with the checkpoints, and deterministic kernels
    (``torch.use_deterministic_algorithms(True)``, ``CUBLAS_WORKSPACE_CONFIG=:4096:8``) make the rest repeatable."""
    wrapper = (
        "import sys, torch; torch.use_deterministic_algorithms(True); "
        "from sb3_marl.zoo.cli import main; sys.exit(main(sys.argv[1:]))"
    )
    env = dict(os.environ, CUBLAS_WORKSPACE_CONFIG=":4096:8")
    logs = tmp_path / "logs"
    args = "--task reference --algo rec_maddpg -n 4000 --seed 3 --eval-freq 1000 --eval-episodes 4 --save-freq 1000"
    args += " -v 0 --device cuda --n-envs 8 -params learning_starts:300 batch_size:8 model_gradient_steps:2"
    cmd = [sys.executable, "-c", wrapper, "-f", str(logs), *args.split()]
    subprocess.run([*cmd, "--run-name", "straight"], check=True, timeout=600, env=env)
    proc = subprocess.Popen([*cmd, "--run-name", "killed"], env=env)
    killed = logs / "rec_maddpg" / "killed"
    deadline = time.time() + 600
    while not (killed / "rl_model_2000_steps.state.pkl").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (killed / "reference.zip").exists(), "the run finished before it could be killed"
    resume = [sys.executable, "-c", wrapper, "--resume", str(killed)]
    subprocess.run(resume, check=True, timeout=600, env=env)
    a, b = np.load(logs / "rec_maddpg" / "straight" / "evaluations.npz"), np.load(killed / "evaluations.npz")
    for key in ("timesteps", "results", "ep_lengths", "successes"):
        np.testing.assert_array_equal(a[key], b[key])
