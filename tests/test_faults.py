"""Runs that never lose work and never fill the disk (issue 40): lean checkpoints, resume without buffers or past
damaged files, SIGTERM, one message instead of a traceback, and the smaller API checks."""

from __future__ import annotations

import contextlib
import errno
import glob
import hashlib
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest
import yaml
from gymnasium import spaces
from pettingzoo import ParallelEnv

from sb3_marl import MADDPG, RecMADDPG
from sb3_marl.common import callbacks as callbacks_module
from sb3_marl.common.callbacks import EnvStepEvalCallback, OutputFolderRemovedError
from sb3_marl.envs import make_vec_env
from sb3_marl.zoo import checkpoint as ckpt
from sb3_marl.zoo import cli, enjoy, sweep, train

FAST = ["--n-envs", "8", "-params", "learning_starts:300", "batch_size:32", "buffer_size:5000"]
FAST += ["model_gradient_steps:2"]
SHORT = ["--task", "speaker_listener", "--algo", "maddpg", *FAST, "-n", "1200", "--eval-freq", "400"]


def zoo(tmp_path, *args: str) -> int:
    return cli.main(["-f", str(tmp_path / "logs"), "-v", "0", *args])


def _cli(tmp_path, *args: str) -> list[str]:
    return [sys.executable, "-m", "sb3_marl.zoo", "-f", str(tmp_path / "logs"), "-v", "0", *args]


def _unfinish(run_dir) -> None:
    path = os.path.join(run_dir, "run.yml")
    run = yaml.safe_load(open(path))
    run["finished"] = False
    yaml.safe_dump(run, open(path, "w"))


def _digest(path) -> str:
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


@contextlib.contextmanager
def _tmpfs(path, *options: str):
    """A tmpfs mounted at ``path`` (a read-only or a tiny file system); skips where mounting is not allowed."""
    os.makedirs(path, exist_ok=True)
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", ",".join(options), "tmpfs", str(path)], capture_output=True)
    if proc.returncode != 0:
        pytest.skip(f"mounting a tmpfs is not allowed here ({proc.stderr.decode().strip()}): needs root in a sandbox")
    try:
        yield path
    finally:
        subprocess.run(["umount", str(path)], check=False)


# -- 1. lean checkpoints -------------------------------------------------------------------------------------------
def _filled_model(steps: int, **kwargs) -> MADDPG:
    model = MADDPG(
        "MlpPolicy", "spread", n_envs=8, other_obs_sigma=0.6, other_act_tau=5.0, learning_starts=10**6, seed=3, **kwargs
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # no update is wanted here
        model.learn(steps)
    return model


def test_a_buffer_pickles_only_its_written_rows_and_loads_back_bit_for_bit():
    model = _filled_model(800)
    buf = model.replay_buffer
    rows = buf.stored_rows()
    assert 0 < rows < buf.n_episodes // 100
    data = pickle.dumps(buf, protocol=pickle.HIGHEST_PROTOCOL)
    whole = pickle.dumps(buf.__dict__, protocol=pickle.HIGHEST_PROTOCOL)  # what the buffer pickled before
    assert len(data) < buf.stored_nbytes() + 200_000 and len(data) * 50 < len(whole)
    back = pickle.loads(data)
    for key in ("observations", "actions", "rewards", "terminated", "lengths"):
        np.testing.assert_array_equal(getattr(back, key), getattr(buf, key))
        assert getattr(back, key).shape == getattr(buf, key).shape  # the whole capacity again
    for key in ("obs_noise", "observed_actions"):
        for a, b in zip(getattr(back, key), getattr(buf, key)):
            np.testing.assert_array_equal(a, b)
    # it goes on as the original: the same samples from the same generator state
    a, b = buf.sample(64), back.sample(64)
    for x, y in zip(a, b):
        if hasattr(x, "shape"):
            assert np.array_equal(np.asarray(x), np.asarray(y))


def _assert_same_state(a, b, where: str = "buffer") -> None:
    """Every attribute of two buffers equal, arrays bit for bit (dtype and shape too)."""
    assert a.__dict__.keys() == b.__dict__.keys()
    for key, x in a.__dict__.items():
        y = b.__dict__[key]
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), f"{where}.{key}"
        elif isinstance(x, list) and x and isinstance(x[0], np.ndarray):
            assert len(x) == len(y) and all(np.array_equal(p, q) and p.dtype == q.dtype for p, q in zip(x, y)), key
        elif isinstance(x, np.random.Generator):
            assert x.bit_generator.state == y.bit_generator.state, f"{where}.{key}"
        elif key == "model":
            continue  # the observation model: rebuilt from the same settings
        else:
            assert type(x) is type(y) and (x == y if not hasattr(x, "__array__") else np.array_equal(x, y)), key


