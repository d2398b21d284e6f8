"""Atomic file writes: write to a temporary name in the same folder, then rename.

An interrupted or killed process never leaves a half-written file under the
final name; at worst a ``.tmp-*`` file that the next run ignores. Files are
fsynced before the rename (``durable``), so a machine crash cannot leave an empty
file under the final name either; only advisory files (build records, rebuilt
when missing) skip that wait.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

TEMP_PREFIX = ".tmp-"


def write_atomic(
    path: str | os.PathLike, write: Callable[[BinaryIO], None], durable: bool = True
) -> Path:
    """Call ``write(fileobj)`` on a temporary file beside ``path``, fsync it (unless not
    ``durable``), rename to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=TEMP_PREFIX + path.name + ".", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            if durable:
                os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_bytes_atomic(path: str | os.PathLike, data: bytes, durable: bool = True) -> Path:
    return write_atomic(path, lambda f: f.write(data), durable)


def write_text_atomic(path: str | os.PathLike, text: str, durable: bool = True) -> Path:
    return write_bytes_atomic(path, text.encode("utf-8"), durable)
