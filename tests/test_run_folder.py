"""A run folder as researchers run it for weeks (issue 53): held by the one process that writes it, clean curves
after a kill -9 and a resume, one message for a folder that becomes unwritable, nothing half-written on a full
disk."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

from sb3_marl.common import callbacks as callbacks_module
from sb3_marl.zoo import checkpoint as ckpt
from sb3_marl.zoo import cli, sweep
from sb3_marl.zoo.run_lock import LOCK_FILE, RunLock, holder_of

FAST = [
    "--n-envs",
    "8",
    "-params",
    "learning_starts:300",
    "batch_size:32",
    "buffer_size:5000",
    "model_gradient_steps:2",
]
SHORT = ["--task", "speaker_listener", "--algo", "maddpg", "--seed", "0", *FAST, "-n", "1200", "--eval-freq", "200"]


class Killed(BaseException):
    """A kill -9: nothing of the zoo's own handling runs (no checkpoint, no lock released)."""


def zoo(tmp_path, *args: str) -> int:
    return cli.main(["-f", str(tmp_path / "logs"), "-v", "0", *args])


def interrupted_run(tmp_path, monkeypatch, name: str, kill_at: int = 600, save_freq: int = 400) -> str:
    """A run killed (kill -9) at its evaluation at ``kill_at`` env steps, after its checkpoint at ``save_freq``:
    the evaluations, monitor rows and TensorBoard events between the two are on disk."""
    real = callbacks_module.EnvStepEvalCallback.evaluate

    def evaluate_then_die(self):
        real(self)
        if self.num_timesteps >= kill_at:
            raise Killed

    with monkeypatch.context() as patch:
        patch.setattr(callbacks_module.EnvStepEvalCallback, "evaluate", evaluate_then_die)
        # the end of a process frees its flock, but a kill -9 leaves the lock file's record of it
        patch.setattr(RunLock, "release", lambda self: self._file.close())
        with pytest.raises(Killed):
            zoo(tmp_path, *SHORT, "--save-freq", str(save_freq), "--run-name", name)
    return str(tmp_path / "logs" / "maddpg" / name)


# -- 1. one writer per run folder ----------------------------------------------------------------------------------
def test_a_resume_of_a_run_that_is_going_is_refused_naming_its_holder(tmp_path, monkeypatch, capsys):
    run = interrupted_run(tmp_path, monkeypatch, "held")
    holder = RunLock(run)  # another process's lock (a second open file: its flock conflicts as another process's)
    assert holder.acquire() is not None  # the killed run's lock was left behind: stale, taken over with a note
    capsys.readouterr()
    monitor = open(os.path.join(run, "monitor.csv")).read()
    assert zoo(tmp_path, "--resume", run) == 2
    err = capsys.readouterr().err
    assert f"run folder {run} is in use by process {os.getpid()}" in err and "Traceback" not in err
    assert open(os.path.join(run, "monitor.csv")).read() == monitor  # nothing written by the refused process
    assert holder_of(run)["pid"] == os.getpid()
    holder.release()
    assert holder_of(run) is None