@pytest.mark.parametrize("steps, buffer_size", [(8 * 60, 1_000_000), (8 * 135, 25 * 40)])
def test_a_buffer_stopped_mid_episode_round_trips_every_row_length_and_position(steps, buffer_size):
    """60 steps a copy: two whole episodes and 10 steps of the third in every copy, the newest rows half written
    (and with 40 rows, a FIFO that has wrapped); the pickle must keep those rows too."""
    model = _filled_model(steps, buffer_size=buffer_size)
    buf = model.replay_buffer
    running = buf.lengths[buf.lengths % 25 != 0]
    assert len(running) == 8 and set(running.tolist()) == {10}  # the copies' episodes in progress
    back = pickle.loads(pickle.dumps(buf, protocol=pickle.HIGHEST_PROTOCOL))
    _assert_same_state(buf, back)
    # and it goes on storing where it stopped: the next steps land in the same rows at the same steps
    model.replay_buffer = back
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model.learn(8 * 5, reset_num_timesteps=False)
    assert sorted(back.lengths[back.lengths % 25 != 0].tolist()) == [15] * 8


def test_a_full_buffer_pickles_whole():
    model = _filled_model(800, buffer_size=25 * 40)  # 40 episode rows: the FIFO wraps
    buf = model.replay_buffer
    assert buf.full and buf.stored_rows() == buf.n_episodes
    back = pickle.loads(pickle.dumps(buf))
    np.testing.assert_array_equal(back.observations, buf.observations)


def test_keep_buffers_and_a_finished_run_deletes_them(tmp_path):
    assert zoo(tmp_path, *SHORT, "--save-freq", "400", "--run-name", "default") == 0
    run = tmp_path / "logs" / "maddpg" / "default"
    assert not glob.glob(str(run / "replay_buffer*")) and (run / "rl_model_800_steps.zip").exists()
    assert not glob.glob(str(run / "*.state.pkl"))  # what only a resume reads goes with the buffers
    assert zoo(tmp_path, *SHORT, "--save-freq", "400", "--run-name", "kept", "--save-replay-buffer") == 0
    run = tmp_path / "logs" / "maddpg" / "kept"
    assert sorted(os.path.basename(p) for p in glob.glob(str(run / "replay_buffer*"))) == [
        "replay_buffer.pkl",
        "replay_buffer.prev.pkl",
    ]
    args = ("--save-freq", "400", "--run-name", "one", "--save-replay-buffer", "--keep-buffers", "1")
    assert zoo(tmp_path, *SHORT, *args) == 0
    run = tmp_path / "logs" / "maddpg" / "one"
    assert [os.path.basename(p) for p in glob.glob(str(run / "replay_buffer*"))] == ["replay_buffer.pkl"]
    assert ckpt.latest_checkpoint(str(run))[0] == 800
    assert yaml.safe_load(open(run / "run.yml"))["keep_buffers"] == 1


