"""Process settings (sb3_marl.common.utils)."""

from __future__ import annotations

import platform
import subprocess
import sys
import textwrap

import pytest

from sb3_marl.common import utils
from sb3_marl.common.utils import keep_freed_memory

GLIBC = sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"


@pytest.mark.skipif(not GLIBC, reason="mallopt is glibc's")
def test_keep_freed_memory_applies_both_settings_on_glibc():
    assert keep_freed_memory() is True
    assert keep_freed_memory(mmap_threshold=16 << 20, trim_threshold=256 << 20) is True


def test_keep_freed_memory_changes_nothing_without_glibc(monkeypatch):
    monkeypatch.setattr(utils.platform, "libc_ver", lambda: ("musl", "1.2"))
    monkeypatch.setattr(utils.ctypes, "CDLL", lambda name: pytest.fail(f"loaded {name} without glibc"))
    assert keep_freed_memory() is False


def _run_python(code: str) -> subprocess.CompletedProcess:
    # a fresh process: torch's float mode and its worker threads are per process
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, check=False)


DENORMAL_PROBE = """
import torch as th
def flushed():
    # denormals from their bits (1.47e-39; converting a float would be flushed already), doubled: on more
    # elements than torch's grain size per thread, so every worker thread computes a part, and on one element
    tiny = th.full((1 << 18,), 1 << 20, dtype=th.int32).view(th.float32)
    return bool((tiny * 2).eq(0).all()), float(tiny[:1] * 2)
"""


@pytest.mark.slow
def test_models_flush_denormals_in_every_torch_thread():
    result = _run_python(
        DENORMAL_PROBE
        + """
th.set_num_threads(2)
import warnings
warnings.simplefilter("error")
before = float(th.full((1,), 1 << 20, dtype=th.int32).view(th.float32) * 2)  # one element: no worker threads yet
from sb3_marl import MADDPG
MADDPG("MlpPolicy", "speaker_listener", device="cpu")
print(before, flushed())
"""
    )
    assert result.returncode == 0, result.stderr
    # exact float32 arithmetic before (2 x 2**-129 survives as a denormal), flushed to 0 after, in all threads
    assert result.stdout.split() == ["2.938735877055719e-39", "(True,", "0.0)"]


def test_flush_denormals_warns_when_the_worker_threads_started_before():
    result = _run_python(
        DENORMAL_PROBE
        + """
th.set_num_threads(2)
flushed()  # starts the worker threads, which keep exact denormals
from sb3_marl.common.utils import flush_denormals
print(flush_denormals(), flushed())
"""
    )
    assert result.returncode == 0, result.stderr
    assert "worker threads started before sb3_marl set them to flush denormal floats" in result.stderr
    # the calling thread flushes, the early worker threads do not
    assert result.stdout.split() == ["False", "(False,", "0.0)"]


def test_fast_cpu_false_leaves_the_process_as_it_is():
    result = _run_python(
        DENORMAL_PROBE
        + """
th.set_num_threads(2)
import sb3_marl.maddpg.maddpg as maddpg_module
from sb3_marl import MADDPG
calls = []
maddpg_module.keep_freed_memory = lambda: calls.append("keep")
MADDPG("MlpPolicy", "speaker_listener", n_envs=1, device="cpu", fast_cpu=False)
print(flushed(), calls)
MADDPG("MlpPolicy", "speaker_listener", n_envs=1, device="cpu")
print(flushed(), calls)
"""
    )
    assert result.returncode == 0, result.stderr
    first, second = result.stdout.strip().splitlines()
    assert first == "(False, 2.938735877055719e-39) []"  # exact denormals, malloc untouched
    # the default sets both up: this thread flushes (0.0); the worker threads, started by the first model's
    # torch work, keep denormals, and the warning says so
    assert second == "(False, 0.0) ['keep']"
    assert "worker threads started before sb3_marl set them to flush denormal floats" in result.stderr
