"""The lock of a run folder: one process writes a run at a time.

A training process holds ``<run>/.lock`` for as long as it writes the run: an exclusive ``flock`` on the open file,
which the operating system releases when the process ends in any way (kill -9 and a machine restart included),
and in the file the holder's process id, host, start time and command line, so that a refusal can name it. A
process that ends normally empties the file (it stays, so that no second process can lock a removed one); a lock
file that names a holder while its ``flock`` is free was left by a process that ended without emptying it: it is
stale, and the next process takes it over with a note. Only the standard library here: the sweep checks its runs'
locks before it starts any of them.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time
from typing import IO, Any

LOCK_FILE = ".lock"


class RunFolderInUse(Exception):
    """Another process holds the run folder; the message names it."""


def describe(holder: dict[str, Any]) -> str:
    """The holder of a lock in words (its process, host, start time and command)."""
    since = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(holder.get("since", 0)))
    command = holder.get("command")
    return f"process {holder.get('pid', '?')} on {holder.get('host', '?')} since {since}" + (
        f" ({command})" if command else ""
    )


def _read(f: IO[str]) -> dict[str, Any] | None:
    f.seek(0)
    try:
        data = json.loads(f.read() or "null")
    except ValueError:
        return None
    return data if isinstance(data, dict) else None


class RunLock:
    """Hold ``run_dir`` for this process (:meth:`acquire`), until :meth:`release` or the process's end.

    :param run_dir: the run folder (it must exist)
    :param command: the holder's command line, as a refusal names it (default: this process's)
    """

    def __init__(self, run_dir: str, command: str | None = None) -> None:
        self.run_dir = run_dir
        self.command = command if command is not None else " ".join(sys.argv)
        self.path = os.path.join(run_dir, LOCK_FILE)
        self._file: IO[str] | None = None

    def acquire(self) -> str | None:
        """Take the lock.

        :return: a note when a stale lock (of a process that ended without releasing it) was taken over, else None
        :raise RunFolderInUse: another running process holds it
        """
        f = open(self.path, "a+")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read(f) or {}
            f.close()
            raise RunFolderInUse(
                f"run folder {self.run_dir} is in use by {describe(holder)}: wait for it to finish, or stop it "
                "(Ctrl-C or kill writes a checkpoint) and --resume then"
            ) from None
        stale = _read(f)
        f.seek(0)
        f.truncate()
        holder = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.time(), "command": self.command}
        f.write(json.dumps(holder))
        f.flush()
        self._file = f
        if stale:
            return f"note: took over the stale lock of {self.run_dir} left by {describe(stale)}, which no longer runs"
        return None

    def release(self) -> None:
        """Give the folder free: the lock file emptied, its ``flock`` released."""
        if self._file is None:
            return
        try:
            self._file.seek(0)
            self._file.truncate()
            self._file.flush()
        except OSError:  # e.g. a full disk: the flock goes with the file handle anyway; the next holder notes it
            pass
        self._file.close()
        self._file = None

    def __enter__(self) -> RunLock:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.release()


def holder_of(run_dir: str) -> dict[str, Any] | None:
    """Who holds ``run_dir`` now (a running process), or None when nobody does; the lock is not taken."""
    path = os.path.join(run_dir, LOCK_FILE)
    if not os.path.exists(path):
        return None
    try:
        f = open(path)
    except OSError:
        return None
    with f:
        try:
            fcntl.flock(f, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _read(f) or {}
        fcntl.flock(f, fcntl.LOCK_UN)
        return None


__all__ = ["LOCK_FILE", "RunFolderInUse", "RunLock", "holder_of"]