def test_a_sweep_that_would_write_into_a_held_run_folder_is_refused(tmp_path, capsys):
    run_dir = tmp_path / "s" / "maddpg" / "speaker_listener_none_s0"
    run_dir.mkdir(parents=True)
    (run_dir / "run.yml").write_text("finished: false\n")
    holder = RunLock(str(run_dir))
    holder.acquire()
    with pytest.raises(SystemExit) as exit_info:
        sweep.main(["--tasks", "speaker_listener", "--algos", "maddpg", "--seeds", "0", "-f", str(tmp_path / "s")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "are in use" in err and str(run_dir) in err and f"process {os.getpid()}" in err
    holder.release()


def test_a_stale_lock_of_a_killed_process_is_taken_over_with_a_note(tmp_path, monkeypatch, capsys):
    run = interrupted_run(tmp_path, monkeypatch, "stale")
    left = json.loads(open(os.path.join(run, LOCK_FILE)).read())  # the kill -9 left the holder's record
    assert left["pid"] == os.getpid() and holder_of(run) is None  # ... but no flock: nobody holds it
    capsys.readouterr()
    assert zoo(tmp_path, "--resume", run) == 0
    err = capsys.readouterr().err
    assert f"took over the stale lock of {run}" in err and "which no longer runs" in err
    assert open(os.path.join(run, LOCK_FILE)).read() == ""  # released at the end


@pytest.mark.slow
def test_two_processes_resuming_one_run_one_is_refused_and_the_monitor_stays_clean(tmp_path):
    """The new user's case: a run going in one process, ``--resume`` of it in another."""
    cli = [sys.executable, "-m", "sb3_marl.zoo", "-f", str(tmp_path / "logs"), "-v", "0"]
    args = ["--task", "speaker_listener", "--algo", "maddpg", *FAST, "-n", "60000", "--eval-freq", "0"]
    first = subprocess.Popen([*cli, *args, "--run-name", "two"], stderr=subprocess.PIPE, text=True)
    run = tmp_path / "logs" / "maddpg" / "two"
    deadline = time.time() + 120
    while time.time() < deadline and holder_of(str(run)) is None:
        time.sleep(0.1)
    second = subprocess.run([*cli, "--resume", str(run)], capture_output=True, text=True, timeout=120)
    assert second.returncode == 2 and f"is in use by process {first.pid}" in second.stderr, second.stderr
    first.send_signal(signal.SIGKILL)
    first.wait(timeout=60)
    third = subprocess.run([*cli, "--resume", str(run), "-n", "1"], capture_output=True, text=True, timeout=300)
    assert third.returncode == 0 and "took over the stale lock" in third.stderr, third.stderr
    rows = [line.split(",") for line in open(run / "monitor.csv").read().splitlines()[2:]]
    times = [float(r[2]) for r in rows]
    assert times == sorted(times)


# -- 2. TensorBoard after kill -9 and a resume -------------------------------------------------------------------
def scalars(folder: str) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(folder, size_guidance={"scalars": 0})  # TensorBoard's reader, purges as it does
    events.Reload()
    return {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


def test_a_resume_after_kill_9_continues_the_curves_from_its_checkpoint(tmp_path, monkeypatch):
    assert zoo(tmp_path, *SHORT, "--save-freq", "400", "--run-name", "straight") == 0
    run = interrupted_run(tmp_path, monkeypatch, "killed", kill_at=600)
    assert zoo(tmp_path, "--resume", run) == 0
    tb = {
        name: yaml.safe_load(open(tmp_path / "logs" / "maddpg" / name / "run.yml"))["tensorboard_dir"]
        for name in ("straight", "killed")
    }
    straight, resumed = scalars(tb["straight"]), scalars(tb["killed"])
    assert set(resumed) == set(straight)
    for tag, points in resumed.items():
        steps = [step for step, _ in points]
        assert steps == sorted(set(steps)), f"{tag}: duplicated or backward steps {steps}"
        assert steps == [step for step, _ in straight[tag]], tag
        if tag.startswith("eval/") or tag.startswith("train/") and "loss" in tag:
            np.testing.assert_allclose([v for _, v in points], [v for _, v in straight[tag]], rtol=1e-6)
    # the run's other records agree with the curves
    for name in ("evaluations.npz",):
        a, b = (np.load(tmp_path / "logs" / "maddpg" / n / name) for n in ("straight", "killed"))
        assert a["timesteps"].tolist() == b["timesteps"].tolist() == [step for step, _ in resumed["eval/success_rate"]]
        np.testing.assert_array_equal(a["results"], b["results"])
    rows = [
        open(tmp_path / "logs" / "maddpg" / n / "monitor.csv").read().splitlines()[2:] for n in ("straight", "killed")
    ]
    drop_time = [[r.split(",")[:2] + r.split(",")[3:] for r in rs] for rs in rows]
    assert drop_time[0] == drop_time[1]


# -- 3. a folder that becomes unwritable mid-run -----------------------------------------------------------------
@pytest.mark.parametrize("write", ["savez", "flush"])
def test_a_folder_made_unwritable_mid_run_is_the_one_message_and_keeps_the_checkpoint(
    tmp_path, capsys, monkeypatch, write
):
    """``chattr +i`` (EPERM) of the run folder after its checkpoint at 400: the next evaluation's write, or the
    monitor's, fails as it would there."""
    calls = []
    if write == "savez":
        real = np.savez

        def immutable(path, **arrays):
            calls.append(1)
            if len(calls) >= 3:  # the evaluation at 600
                raise PermissionError(errno.EPERM, "Operation not permitted", path)
            return real(path, **arrays)

        monkeypatch.setattr(callbacks_module.np, "savez", immutable)
    else:
        real_step = callbacks_module.EpisodeCSVCallback._on_step

        def flush_fails(self):
            if self.num_timesteps > 600:
                self._file.close()
                self._file = open(os.devnull, "w")
                self._file.flush = lambda: (_ for _ in ()).throw(OSError(errno.EROFS, "Read-only file system"))
            return real_step(self)

        monkeypatch.setattr(callbacks_module.EpisodeCSVCallback, "_on_step", flush_fails)
    assert zoo(tmp_path, *SHORT, "--save-freq", "400", "--run-name", "ro") == 2
    err = capsys.readouterr().err
    run = tmp_path / "logs" / "maddpg" / "ro"
    assert f"error: cannot write in {run} (" in err and "Traceback" not in err, err
    assert "its checkpoint at 400 env steps is kept" in err and f"--resume {run}" in err
    assert ckpt.latest_checkpoint(str(run))[0] == 400


def test_chattr_immutable_mid_run(tmp_path, capsys, monkeypatch):
    """The real thing where the file system allows ``chattr +i``."""
    run = tmp_path / "logs" / "maddpg" / "imm"
    real = ckpt.save_checkpoint
    made = []

    def checkpoint_then_freeze(model, run_dir, *args, **kwargs):
        written = real(model, run_dir, *args, **kwargs)
        proc = subprocess.run(["chattr", "+i", run_dir], capture_output=True)
        if proc.returncode != 0:
            pytest.skip(f"chattr +i is not possible here ({proc.stderr.decode().strip()})")
        made.append(run_dir)
        return written

    monkeypatch.setattr(ckpt, "save_checkpoint", checkpoint_then_freeze)
    try:
        assert zoo(tmp_path, *SHORT, "--save-freq", "400", "--run-name", "imm") == 2
    finally:
        for path in made:
            subprocess.run(["chattr", "-i", path])
    err = capsys.readouterr().err
    assert f"error: cannot write in {run} (Operation not permitted)" in err and "Traceback" not in err, err
    assert ckpt.latest_checkpoint(str(run))[0] == 400


# -- 4. a full disk leaves no half checkpoint ---------------------------------------------------------------------
def test_a_full_disk_leaves_no_half_checkpoint_and_a_resume_reports_one_left_by_a_crash(tmp_path, capsys, monkeypatch):
    real = ckpt.save_to_pkl
    calls = []

    def fill_the_disk(file, obj, *args, **kwargs):
        calls.append(file)
        if len(calls) == 2:  # the second checkpoint's buffer: the disk is full
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(file, obj, *args, **kwargs)

    with monkeypatch.context() as patch:
        patch.setattr(ckpt, "save_to_pkl", fill_the_disk)
        assert zoo(tmp_path, *SHORT, "--save-freq", "400", "--run-name", "full") == 2
    run = str(tmp_path / "logs" / "maddpg" / "full")
    assert ckpt.checkpoint_steps(run) == [400]  # the model and state of 800 went with their failed buffer
    assert not os.path.exists(ckpt.state_path(run, 800))
    # a crash between the model and the buffer (an older version, a power cut) leaves them: the resume says so
    for path in (ckpt.model_path(run, 400), ckpt.state_path(run, 400)):
        copy = path.replace("_400_", "_800_")
        open(copy, "wb").write(open(path, "rb").read())
    capsys.readouterr()
    assert zoo(tmp_path, "--resume", run, "-n", "1") == 0
    err = capsys.readouterr().err
    assert "the checkpoint at 800 env steps has no replay buffer (the write did not finish)" in err
    assert "resuming from the checkpoint before it" in err