# -- 2. resume without buffers; 3. damaged model files -------------------------------------------------------------
def test_resume_after_the_buffers_were_deleted_continues_from_the_newest_model(tmp_path, capsys):
    assert zoo(tmp_path, *SHORT, "--save-freq", "400", "--run-name", "r", "--save-replay-buffer") == 0
    run = tmp_path / "logs" / "maddpg" / "r"
    _unfinish(run)
    before = {p: _digest(p) for p in glob.glob(str(run / "rl_model_*"))}
    for path in glob.glob(str(run / "replay_buffer*.pkl")):
        os.remove(path)
    capsys.readouterr()
    assert zoo(tmp_path, "--resume", str(run)) == 0
    err = capsys.readouterr().err
    assert "no replay buffer of the checkpoint at 800 env steps" in err and "EMPTY replay buffer" in err
    assert "starting it over" not in err
    assert {p: _digest(p) for p in before} == before  # nothing it had not read is overwritten
    data = np.load(run / "evaluations.npz")
    assert data["timesteps"].tolist() == [400, 800, 1200]  # continued from 800, not retrained from 0


def _truncations(path: str) -> list[int]:
    size = os.path.getsize(path)
    return sorted({100, 1000, size // 4, size // 2, (9 * size) // 10, size - 200, size - 30})


def test_a_truncated_model_zip_is_detected_at_every_cut_and_the_checkpoint_before_is_used(tmp_path):
    import zipfile

    assert zoo(tmp_path, *SHORT, "--save-freq", "400", "--run-name", "t", "--save-replay-buffer") == 0
    run = str(tmp_path / "logs" / "maddpg" / "t")
    newest = ckpt.model_path(run, 800)
    original = open(newest, "rb").read()
    passing_testzip = 0
    for cut in _truncations(newest):
        with open(newest, "wb") as f:
            f.write(original[:cut])
        with contextlib.suppress(zipfile.BadZipFile, OSError, EOFError):
            with zipfile.ZipFile(newest) as archive:
                passing_testzip += archive.testzip() is None
        damaged: list[str] = []
        step, buffer = ckpt.latest_checkpoint(run, damaged)
        assert step == 400 and buffer is not None, cut
        assert any("rl_model_800_steps.zip is damaged" in m for m in damaged), (cut, damaged)
    assert passing_testzip >= 1  # the zip's own check alone lets some of these through
    with open(newest, "wb") as f:
        f.write(original[: len(original) // 2])
    _unfinish(run)
    assert zoo(tmp_path, "--resume", run) == 0  # resumed from 400, end to end
    assert np.load(os.path.join(run, "evaluations.npz"))["timesteps"].tolist() == [400, 800, 1200]


def test_damaged_buffers_with_intact_models_are_refused_with_the_way_out(tmp_path, capsys):
    assert zoo(tmp_path, *SHORT, "--save-freq", "400", "--run-name", "d", "--save-replay-buffer") == 0
    run = str(tmp_path / "logs" / "maddpg" / "d")
    _unfinish(run)
    for name in ("replay_buffer.pkl", "replay_buffer.prev.pkl"):
        with open(os.path.join(run, name), "r+b") as f:
            f.truncate(500)
    capsys.readouterr()
    assert zoo(tmp_path, "--resume", run) == 2
    err = capsys.readouterr().err
    assert "no intact checkpoint is left" in err and "to resume from the model at 800 env steps" in err
    assert "Traceback" not in err


# -- 4. SIGTERM ----------------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_sigterm_writes_a_checkpoint_like_ctrl_c(tmp_path):
    args = ["--task", "speaker_listener", "--algo", "maddpg", "-n", "40000", "--save-freq", "0", "--eval-freq", "0"]
    proc = subprocess.Popen(_cli(tmp_path, *args, "--run-name", "term", *FAST), stderr=subprocess.PIPE, text=True)
    run = tmp_path / "logs" / "maddpg" / "term"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        monitor = run / "monitor.csv"
        if monitor.exists() and len(monitor.read_text().splitlines()) > 40:  # training is under way
            break
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "Terminated (SIGTERM): checkpoint at" in err and "Traceback" not in err
    step = ckpt.latest_checkpoint(str(run))[0]
    assert 0 < step < 40000
    resumed = subprocess.run(_cli(tmp_path, "--resume", str(run), "-n", "1"), capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    assert yaml.safe_load(open(run / "run.yml"))["finished"]


# -- 5. one message, exit 2, nothing half-written ------------------------------------------------------------------
def test_folders_that_cannot_be_written_are_one_message(tmp_path, capsys):
    with _tmpfs(tmp_path / "ro", "ro", "size=1m") as ro:
        for flags in (["-f", str(ro / "logs")], ["-f", str(tmp_path / "ok"), "-tb", str(ro / "tb")]):
            capsys.readouterr()
            args = ["--task", "speaker_listener", "--algo", "maddpg", "-n", "100", *flags, "-v", "0"]
            assert cli.main(args) == 2
            err = capsys.readouterr().err
            assert err.startswith("error: ") and "cannot write in" in err and "Traceback" not in err
        assert not os.path.exists(tmp_path / "ok" / "maddpg")  # no half-written run folder
    (tmp_path / "afile").write_text("x")
    assert cli.main(["--task", "speaker_listener", "-n", "100", "-f", str(tmp_path / "afile" / "logs")]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--threads", "0"], "--threads must be >= 1, got 0"),
        (["--device", "tpu"], "--device 'tpu' is not a torch device"),
    ],
)
def test_bad_threads_and_device_are_one_message(tmp_path, capsys, flags, message):
    assert zoo(tmp_path, "--task", "speaker_listener", "-n", "100", *flags) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not os.path.exists(tmp_path / "logs")


def test_enjoy_checks_the_gif_path_before_rendering(tmp_path, capsys):
    assert zoo(tmp_path, "--task", "speaker_listener", "--algo", "maddpg", "-n", "100", "--eval-freq", "0") == 0
    logs = str(tmp_path / "logs")
    base = ["--algo", "maddpg", "--task", "speaker_listener", "-f", logs, "-n", "2"]
    start = time.time()
    assert enjoy.main([*base, "--gif", str(tmp_path / "missing" / "a.gif")]) == 2
    assert "does not exist" in capsys.readouterr().err
    with _tmpfs(tmp_path / "ro", "ro", "size=1m") as ro:
        assert enjoy.main([*base, "--gif", str(ro / "a.gif")]) == 2
        assert "cannot write in" in capsys.readouterr().err
    assert time.time() - start < 30


def test_a_full_disk_keeps_the_previous_checkpoint_and_says_how_much_was_needed(tmp_path, capsys, monkeypatch):
    real = ckpt.save_to_pkl
    calls = []

    def fill_the_disk(file, obj, *args, **kwargs):
        calls.append(file)
        if len(calls) == 2:  # the second checkpoint's buffer: half written, then the disk is full
            file.write(b"x" * 1000)
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(file, obj, *args, **kwargs)

    monkeypatch.setattr(ckpt, "save_to_pkl", fill_the_disk)
    assert zoo(tmp_path, *SHORT, "--save-freq", "400", "--run-name", "full") == 2
    err = capsys.readouterr().err
    assert "no space left on the device" in err and "MB are free" in err and "it needs about" in err
    run = str(tmp_path / "logs" / "maddpg" / "full")
    assert not glob.glob(os.path.join(run, "*.tmp*"))
    assert ckpt.latest_checkpoint(run)[0] == 400  # the previous checkpoint is intact


@pytest.mark.parametrize("write", ["atomic_model_save", "_atomic_pickle", "save_to_pkl"])
def test_a_run_folder_removed_while_its_checkpoint_is_written_says_so_and_is_not_recreated(
    tmp_path, capsys, monkeypatch, write
):
    """`rm -rf` of the run folder just before each file of the second checkpoint is written (the model, the
    state, the buffer: the buffer's file is already open, so its rename finds the folder gone)."""
    real = getattr(ckpt, write)
    run = tmp_path / "logs" / "maddpg" / "gone"
    calls = []

    def remove_the_folder_first(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            shutil.rmtree(run)
        return real(*args, **kwargs)

    monkeypatch.setattr(ckpt, write, remove_the_folder_first)
    assert zoo(tmp_path, *SHORT, "--save-freq", "400", "--run-name", "gone") == 2
    err = capsys.readouterr().err
    assert f"the run folder {run} was removed" in err and "cannot write" not in err and "Traceback" not in err
    assert not run.exists()  # SB3's save of a path would have recreated it


def test_a_run_folder_removed_just_before_the_final_model_is_written_says_so_and_is_not_recreated(
    tmp_path, capsys, monkeypatch
):
    real = train.atomic_model_save
    run = tmp_path / "logs" / "maddpg" / "gone"

    def remove_the_folder_first(*args, **kwargs):
        shutil.rmtree(run)
        return real(*args, **kwargs)

    monkeypatch.setattr(train, "atomic_model_save", remove_the_folder_first)
    assert zoo(tmp_path, *SHORT, "--run-name", "gone") == 2
    err = capsys.readouterr().err
    assert "the final model is not written" in err and "Traceback" not in err
    assert not run.exists()


# -- 6. the other algorithm's file; 7. -i applies -params ----------------------------------------------------------
def test_loading_the_other_algorithms_file_is_refused_naming_it(tmp_path, capsys):
    MADDPG("MlpPolicy", "speaker_listener", n_envs=2).save(tmp_path / "maddpg")
    RecMADDPG("MlpLstm", "speaker_listener", n_envs=2).save(tmp_path / "rec")
    with pytest.raises(ValueError, match="holds a MADDPG model .* load it with MADDPG.load"):
        RecMADDPG.load(tmp_path / "maddpg")
    with pytest.raises(ValueError, match="holds a RecMADDPG model .* load it with RecMADDPG.load"):
        MADDPG.load(tmp_path / "rec")
    args = ["--task", "speaker_listener", "--algo", "rec_maddpg", "-n", "100", "-i", str(tmp_path / "maddpg.zip")]
    assert zoo(tmp_path, *args) == 2
    assert "holds a MADDPG model" in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "logs" / "rec_maddpg")


def test_trained_agent_takes_the_params_given(tmp_path):
    MADDPG("MlpPolicy", "speaker_listener", n_envs=8).save(tmp_path / "m")
    args = ["--task", "speaker_listener", "--algo", "maddpg", "-n", "400", "--eval-freq", "0", "--run-name", "i"]
    params = ["-params", "batch_size:7", "critic_learning_rate:0.5", "learning_starts:100", "n_envs:8"]
    assert zoo(tmp_path, *args, "-i", str(tmp_path / "m.zip"), *params) == 0
    run = tmp_path / "logs" / "maddpg" / "i"
    config = yaml.safe_load(open(run / "speaker_listener" / "config.yml"))
    assert config["batch_size"] == 7 and config["critic_learning_rate"] == 0.5
    model = MADDPG.load(run / "speaker_listener.zip")
    assert model.batch_size == 7 and model.policy.critic_optimizer.param_groups[0]["lr"] == 0.5


# -- 8. training that never trains ---------------------------------------------------------------------------------
def test_learn_warns_when_no_update_will_be_made():
    with pytest.warns(UserWarning, match="learning_starts = 25,600 .* no update will be made"):
        MADDPG("MlpPolicy", "speaker_listener", n_envs=8).learn(800)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        MADDPG("MlpPolicy", "speaker_listener", n_envs=8, learning_starts=100, batch_size=32).learn(400)


@pytest.mark.slow
def test_the_sweep_and_its_report_flag_runs_that_made_no_update(tmp_path, capsys):
    from sb3_marl.zoo import report

    folder = str(tmp_path / "sweep")
    argv = ["--tasks", "speaker_listener", "--algos", "maddpg", "--seeds", "0", "-f", folder, "--workers", "1"]
    assert sweep.main([*argv, "-n", "300", "--eval-freq", "300", "--eval-episodes", "2", "--threads", "1"]) == 0
    out = capsys.readouterr().out
    assert "NO UPDATE MADE" in out
    rows = sweep.read_results(os.path.join(folder, sweep.RESULTS_FILE))
    assert [r["updates"] for r in rows] == ["0"]
    assert report.main([folder]) == 0
    assert "**Not trained**: maddpg" in open(os.path.join(folder, "report", "report.md")).read()
    # 10. the sweep passes --threads once, the value given
    command = open(glob.glob(os.path.join(folder, "maddpg", "*", "command.txt"))[0]).read()
    assert command.count("--threads") == 1 and "--threads 1" in command


# -- 9. episode length ---------------------------------------------------------------------------------------------
class _NoLimitEnv(ParallelEnv):
    """A custom env that does not say how long its episodes are (no max_cycles): they truncate after ``steps``."""

    metadata = {"name": "no_limit"}
    possible_agents = ["a", "b"]

    def __init__(self, steps: int = 5) -> None:
        self.steps = steps

    def observation_space(self, agent):
        return spaces.Box(-1, 1, (2,), np.float32)

    def action_space(self, agent):
        return spaces.Discrete(2)

    def reset(self, seed=None, options=None):
        self.t, self.agents = 0, list(self.possible_agents)
        return {a: np.zeros(2, np.float32) for a in self.agents}, {a: {} for a in self.agents}

    def step(self, actions):
        self.t += 1
        done = self.t >= self.steps
        obs = {a: np.full(2, self.t / self.steps, np.float32) for a in self.agents}
        out = obs, {a: 0.0 for a in self.agents}, {a: False for a in self.agents}, {a: done for a in self.agents}
        if done:
            self.agents = []
        return (*out, {a: {} for a in self.possible_agents})


def test_an_env_without_an_episode_limit_needs_max_episode_steps():
    env = make_vec_env(lambda: _NoLimitEnv(5), n_envs=2)
    with pytest.raises(ValueError, match="does not tell its episode length .* max_episode_steps=N"):
        MADDPG("MlpPolicy", env)
    model = MADDPG("MlpPolicy", env, max_episode_steps=5, learning_starts=10**6, buffer_size=1000)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model.learn(40)
    assert set(model.replay_buffer.lengths[model.replay_buffer.lengths > 0]) == {5}  # whole episodes, one a row
    longer = MADDPG("MlpPolicy", make_vec_env(lambda: _NoLimitEnv(8), n_envs=2), max_episode_steps=5, buffer_size=1000)
    with pytest.raises(ValueError, match="ran 5 steps without ending"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            longer.learn(40)


# -- 11. runs started together -------------------------------------------------------------------------------------
@pytest.mark.slow
def test_runs_started_together_into_one_folder_get_their_own(tmp_path):
    args = ["--task", "speaker_listener", "--algo", "maddpg", "-n", "200", "--eval-freq", "100", "--eval-episodes", "2"]
    procs = [subprocess.Popen(_cli(tmp_path, *args), stderr=subprocess.PIPE, text=True) for _ in range(3)]
    for proc in procs:
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
    runs = sorted(os.listdir(tmp_path / "logs" / "maddpg"))
    assert runs == ["speaker_listener_1", "speaker_listener_2", "speaker_listener_3"]
    seeds = set()
    for run in runs:
        folder = tmp_path / "logs" / "maddpg" / run
        record = yaml.safe_load(open(folder / "run.yml"))
        assert (folder / "speaker_listener" / "config.yml").exists() and record["finished"]
        assert os.path.basename(record["tensorboard_dir"]) == f"MADDPG_{run.rsplit('_', 1)[1]}"
        seeds.add(record["seed"])
    assert len(seeds) == 3
    assert sorted(os.listdir(tmp_path / "logs" / "tensorboard" / "speaker_listener")) == [
        "MADDPG_1",
        "MADDPG_2",
        "MADDPG_3",
    ]


def test_a_run_whose_folder_was_taken_meanwhile_claims_the_next_and_writes_only_there(tmp_path, monkeypatch):
    """Two runs resolved to the same ``<task>_<N>`` (started together): the second to claim it takes ``N + 1``, for
    its run folder and its TensorBoard folder, and writes nothing into the first's."""
    real = train.resolve_run

    def resolve_then_lose_the_race(args, parser):
        run = real(args, parser)
        os.makedirs(run["run_dir"])  # another run claims this folder after we chose it
        (tmp_path / "marker").write_text(run["run_dir"])
        return run

    monkeypatch.setattr(train, "resolve_run", resolve_then_lose_the_race)
    args = ["--task", "speaker_listener", "--algo", "maddpg", "-n", "200", "--eval-freq", "100", "--eval-episodes", "2"]
    assert zoo(tmp_path, *args) == 0
    taken = tmp_path / "logs" / "maddpg" / "speaker_listener_1"
    assert os.listdir(taken) == []  # the other run's folder is left alone
    ours = tmp_path / "logs" / "maddpg" / "speaker_listener_2"
    assert (ours / "speaker_listener.zip").exists() and (ours / "evaluations.npz").exists()
    record = yaml.safe_load(open(ours / "run.yml"))
    assert record["tensorboard_dir"].endswith("MADDPG_2") and record["finished"]


# -- 12. API checks; a run folder deleted mid-run ------------------------------------------------------------------
def test_api_checks_are_clear():
    with pytest.raises(ValueError, match=r"net_arch must be a list of positive layer widths.*\[64, -1\]"):
        MADDPG("MlpPolicy", "speaker_listener", n_envs=2, policy_kwargs=dict(net_arch=[64, -1]))
    with pytest.raises(ValueError, match="MADDPG needs an env"):
        MADDPG("MlpPolicy", None)


def test_an_evaluation_whose_folder_was_removed_stops_and_does_not_recreate_it(tmp_path):
    # the folder removed while an evaluation runs (it is most of a short run's wall time): the evaluation's
    # writes must not recreate it (np.savez and SB3's save would)
    model = MADDPG("MlpPolicy", "speaker_listener", n_envs=2, learning_starts=50, batch_size=16, seed=0)
    run = tmp_path / "run"
    callback = EnvStepEvalCallback(make_vec_env("speaker_listener", n_envs=2, seed=1), 100, str(run), str(run))
    model.learn(100, callback=callback)
    assert sorted(os.listdir(run)) == ["best_model.zip", "evaluations.npz"]
    shutil.rmtree(run)
    with pytest.raises(OutputFolderRemovedError, match="was removed during the run"):
        model.learn(100, callback=callback, reset_num_timesteps=False)
    assert not run.exists()
    assert callback.evaluations_timesteps == [100, 200]  # the second evaluation ran; only its writes were refused


@pytest.mark.parametrize("write", ["atomic_savez", "atomic_model_save"])
def test_an_evaluation_folder_removed_just_before_its_write_stops_the_run_and_is_not_recreated(
    tmp_path, monkeypatch, write
):
    """The folder removed after the evaluation's check and before its write (evaluations.npz, best_model.zip)."""
    real = getattr(callbacks_module, write)
    run = tmp_path / "run"

    def remove_the_folder_first(*args, **kwargs):
        shutil.rmtree(run, ignore_errors=True)
        return real(*args, **kwargs)

    model = MADDPG("MlpPolicy", "speaker_listener", n_envs=2, learning_starts=50, batch_size=16, seed=0)
    callback = EnvStepEvalCallback(make_vec_env("speaker_listener", n_envs=2, seed=1), 100, str(run), str(run))
    monkeypatch.setattr(callbacks_module, write, remove_the_folder_first)
    with pytest.raises(OutputFolderRemovedError, match="was removed during the run"):
        model.learn(100, callback=callback)
    assert not run.exists()


@pytest.mark.slow
def test_a_run_folder_deleted_mid_run_stops_the_run_and_is_not_recreated(tmp_path):
    args = ["--task", "speaker_listener", "--algo", "maddpg", "-n", "40000", "--save-freq", "2000", *FAST]
    proc = subprocess.Popen(_cli(tmp_path, *args, "--run-name", "gone"), stderr=subprocess.PIPE, text=True)
    run = tmp_path / "logs" / "maddpg" / "gone"
    deadline = time.time() + 120
    while time.time() < deadline and not (run / "monitor.csv").exists():
        time.sleep(0.1)
    time.sleep(1.0)
    # as `rm -rf` of a folder the run still writes into: a checkpoint renamed meanwhile vanishes under rmtree, or
    # one written meanwhile keeps the folder from being removed, so remove again until it is gone
    deadline = time.time() + 30
    while run.exists() and time.time() < deadline:
        shutil.rmtree(run, ignore_errors=True)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2 and "was removed" in err and "Traceback" not in err
    assert not run.exists()
