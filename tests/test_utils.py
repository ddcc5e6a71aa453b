"""Process settings (sb3_marl.common.utils)."""

from __future__ import annotations

import platform
import sys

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
