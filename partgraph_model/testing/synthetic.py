"""Random but valid part hierarchies in a category's vocabulary (chair-like by default),
with boxes on every part and relation edges with correct params. Used by the tests and
the benchmark until real datasets are at hand; deterministic for a given seed.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from partgraph.geometry.rotation import coordinate_rotation
from partgraph.hierarchy import Box, Edge, Part, Shape
from partgraph.io.semantics import Semantics, bundled_semantics
from partgraph.io.structurenet import hier_dir, split_list_path, write_shape_json, write_split_list


def _child_box(rng: np.random.Generator, parent: Box) -> Box:
    local = (rng.random(3) - 0.5) * parent.size * 0.6
    size = parent.size * rng.uniform(0.2, 0.6, 3)
    rot = parent.rotation @ coordinate_rotation(1, rng.uniform(-0.3, 0.3))
    return Box(parent.center + parent.rotation @ local, size, rot)


def _choose_labels(
    rng: np.random.Generator, semantics: Semantics, path: str, max_children: int, depth: int
) -> list[tuple[str, int]]:
    """(child path, copies) picks under ``path``: one for subtypes, a few otherwise."""
    kids = semantics.children_of(path)
    if semantics.types[semantics.index(path)] == "subtypes":
        return [(kids[int(rng.integers(len(kids)))], 1)]
    k = int(rng.integers(1, min(len(kids), 3) + 1)) if depth else min(len(kids), 3)
    picks = [kids[i] for i in sorted(rng.choice(len(kids), size=k, replace=False))]
    out, total = [], 0
    for p in picks:
        copies = int(rng.choice([1, 2, 4], p=[0.6, 0.34, 0.06]))
        copies = min(copies, max_children - total)
        if copies <= 0:
            break
        out.append((p, copies))
        total += copies
    return out


def _make_part(
    rng: np.random.Generator,
    semantics: Semantics,
    path: str,
    box: Box,
    depth: int,
    max_depth: int,
    max_children: int,
) -> Part:
    part = Part(label=path.rsplit("/", 1)[-1], box=box)
    stop = depth >= max_depth or (depth >= 1 and rng.random() < 0.3)
    if not semantics.children_of(path) or stop:
        return part
    for child_path, copies in _choose_labels(rng, semantics, path, max_children, depth):
        first = _child_box(rng, box)
        start = len(part.children)
        boxes = [first]
        axis_x, axis_z = box.rotation[:, 0], box.rotation[:, 2]
        if copies >= 2:  # a mirrored copy across the parent's local x = 0 plane
            offset = np.dot(first.center - box.center, axis_x)
            mirror = np.eye(3) - 2 * np.outer(axis_x, axis_x)
            rot = mirror @ first.rotation
            rot[:, 0] = -rot[:, 0]  # keep the frame right-handed
            boxes.append(Box(first.center - 2 * offset * axis_x, first.size, rot))
        shift = axis_z * box.size[2] * 0.3
        while len(boxes) < copies:  # translated copies of the first pair
            src = boxes[len(boxes) - 2]
            boxes.append(Box(src.center + shift, src.size, src.rotation))
        for b in boxes:
            part.children.append(
                _make_part(rng, semantics, child_path, b, depth + 1, max_depth, max_children)
            )
        if copies >= 2:
            mid = (boxes[0].center + boxes[1].center) / 2
            part.edges.append(Edge(start, start + 1, "REF_SYM", tuple(mid) + tuple(axis_x), 0.0))
        for k in range(2, copies):
            part.edges.append(Edge(start + k - 2, start + k, "TRANS_SYM", tuple(shift), 0.0))
    n = len(part.children)
    for a in range(n - 1):
        for b in range(a + 1, n):
            if rng.random() < (0.9 if b == a + 1 else 0.5):
                part.edges.append(Edge(a, b, "ADJ", (), float(rng.uniform(0, 0.02))))
    return part


def random_shape(
    seed: int,
    category: str = "Chair",
    semantics: Semantics | None = None,
    max_depth: int = 3,
    max_children: int = 10,
    name: str | None = None,
) -> Shape:
    """One random hierarchy: every part has a box, labels are valid vocabulary paths,
    children <= ``max_children``, edges carry params of the right length."""
    semantics = semantics or bundled_semantics(category)
    if semantics is None:
        raise ValueError(f"no bundled semantics for {category!r}; pass semantics")
    rng = np.random.default_rng(seed)
    root_path = next(p for p in semantics.paths if "/" not in p)
    root_box = Box(np.zeros(3), np.array([0.8, 1.4, 0.8]) * rng.uniform(0.8, 1.2, 3), np.eye(3))
    root = _make_part(rng, semantics, root_path, root_box, 0, max_depth, max_children)
    shape = Shape(root, anno_id=name or f"rand{seed:05d}", category=category)
    shape.validate(max_children=max_children, require_boxes=True)
    return shape


def write_random_dataset(
    root: str | os.PathLike,
    category: str = "Chair",
    splits: dict[str, int] | None = None,
    seed: int = 0,
    max_depth: int = 3,
) -> Path:
    """Write random shapes in the StructureNet layout under ``root``: ``<cat>_hier/*.json``,
    plain and ``_no_other_less_than_10_parts`` split lists. Returns the ``_hier`` folder."""
    splits = splits or {"train": 8, "val": 2, "test": 2}
    names_by_split: dict[str, list[str]] = {}
    index = seed * 100_000
    for split, count in splits.items():
        names = []
        for _ in range(count):
            shape = random_shape(index, category, max_depth=max_depth)
            write_shape_json(hier_dir(root, category) / f"{shape.anno_id}.json", shape)
            names.append(shape.anno_id)
            index += 1
        names_by_split[split] = names
    for split, names in names_by_split.items():
        for clean in (False, True):
            write_split_list(split_list_path(root, category, split, clean), names)
    return hier_dir(root, category)
