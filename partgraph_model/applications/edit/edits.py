"""What a user asks to edit: part selectors and box edits (translate, scale, rotate).

A selector names one part of the shape being edited (the model's reconstruction): a
preorder node id (``"7"``), or a label path, ``/``-separated, where ``...`` stands for
any run of labels and a path not starting at the root label matches the end of full
labels (``leg``, ``chair_base/.../leg``, ``chair/chair_back``). When several parts
match, an index ``[K]`` (0-based, preorder) picks one: ``leg[2]``.

A box edit changes the target box about its own centre, in this order:

* ``scale`` (sx, sy, sz): factors along the world axes x, y, z; each box axis is scaled
  by the factor of the world axis it is most aligned with (so the box stays a box);
* ``rotate`` (axis, degrees): rotation about the world axis x, y or z through the box
  centre (right-handed);
* ``translate`` (dx, dy, dz): shape units.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from partgraph.errors import PartgraphError
from partgraph.geometry.rotation import coordinate_rotation
from partgraph.hierarchy import Box, Part, Shape

AXES = ("x", "y", "z")
ANY_LABELS = "..."
_INDEXED = re.compile(r"^(?P<path>.*?)\[(?P<index>-?\d+)\]$")


class EditError(PartgraphError, ValueError):
    """An edit cannot be made; the message names the shape, the part and the reason."""


@dataclass(frozen=True)
class PartEdit:
    """One part's edit: ``selector`` (module docstring), ``translate`` (3,) shape units,
    ``scale`` (3,) factors along world x, y, z, ``rotate`` (axis index 0-2, degrees)."""

    selector: str
    translate: tuple[float, float, float] = (0.0, 0.0, 0.0)
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    rotate: tuple[int, float] = (0, 0.0)

    def describe(self) -> dict:
        """JSON-ready description (for the report)."""
        return {
            "selector": self.selector,
            "translate": list(self.translate),
            "scale": list(self.scale),
            "rotate": {"axis": AXES[self.rotate[0]], "degrees": self.rotate[1]},
        }


# ---------------------------------------------------------------------------
# Parsing option values


def parse_vector(text: str, what: str) -> tuple[float, float, float]:
    """``"DX,DY,DZ"`` -> three floats, EditError naming ``what`` otherwise."""
    fields = [f.strip() for f in text.split(",")]
    try:
        values = tuple(float(f) for f in fields)
    except ValueError:
        raise EditError(f"{what} {text!r}: expected three numbers X,Y,Z") from None
    if len(values) != 3:
        raise EditError(f"{what} {text!r}: expected three numbers X,Y,Z, got {len(values)}")
    return values  # type: ignore[return-value]


def parse_rotation(text: str) -> tuple[int, float]:
    """``"AXIS,DEGREES"`` (axis x, y or z) -> (axis index, degrees)."""
    axis, sep, degrees = text.partition(",")
    axis = axis.strip().lower()
    if not sep or axis not in AXES:
        raise EditError(f"rotation {text!r}: expected AXIS,DEGREES with AXIS one of x, y, z")
    try:
        return AXES.index(axis), float(degrees)
    except ValueError:
        raise EditError(f"rotation {text!r}: {degrees.strip()!r} is not a number") from None


# ---------------------------------------------------------------------------
# Selecting parts


def _path_matches(pattern: list[str], labels: list[str]) -> bool:
    """Whether label components ``labels`` match ``pattern`` (``...`` = any run)."""
    if not pattern:
        return not labels
    head, rest = pattern[0], pattern[1:]
    if head == ANY_LABELS:
        return any(_path_matches(rest, labels[k:]) for k in range(len(labels) + 1))
    return bool(labels) and labels[0] == head and _path_matches(rest, labels[1:])


def _describe_parts(parts: Sequence[Part]) -> str:
    return ", ".join(f"{p.id} ({p.full_label})" for p in parts)


def select_part(shape: Shape, selector: str) -> Part:
    """The part of ``shape`` that ``selector`` names (module docstring); EditError
    naming the shape, the selector and the candidates otherwise."""
    parts = shape.parts()
    text = selector.strip()
    if text.isdigit():
        node = int(text)
        if node >= len(parts):
            raise EditError(f"shape {shape.name}: no part {node}; the ids are 0..{len(parts) - 1}")
        return parts[node]
    index = None
    indexed = _INDEXED.match(text)
    if indexed:
        text, index = indexed["path"], int(indexed["index"])
    pattern = [c for c in text.split("/") if c]
    if not pattern:
        raise EditError(f"shape {shape.name}: empty part selector {selector!r}")
    if pattern[0] != shape.root.label:
        pattern = [ANY_LABELS, *pattern]
    found = [p for p in parts if _path_matches(pattern, p.full_label.split("/"))]
    if not found:
        labels = sorted({p.full_label for p in parts})
        raise EditError(
            f"shape {shape.name}: no part matches {selector!r}; its labels are {labels}"
        )
    if index is None:
        if len(found) > 1:
            raise EditError(
                f"shape {shape.name}: {selector!r} matches {len(found)} parts"
                f" [{_describe_parts(found)}]; add an index, e.g. {text}[0], or use a node id"
            )
        return found[0]
    if not -len(found) <= index < len(found):
        raise EditError(
            f"shape {shape.name}: {selector!r}: index {index} out of range, {text!r} matches"
            f" {len(found)} parts [{_describe_parts(found)}]"
        )
    return found[index]


# ---------------------------------------------------------------------------
# Target boxes


def check_edit(edit: PartEdit, where: str) -> None:
    """EditError (naming ``where``, the shape and part) for NaN or infinite values or
    a scale factor that would make the box degenerate (zero or negative size)."""
    values = [*edit.translate, *edit.scale, edit.rotate[1]]
    if not all(math.isfinite(v) for v in values):
        raise EditError(f"{where}: the edit has NaN or infinite values: {edit.describe()}")
    bad = [f"{AXES[k]}={v:g}" for k, v in enumerate(edit.scale) if v <= 0]
    if bad:
        raise EditError(
            f"{where}: scale {', '.join(bad)} would make the box degenerate (zero or negative"
            " size); scale factors must be > 0"
        )


def edited_box(box: Box, edit: PartEdit, where: str) -> Box:
    """The target box: ``box`` edited as the module docstring says. EditError naming
    ``where`` for a bad edit or a resulting box of zero size."""
    check_edit(edit, where)
    world_axis = np.abs(box.rotation).argmax(axis=0)  # (3,): world axis of each box axis
    size = box.size * np.asarray(edit.scale, dtype=np.float64)[world_axis]
    if not np.all(size > 1e-9) or not np.all(np.isfinite(size)):
        raise EditError(f"{where}: the edited box would be degenerate (size {size.tolist()})")
    axis, degrees = edit.rotate
    rotation = coordinate_rotation(axis, math.radians(degrees)) @ box.rotation
    center = box.center + np.asarray(edit.translate, dtype=np.float64)
    return Box(center, size, rotation)


def part_where(shape: Shape, part: Part) -> str:
    """``shape NAME, part ID (LABEL)``: how messages name a part."""
    return f"shape {shape.name}, part {part.id} ({part.full_label})"
