"""Process settings for fast CPU training."""

from __future__ import annotations

import ctypes
import platform
import sys
import warnings

import torch as th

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

    The algorithms call this when they set up their model (``fast_cpu=True``, the default), the zoo and the
    benchmarks at start.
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


_warned_about_workers = False


def flushes_denormals() -> bool:
    """Whether every torch thread flushes denormal floats: doubled denormals come back 0 from each thread that does.

    An elementwise op on more elements than torch's grain size (32768) per thread runs on all of them. The
    denormals are made from their bits: converting the float 1e-39 would already be flushed in this thread.
    """
    bits = th.full(((1 << 16) * max(th.get_num_threads(), 1),), 1 << 20, dtype=th.int32)  # 1.47e-39
    return bool((bits.view(th.float32) * 2).eq(0).all())


def flush_denormals() -> bool:
    """Make torch flush denormal floats to zero (FTZ/DAZ, ``torch.set_flush_denormal``), in this thread and, when
    they start after this call, in torch's intra-op worker threads (new threads inherit the setting).

    As training goes on, more values reach the denormal range (below 1.2e-38; saturated LSTM gates are one
    source), and float32 operations that produce or read denormals take a slow path. On spread (2-core Intel Xeon
    VM, two threads) a Rec-MADDPG update round of the model trained to 500k env steps took 859 ms against 530 ms
    for a new model; with this call 490 and 488 ms. Flushed values differ from the exact ones by less than 1.2e-38.

    The algorithms call this when they set up their model (``fast_cpu=True``, the default). It changes the float
    mode of the whole process. When
    torch's worker threads started before it (a large torch operation ran first), they keep denormals and a
    warning says so: call this, or create the model, before other torch work.

    :return: whether this thread and the worker threads flush denormals (False where the CPU cannot)
    """
    global _warned_about_workers
    if not th.set_flush_denormal(True):
        return False
    flushed = flushes_denormals()
    if not flushed and not _warned_about_workers:
        _warned_about_workers = True
        warnings.warn(
            "torch's worker threads started before sb3_marl set them to flush denormal floats, so updates late in "
            "training can run 1.75x slower: create the model (or call "
            "sb3_marl.common.utils.flush_denormals()) before other large torch operations",
            stacklevel=2,
        )
    return flushed
