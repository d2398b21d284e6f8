"""Category semantics: the label vocabulary of a category and its colours.

A semantics file has lines ``<idx> <full/label/path> <type>`` with type one of
``leaf``, ``subcomponents``, ``subtypes`` (PartNet's ``after_merging_label_ids``
and StructureNet's ``part_semantics`` share this layout). The package ships the
files for Chair, Table, StorageFurniture, Bed, TrashCan and Vase (PartNet and
StructureNet, MIT, see ``partgraph/data/LICENSE.*``); for any other category a
vocabulary is derived from the shapes themselves.
"""

from __future__ import annotations

import colorsys
import hashlib
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from partgraph.errors import PartgraphError
from partgraph.io.atomic import write_text_atomic

LABEL_TYPES = ("leaf", "subcomponents", "subtypes")


class SemanticsError(PartgraphError, ValueError):
    """A semantics file is malformed or a label is not in the vocabulary."""


@dataclass(frozen=True)
class Semantics:
    """An ordered label vocabulary: ``paths[i]`` is the full label path with index i + 1
    in the file (StructureNet numbers from 1), ``types[i]`` its type."""

    category: str
    paths: tuple[str, ...]
    types: tuple[str, ...]
    _index: dict[str, int] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if len(self.paths) != len(self.types):
            raise SemanticsError(
                f"{self.category}: {len(self.paths)} paths, {len(self.types)} types"
            )
        if len(set(self.paths)) != len(self.paths):
            raise SemanticsError(f"{self.category}: duplicate label paths")
        object.__setattr__(self, "_index", {p: i for i, p in enumerate(self.paths)})

    def __len__(self) -> int:
        return len(self.paths)

    def __contains__(self, path: str) -> bool:
        return path in self._index

    def index(self, path: str) -> int:
        """0-based index of a full label path; :class:`SemanticsError` when unknown."""
        try:
            return self._index[path]
        except KeyError:
            raise SemanticsError(f"{self.category}: label {path!r} not in the vocabulary") from None

    def children_of(self, path: str) -> list[str]:
        """Full paths whose parent path is ``path`` (valid child labels)."""
        prefix = path + "/"
        return [p for p in self.paths if p.startswith(prefix) and "/" not in p[len(prefix) :]]

    def to_text(self) -> str:
        return "".join(
            f"{i + 1} {p} {t}\n"
            for i, (p, t) in enumerate(zip(self.paths, self.types, strict=True))
        )


def parse_semantics(text: str, category: str, source: str = "<text>") -> Semantics:
    paths, types = [], []
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        fields = line.split()
        if len(fields) != 3 or fields[2] not in LABEL_TYPES:
            raise SemanticsError(f"{source}:{lineno}: expected '<idx> <path> <type>', got {line!r}")
        paths.append(fields[1])
        types.append(fields[2])
    return Semantics(category, tuple(paths), tuple(types))


def read_semantics(path: str | os.PathLike, category: str | None = None) -> Semantics:
    path = Path(path)
    return parse_semantics(path.read_text(encoding="utf-8"), category or path.stem, str(path))


def write_semantics(path: str | os.PathLike, semantics: Semantics) -> Path:
    return write_text_atomic(path, semantics.to_text())


def _data_file(folder: str, name: str):
    return resources.files("partgraph") / "data" / folder / name


def bundled_categories() -> list[str]:
    """Categories whose semantics ship with the package."""
    folder = resources.files("partgraph") / "data" / "part_semantics"
    return sorted(p.name[:-4] for p in folder.iterdir() if p.name.endswith(".txt"))


def canonical_category(category: str) -> str:
    """The bundled spelling of a category name, matched case-insensitively."""
    for name in bundled_categories():
        if name.lower() == category.lower():
            return name
    return category


def bundled_semantics(category: str) -> Semantics | None:
    """The shipped vocabulary of ``category`` (case-insensitive), or None."""
    name = canonical_category(category)
    resource = _data_file("part_semantics", f"{name}.txt")
    if not resource.is_file():
        return None
    return parse_semantics(resource.read_text(encoding="utf-8"), name, str(resource))


def derive_semantics(category: str, paths: Iterable[tuple[str, bool]]) -> Semantics:
    """A vocabulary from the label paths parts use, each with whether that part has
    children (e.g. ``(p.full_label, bool(p.children)) for p in shape.parts()``): paths
    sorted, a path's type is ``leaf`` when it only ever labels leaves, else
    ``subcomponents``."""
    internal: set[str] = set()
    seen: set[str] = set()
    for path, has_children in paths:
        seen.add(path)
        if has_children:
            internal.add(path)
    ordered = sorted(seen)
    return Semantics(
        category,
        tuple(ordered),
        tuple("subcomponents" if p in internal else "leaf" for p in ordered),
    )


def semantics_for(category: str, paths: Iterable[tuple[str, bool]] = ()) -> Semantics:
    """The bundled vocabulary when there is one, else one derived from the label
    ``paths`` (:func:`derive_semantics`)."""
    return bundled_semantics(category) or derive_semantics(category, paths)


def label_colors(
    category: str, semantics: Semantics | None = None
) -> dict[str, tuple[int, int, int]]:
    """RGB 0-255 per full label path: the bundled colour file, else a colour hashed from
    the path (stable across runs and machines)."""
    colors: dict[str, tuple[int, int, int]] = {}
    resource = _data_file("semantics_colors", f"{canonical_category(category)}.txt")
    if resource.is_file():
        for line in resource.read_text(encoding="utf-8").splitlines():
            fields = line.split()
            if len(fields) == 4:
                colors[fields[0]] = (int(fields[1]), int(fields[2]), int(fields[3]))
    for path in semantics.paths if semantics else ():
        colors.setdefault(path, hashed_color(path))
    return colors


def hashed_color(label: str) -> tuple[int, int, int]:
    """A saturated colour from a label's hash, for labels without a colour file entry."""
    hue = int.from_bytes(hashlib.sha1(label.encode()).digest()[:4], "big") / 2**32
    r, g, b = colorsys.hsv_to_rgb(hue, 0.75, 0.95)
    return int(r * 255), int(g * 255), int(b * 255)
