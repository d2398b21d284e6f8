"""The run folder of a training or part pre-training run, one layer for both.

A run folder holds::

    config.json   the resolved configuration, readable JSON (sorted keys)
    metrics.csv   one row per epoch
    <last>        state after the latest epoch (weights, optimiser, scheduler, RNG)
    <best>        the epoch with the lowest validation loss

The checkpoint names differ by kind (:data:`VAE_RUN`, :data:`PART_RUN`,
:data:`ABSTRACTION_RUN`). Checkpoints
are ``torch.save`` files of plain data (tensors, numbers, strings, lists, dicts) tagged
with a format name and version, read back with ``torch.load(weights_only=True)``:
loading never runs code from the file. Every file is written atomically.
"""

from __future__ import annotations

import csv
import io
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from partgraph.errors import PartgraphError, first_line
from partgraph.io.atomic import write_atomic, write_text_atomic


class CheckpointError(PartgraphError, ValueError):
    """A checkpoint or run folder is missing, unreadable, unsafe or of another kind."""


class RunError(PartgraphError, ValueError):
    """A run folder cannot be started or resumed (exists already, config mismatch...)."""


@dataclass(frozen=True)
class RunLayout:
    """The file names of one kind of run folder, and how its checkpoints are tagged."""

    last: str
    best: str
    checkpoint_format: str
    checkpoint_version: int
    what: str  # the kind, in messages
    config: str = "config.json"
    metrics: str = "metrics.csv"


VAE_RUN = RunLayout("last.pt", "best.pt", "partgraph.structurenet-box", 1, "partgraph StructureNet")
PART_RUN = RunLayout(
    "checkpoint_last.pt", "checkpoint_best.pt", "partgraph-part-autoencoder", 1, "part autoencoder"
)
ABSTRACTION_RUN = RunLayout(
    "abstraction_last.pt", "abstraction_best.pt", "partgraph-abstraction", 1, "shape abstraction"
)


# ---------------------------------------------------------------------------
# Config and metrics


def write_config(run: str | os.PathLike, layout: RunLayout, config: dict[str, Any]) -> Path:
    """``config.json``: ``config`` as indented JSON with sorted keys."""
    text = json.dumps(config, indent=2, sort_keys=True) + "\n"
    return write_text_atomic(Path(run) / layout.config, text)


def read_config(run: str | os.PathLike, layout: RunLayout) -> dict[str, Any]:
    """The parsed ``config.json`` of a run folder; RunError when there is none."""
    path = Path(run) / layout.config
    if not path.is_file():
        raise RunError(f"{run} is not a training run: {path} is missing")
    return json.loads(path.read_text())


def metrics_text(columns: Sequence[str], rows: list[dict]) -> str:
    """A metrics CSV: a header of ``columns``, then one line a row (values as given,
    already formatted; a missing value is empty)."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(columns), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({c: row.get(c, "") for c in columns})
    return buffer.getvalue()


def metrics_rows(text: str) -> list[dict[str, str]]:
    """The rows of a metrics CSV's text, values as strings."""
    return list(csv.DictReader(io.StringIO(text)))


def numeric_rows(rows: list[dict[str, str]]) -> list[dict]:
    """Metrics rows as numbers: ``epoch`` an int, every other column a float."""
    return [{k: (int(v) if k == "epoch" else float(v)) for k, v in row.items()} for row in rows]


def write_metrics(path: str | os.PathLike, columns: Sequence[str], rows: list[dict]) -> Path:
    """Write :func:`metrics_text` at ``path``."""
    return write_text_atomic(path, metrics_text(columns, rows))


def read_metrics(path: str | os.PathLike) -> list[dict[str, str]]:
    """The rows of a metrics CSV file (none when it does not exist)."""
    path = Path(path)
    return metrics_rows(path.read_text()) if path.is_file() else []


EVAL_METRICS_FILE = "metrics.json"
"""What ``partgraph eval`` and ``eval-abstraction`` write, by default in the run folder."""


def write_eval_metrics(
    run: str | os.PathLike, result: dict, out: str | os.PathLike | None = None
) -> Path:
    """Write an evaluation ``result`` as indented JSON with sorted keys at ``out``, by
    default ``metrics.json`` beside the run's checkpoint (``run``: folder or file)."""
    if out is None:
        folder = Path(run) if Path(run).is_dir() else Path(run).parent
        out = folder / EVAL_METRICS_FILE
    return write_text_atomic(out, json.dumps(result, indent=2, sort_keys=True) + "\n")


# ---------------------------------------------------------------------------
# Checkpoints


def save_checkpoint_file(path: str | os.PathLike, layout: RunLayout, payload: dict) -> Path:
    """Write ``payload`` (plain data) at ``path`` atomically, tagged with the layout's
    checkpoint format and version."""
    tagged = {"format": layout.checkpoint_format, "version": layout.checkpoint_version}
    tagged.update(payload)
    return write_atomic(path, lambda f: torch.save(tagged, f))


def load_checkpoint_file(path: str | os.PathLike, layout: RunLayout) -> dict:
    """A checkpoint's payload, read onto the CPU with ``weights_only=True``;
    CheckpointError naming the file and the reason when it cannot be used."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no {layout.what} checkpoint at {path}: the file does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt or unsafe files
        reason = first_line(exc)
        raise CheckpointError(
            f"cannot load checkpoint {path}: it cannot be loaded safely ({reason})"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != layout.checkpoint_format:
        raise CheckpointError(f"{path} is not a {layout.what} checkpoint")
    if payload.get("version") != layout.checkpoint_version:
        raise CheckpointError(
            f"checkpoint {path} has version {payload.get('version')}, expected"
            f" {layout.checkpoint_version}"
        )
    return payload


def find_checkpoint(run: str | os.PathLike, layout: RunLayout, which: str = "best") -> Path:
    """The checkpoint a user means by ``run``: the file itself, or in a run folder the
    ``which`` (``best`` or ``last``) checkpoint; ``best`` falls back to ``last`` when the
    run has no best yet. CheckpointError when the folder holds neither."""
    run = Path(run)
    if run.is_file():
        return run
    if which not in ("best", "last"):
        raise ValueError(f"which must be 'best' or 'last', got {which!r}")
    names = (layout.best, layout.last) if which == "best" else (layout.last,)
    for name in names:
        if (run / name).is_file():
            return run / name
    raise CheckpointError(f"no {layout.what} checkpoint at {run}: it holds no {' or '.join(names)}")
