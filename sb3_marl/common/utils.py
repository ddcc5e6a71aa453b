"""Process settings for fast CPU training."""

from __future__ import annotations

import ctypes
import platform
import sys

#: mallopt parameters (glibc's malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


def keep_freed_memory(mmap_threshold: int = 32 << 20, trim_threshold: int = 1 << 30) -> bool:
    """Let glibc's malloc keep freed tensor memory for reuse instead of giving it back to the OS.

    An update round allocates and frees many tensors of a few MB. By default glibc serves such blocks with
    ``mmap`` and unmaps them on free, or trims its heap, so the next round page-faults the same memory in again.
    For Rec-MADDPG on reference (one thread, 2-core Intel Xeon VM) that cost 7k-17k page faults and up to 150 ms
    of system time a round: 603 ms a round on average without this call, 512 ms with it. Blocks below
    ``mmap_threshold`` come from the heap, and the heap keeps up to ``trim_threshold`` bytes free at its top.
    The replay storage (larger arrays) is still mapped on its own.

    The zoo and the benchmarks call this at start. A library user calls it once before training.
    It changes how malloc behaves for the whole process. Results do not change.

    :param mmap_threshold: blocks at least this large get their own mapping
    :param trim_threshold: free bytes at the top of the heap that malloc keeps
    :return: whether the settings were applied (glibc on Linux only; elsewhere nothing changes)
    """
    if not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    return bool(libc.mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold))) and bool(
        libc.mallopt(_M_TRIM_THRESHOLD, int(trim_threshold))
    )
