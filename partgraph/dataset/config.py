"""Options of a dataset build and the deterministic per-shape choices derived from them.

Everything a worker needs is in :class:`ShapeTask` (small, picklable), so the
same per-shape function runs in-process, in a process pool or on a Dask cluster.
Per-shape seeds and shard membership are pure functions of ``anno_id`` (and the
run seed), never of list order, so any worker count, order or sharding gives the
same bytes.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

from partgraph.errors import PartgraphError
from partgraph.hierarchy import MAX_CHILDREN

ALL_CATEGORIES = "all"
BUNDLED_SPLITS = "bundled"
"""``--splits bundled``: PartNet's official split files shipped inside the package."""
RECORDS_DIR = ".partgraph-build"
"""Folder under the output root for build bookkeeping: one record per shape, the
fingerprint, run files and locks."""
DEFAULT_SHAPE_TIMEOUT_S = 600.0
"""``--shape-timeout`` default: far above any real shape (the heaviest take seconds),
short enough that a stuck one does not hold a worker for hours."""


class BuildConfigError(PartgraphError, ValueError):
    """An option of ``build-dataset`` is invalid; the message says which and why."""


def _hash64(text: str) -> int:
    """63-bit integer from SHA-256 of ``text``: stable across runs, machines and Python
    versions (unlike ``hash()``)."""
    return int.from_bytes(hashlib.sha256(text.encode("utf-8")).digest()[:8], "little") >> 1


def shape_seed(seed: int, anno_id: str) -> int:
    """The sampling seed of one shape, from the run's ``seed`` and the shape's ``anno_id``."""
    return _hash64(f"partgraph-seed/{seed}/{anno_id}")


def shard_of(anno_id: str, num_shards: int) -> int:
    """Shard index 0..num_shards-1 of a shape: a hash of its ``anno_id``, so shards stay
    stable when shapes are added or removed."""
    return _hash64(f"partgraph-shard/{anno_id}") % num_shards


def parse_shard(text: str) -> tuple[int, int]:
    """``"K/N"`` -> (K, N) with 0 <= K < N (K is 0-based, as Slurm's ``--array=0-N``)."""
    try:
        k_text, n_text = text.split("/")
        k, n = int(k_text), int(n_text)
    except ValueError:
        raise BuildConfigError(f"--shard must be K/N with integers, got {text!r}") from None
    if n < 1 or not 0 <= k < n:
        raise BuildConfigError(f"--shard {text}: need 0 <= K < N (K is 0-based)")
    return k, n


@dataclass(frozen=True)
class BuildConfig:
    """Options of one ``build-dataset`` run (see ``partgraph build-dataset --help``).

    ``splits`` is None (hashed 7:1:2 split), :data:`BUNDLED_SPLITS`, or a folder of
    PartNet ``<Cat>.{train,val,test}.json`` files. ``workers`` None means all cores.
    ``adj_ratio`` / ``sym_ratio``: relation thresholds (fractions of the pair's mean
    bounding-sphere radius). ``shape_timeout``: seconds a shape may take before its
    worker is replaced and the shape recorded as failed (None: no limit).
    """

    partnet_root: Path
    out: Path
    category: str = ALL_CATEGORIES
    splits: str | None = None
    workers: int | None = None
    max_children: int = MAX_CHILDREN
    points: int = 1000
    seed: int = 0
    adj_ratio: float = 0.05
    sym_ratio: float = 0.05
    shape_timeout: float | None = DEFAULT_SHAPE_TIMEOUT_S
    shard: tuple[int, int] | None = None
    dask_scheduler: str | None = None
    overwrite: bool = False
    quiet: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "partnet_root", Path(self.partnet_root))
        object.__setattr__(self, "out", Path(self.out))
        if self.points < 1:
            raise BuildConfigError(f"--points must be at least 1, got {self.points}")
        if self.max_children < 1:
            raise BuildConfigError(f"--max-children must be at least 1, got {self.max_children}")
        for name in ("adj_ratio", "sym_ratio"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise BuildConfigError(f"--{name.replace('_', '-')} must be positive, got {value}")
        if self.shape_timeout is not None and not self.shape_timeout > 0:
            raise BuildConfigError(f"--shape-timeout must be positive, got {self.shape_timeout}")
        if self.workers is not None and self.workers < 1:
            raise BuildConfigError(f"--workers must be at least 1, got {self.workers}")
        if self.shard is not None:
            k, n = self.shard
            if n < 1 or not 0 <= k < n:
                raise BuildConfigError(f"shard {k}/{n}: need 0 <= K < N")
        if not self.partnet_root.exists():
            raise BuildConfigError(f"PARTNET_ROOT {self.partnet_root} does not exist")
        if self.splits not in (None, BUNDLED_SPLITS) and not Path(self.splits).is_dir():
            raise BuildConfigError(f"--splits {self.splits} is not a folder")


@dataclass(frozen=True)
class ShapeTask:
    """The work order of one shape: read ``folder``, write under ``out`` as ``category``."""

    folder: str
    anno_id: str
    category: str
    out: str
    points: int
    seed: int
    adj_ratio: float = 0.05
    sym_ratio: float = 0.05
    fingerprint: str = ""
    """Digest of the build settings, stored in the shape's build record."""
