"""One build at a time on an output folder, without locks that outlive their run.

A run holds an exclusive ``flock`` on ``<out>/.partgraph-build/locks/<tag>.lock``
(``all`` for a whole build or ``--merge``, ``shard-K-of-N`` for a shard) for as long
as it runs. The kernel drops the lock when the process ends in any way, ``kill -9``
included, so a crashed run never leaves the folder stuck: its lock file remains,
but nobody holds it. Shards of one build run side by side (each holds its own
lock); a whole build or a merge needs every lock of the folder free.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from pathlib import Path

from partgraph.dataset.config import RECORDS_DIR
from partgraph.dataset.fingerprint import BuildRefusedError, run_tag

LOCKS_DIR = "locks"


def _try_lock(fd: int) -> bool:
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


def _holder(path: Path) -> str:
    """Who holds a lock, as its file says (written by the holder when it took it)."""
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
        return f"pid {info['pid']} on {info['host']}, started {info['started']}"
    except (OSError, ValueError, KeyError, TypeError):
        return "a process that has not written its details yet"


def _refuse(out: Path, path: Path) -> BuildRefusedError:
    return BuildRefusedError(
        f"another build-dataset run is using --out {out} ({path.stem}: {_holder(path)}):"
        " wait for it to finish or stop it, then run again. Shards of one build may"
        " run at once; a whole build or --merge may not run beside them."
    )


def _others_free(out: Path, folder: Path, mine: Path, shard: tuple[int, int] | None) -> None:
    """Refuse when a conflicting lock is held: any other lock for a whole build or a
    merge, the ``all`` lock for a shard."""
    others = [folder / f"{run_tag(None)}.lock"] if shard is not None else folder.glob("*.lock")
    for path in others:
        if path == mine or not path.exists():
            continue
        fd = os.open(path, os.O_RDWR)
        try:
            if not _try_lock(fd):
                raise _refuse(out, path)
        finally:
            os.close(fd)  # closing drops the probe lock


class BuildLock:
    """Context manager holding the folder's lock for a run (see the module docstring)."""

    def __init__(self, out: str | Path, shard: tuple[int, int] | None = None) -> None:
        self.out = Path(out)
        self.shard = shard
        self.folder = self.out / RECORDS_DIR / LOCKS_DIR
        self.path = self.folder / f"{run_tag(shard)}.lock"
        self._fd: int | None = None

    def acquire(self) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        if not _try_lock(fd):
            os.close(fd)
            raise _refuse(self.out, self.path)
        try:
            _others_free(self.out, self.folder, self.path, self.shard)
        except BaseException:
            os.close(fd)
            raise
        started = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime())
        info = {"pid": os.getpid(), "host": socket.gethostname(), "started": started}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> BuildLock:
        self.acquire()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.release()
