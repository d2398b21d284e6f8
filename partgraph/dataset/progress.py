"""Progress of a build: a tqdm bar (rate, ETA) on a terminal, plain periodic lines
otherwise (logs of batch jobs), nothing with ``quiet``."""

from __future__ import annotations

import os
import sys
import time
from typing import Any, TextIO


def _terminal_columns(stream: TextIO) -> int:
    try:
        return os.get_terminal_size(stream.fileno()).columns
    except (OSError, ValueError, AttributeError):
        return 0


class Progress:
    """Count finished shapes; show them on ``stream`` (stderr by default)."""

    def __init__(
        self,
        total: int,
        quiet: bool = False,
        stream: TextIO | None = None,
        interval_s: float = 10.0,
    ) -> None:
        self.total, self.quiet, self.interval_s = total, quiet, interval_s
        self.stream = stream or sys.stderr
        self.done = self.failed = 0
        self.start = self._last_line = time.monotonic()
        self._bar = None
        if not quiet and total and self.stream.isatty():
            from tqdm import tqdm

            # A pseudo-terminal of width 0 (some CI runners) would get an empty bar.
            sized = _terminal_columns(self.stream) > 0
            self._bar = tqdm(
                total=total,
                unit="shape",
                file=self.stream,
                dynamic_ncols=sized,
                ncols=None if sized else 100,
                nrows=None if sized else 24,
                desc="build-dataset",
            )

    def update(self, record: dict[str, Any]) -> None:
        self.done += 1
        self.failed += record.get("status") == "failed"
        if self._bar is not None:
            self._bar.update(1)
            if self.failed:
                self._bar.set_postfix(failed=self.failed, refresh=False)
        elif not self.quiet:
            now = time.monotonic()
            if now - self._last_line >= self.interval_s or self.done == self.total:
                self._last_line = now
                print(self.line(), file=self.stream, flush=True)

    def line(self) -> str:
        """``build-dataset: 40/200 shapes (20%), 3.9 shapes/s, ETA 41 s, 1 failed``."""
        elapsed = max(time.monotonic() - self.start, 1e-9)
        rate = self.done / elapsed
        percent = 100.0 * self.done / self.total if self.total else 100.0
        eta = (self.total - self.done) / rate if rate > 0 else float("inf")
        eta_text = f"{eta:.0f} s" if eta != float("inf") else "?"
        return (
            f"build-dataset: {self.done}/{self.total} shapes ({percent:.0f}%), "
            f"{rate:.2f} shapes/s, ETA {eta_text}, {self.failed} failed"
        )

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
