"""The build fingerprint: every setting that changes the bytes of a dataset.

A dataset folder records the fingerprint it was built with
(``<out>/.partgraph-build/fingerprint.json``) and every run its own
(``<out>/.partgraph-build/runs/<all | shard-K-of-N>.json``). A run whose settings
differ from the folder's is refused before it touches anything, so a resumed or
sharded build can never mix shapes built under different settings; ``--overwrite``
rebuilds under the new settings. Build records carry the digest too, so ``--merge``
can tell which shards hold shapes of another fingerprint.

Bump :data:`BUILD_FORMAT` whenever a change to the code changes output bytes
(boxes, samples, relations, file layout): folders built before are then refused
instead of silently extended.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from partgraph import __version__
from partgraph.dataset.config import BUNDLED_SPLITS, RECORDS_DIR, BuildConfig, BuildConfigError
from partgraph.io.atomic import write_text_atomic

BUILD_FORMAT = 10
"""Version of what the build writes; 2: relations without the area pre-filter; 3: copies
share their original's box frame, rotations tried first as half-turns; 4: the faster
box search (a few boxes of large hulls turn to another frame of equal or smaller
volume) and surface moments by matrix products (rounding-level changes that can flip
the tie-broken frames of symmetric parts, so equivalent symmetry params); 5: fits
shared between copies of two different parts and between placements equal to 1e-5
(params of shared fits move at the rounding of the part files; a pair may take an
equivalent transform of equal error, such as another half-turn axis); 6: rotations about
an axis found between other siblings tried before a search (a ring of legs may take the
other of two equivalent turns), translations pre-filtered by directional widths, and a
flush box within 1e-4 of the hull's volume taken without a search (boxes move by ~1e-10),
and copies turned by any motion found through their principal axes (their boxes are the
original's moved; errors between them are measured once); 7: sibling copies found when
only some of the motions that match their vertices carry their triangles too (a mirrored
box; errors between such copies are then measured on the original's samples, so sampled
errors move, and a pair may take another equivalent half-turn axis); 8: a part's motion
onto itself that is its own inverse (a mirror, a half-turn) measured one way only (errors
and scores move at rounding level: dists by < 3e-15, params by < 1e-16 on the fixtures);
9: adjacency shared between pairs in the same relative position (their ADJ dist is the
first pair's: it moves by the copies' mismatch, 1e-6 on OBJ-rounded copies; the edge
sets are the same), and shared fits moved onto each pair in plain floats (params move
by < 5e-16); 10: copies allowed a vertex mismatch of at least 2e-6 shape units whatever
their size (parts under a few centimetres, screws and connectors, were never copies:
their boxes take the original's frame and their symmetries are measured once, so
their dists and params move at the rounding of the part files; the edge sets are the
same on the fixtures and the heavy set)."""

FINGERPRINT_FILE = "fingerprint.json"
RUNS_DIR = "runs"
SCHEMA = 1


class BuildRefusedError(BuildConfigError):
    """A run must not start on this ``--out`` (other settings, another run holds it)."""


def _splits_source(splits: str | None) -> str:
    """The split source as compared: ``hashed``, ``bundled`` or the folder's content
    digest (moving the folder changes nothing; editing a file does)."""
    if splits is None:
        return "hashed"
    if splits == BUNDLED_SPLITS:
        return BUNDLED_SPLITS
    digest = hashlib.sha256()
    for path in sorted(Path(splits).glob("*.json")):
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return f"folder sha256:{digest.hexdigest()[:16]}"


def build_settings(config: BuildConfig) -> dict[str, Any]:
    """The settings of ``config`` that change output bytes, by option name."""
    return {
        "build_format": BUILD_FORMAT,
        "partgraph_version": __version__,
        "points": config.points,
        "seed": config.seed,
        "adj_ratio": config.adj_ratio,
        "sym_ratio": config.sym_ratio,
        "max_children": config.max_children,
        "splits": _splits_source(config.splits),
    }


def settings_digest(settings: dict[str, Any]) -> str:
    """Short stable digest of a settings dict (stored in every build record)."""
    text = json.dumps(settings, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def run_tag(shard: tuple[int, int] | None) -> str:
    """``all`` for a whole build, ``shard-K-of-N`` for a shard."""
    return "all" if shard is None else f"shard-{shard[0]}-of-{shard[1]}"


def fingerprint_path(out: str | Path) -> Path:
    return Path(out) / RECORDS_DIR / FINGERPRINT_FILE


def run_path(out: str | Path, shard: tuple[int, int] | None) -> Path:
    return Path(out) / RECORDS_DIR / RUNS_DIR / f"{run_tag(shard)}.json"


def _payload(settings: dict[str, Any], splits: str | None) -> str:
    info = {"splits_given": splits}
    body = {"schema": SCHEMA, "digest": settings_digest(settings), "settings": settings}
    return json.dumps({**body, "info": info}, indent=1, sort_keys=True) + "\n"


def read_fingerprint(path: Path) -> dict[str, Any] | None:
    """The settings stored at ``path``, or None when there is no such file. A file that
    cannot be read is refused rather than ignored (it would hide a mismatch)."""
    if not path.is_file():
        return None
    try:
        return dict(json.loads(path.read_text(encoding="utf-8"))["settings"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise BuildRefusedError(
            f"{path} is unreadable ({exc}); it records the settings this folder was built"
            " with. Restore it, or rebuild with --overwrite."
        ) from None


def differences(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """``name: old -> new`` for every setting that differs (missing ones shown as -)."""
    names = sorted(set(old) | set(new), key=lambda n: (n not in new, n))
    return [
        f"{name}: {old.get(name, '-')!s} (folder) -> {new.get(name, '-')!s} (this run)"
        for name in names
        if old.get(name) != new.get(name)
    ]


def holds_shapes(out: Path) -> bool:
    """Whether ``out`` already holds dataset files (a build without fingerprint)."""
    return any(out.glob("*_hier/*.json"))


def settings_changed(out: Path, settings: dict[str, Any]) -> bool:
    """Whether ``out`` holds shapes built under settings other than ``settings`` (or
    under unknown ones: a folder without fingerprint)."""
    old = read_fingerprint(fingerprint_path(out))
    return old != settings if old is not None else holds_shapes(out)


def check_settings(config: BuildConfig, settings: dict[str, Any]) -> None:
    """Refuse (:class:`BuildRefusedError`) a run whose settings differ from those the
    folder, or this shard's earlier run, was built with; ``--overwrite`` lets it on."""
    if config.overwrite:
        return
    out = config.out
    for path, whose in (
        (fingerprint_path(out), "the folder"),
        (run_path(out, config.shard), f"an earlier {run_tag(config.shard)} run"),
    ):
        old = read_fingerprint(path)
        if old is not None and old != settings:
            lines = "\n  ".join(differences(old, settings))
            raise BuildRefusedError(
                f"--out {out} was built with other settings ({whose}, {path}):\n  {lines}\n"
                "Shapes built now would be mixed with those already there. Rerun with the"
                " folder's settings to resume, add --overwrite to rebuild every shape with"
                " the new settings, or choose a new --out."
            )
    if fingerprint_path(out).is_file() or not holds_shapes(out):
        return
    raise BuildRefusedError(
        f"--out {out} holds shapes but no {RECORDS_DIR}/{FINGERPRINT_FILE}: it was built by"
        " an older partgraph whose settings are unknown. Rebuild with --overwrite, or"
        " choose a new --out."
    )


def record_settings(config: BuildConfig, settings: dict[str, Any]) -> None:
    """Store the settings as the folder's and this run's fingerprint. A whole-folder
    ``--overwrite`` rebuilds every shard's shapes, so older run files go."""
    if config.overwrite and config.shard is None:
        for path in (Path(config.out) / RECORDS_DIR / RUNS_DIR).glob("*.json"):
            path.unlink()
    payload = _payload(settings, config.splits)
    write_text_atomic(fingerprint_path(config.out), payload)
    write_text_atomic(run_path(config.out, config.shard), payload)


def stale_runs(out: Path, settings: dict[str, Any]) -> list[str]:
    """Runs (by file) whose settings differ from ``settings``, with the differences."""
    found = []
    for path in sorted((out / RECORDS_DIR / RUNS_DIR).glob("*.json")):
        old = read_fingerprint(path)
        if old is not None and old != settings:
            found.append(f"{path.stem} ({path}): " + "; ".join(differences(old, settings)))
    return found


def check_merge(out: Path, settings: dict[str, Any], records: Iterable[dict[str, Any]]) -> None:
    """Refuse to merge shards built with settings other than ``settings`` (the options
    of the merge): name each such run, and count the shapes whose build record carries
    another fingerprint."""
    folder = read_fingerprint(fingerprint_path(out))
    problems = []
    if folder is not None and folder != settings:
        problems.append("the folder: " + "; ".join(differences(folder, settings)))
    problems += stale_runs(out, settings)
    digest = settings_digest(settings)
    odd = sorted(
        r["anno_id"]
        for r in records
        if r.get("status") == "written" and r.get("fingerprint") != digest
    )
    if odd:
        problems.append(
            f"{len(odd)} written shape(s) built with other settings, e.g. {', '.join(odd[:5])}"
        )
    if problems:
        lines = "\n  ".join(problems)
        raise BuildRefusedError(
            f"cannot merge {out}: shards were built with different settings:\n  {lines}\n"
            "Rebuild those shards with these settings and --overwrite, then --merge again."
        )
