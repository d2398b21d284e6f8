"""Small procedural StructureNet-format datasets for tests and benchmarks.

Each shape is a box-built chair with PartNet Chair labels, three levels deep:
``chair -> {chair_back -> back_surface -> back_single_surface, chair_seat ->
seat_surface -> seat_single_surface, chair_base -> regular_leg_base -> leg x4}``.
Dimensions vary per shape. Every node gets its oriented box and ``num_points``
area-uniform samples of its subtree's box surfaces (internal nodes too, as in
StructureNet's npz files). Legs carry ADJ and REF_SYM edges, the top-level parts
ADJ edges, so the files exercise the same reader paths as real data.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from partgraph.hierarchy import Box, Edge, Part, Shape
from partgraph.io.structurenet import split_list_path, write_shape, write_split_list

_FACE_AXES = ((0, 1, 2), (1, 2, 0), (2, 0, 1))
"""For a box face normal to axis a: (a, u, v) with u, v the in-face axes."""


def sample_box_surfaces(
    boxes: list[tuple[np.ndarray, np.ndarray]], count: int, rng: np.random.Generator
) -> np.ndarray:
    """``count`` area-uniform points (count, 3) on the union of axis-aligned box surfaces.

    boxes: list of (center (3,), size (3,)).
    """
    faces = []  # (center, size, axis, sign, area)
    for center, size in boxes:
        for a, u, v in _FACE_AXES:
            for sign in (-1.0, 1.0):
                faces.append((center, size, a, u, v, sign, size[u] * size[v]))
    areas = np.array([f[-1] for f in faces])
    which = rng.choice(len(faces), size=count, p=areas / areas.sum())
    uv = rng.uniform(-0.5, 0.5, size=(count, 2))
    points = np.empty((count, 3))
    for i, k in enumerate(which):
        center, size, a, u, v, sign, _ = faces[k]
        p = np.array(center, dtype=np.float64)
        p[a] += sign * size[a] / 2
        p[u] += uv[i, 0] * size[u]
        p[v] += uv[i, 1] * size[v]
        points[i] = p
    return points


def _node(
    label: str,
    boxes: list,
    surfaces: dict,
    children: list[Part] | None = None,
    edges: list[Edge] | None = None,
) -> Part:
    """A part whose box bounds ``boxes`` (its subtree's solids), recorded in ``surfaces``."""
    lo = np.min([c - s / 2 for c, s in boxes], axis=0)
    hi = np.max([c + s / 2 for c, s in boxes], axis=0)
    part = Part(
        label,
        children=children or [],
        edges=edges or [],
        box=Box((lo + hi) / 2, hi - lo, np.eye(3)),
    )
    surfaces[id(part)] = boxes
    return part


def toy_chair(anno_id: str, rng: np.random.Generator, num_points: int = 1000) -> Shape:
    """One procedural chair with points on every node (see the module docstring)."""
    w, d = rng.uniform(0.7, 1.0), rng.uniform(0.6, 0.9)
    h, t = rng.uniform(0.7, 0.9), rng.uniform(0.05, 0.12)
    back_h, leg = rng.uniform(0.6, 1.0), rng.uniform(0.05, 0.1)
    seat = (np.array([0.0, h + t / 2, 0.0]), np.array([w, t, d]))
    back = (np.array([0.0, h + t + back_h / 2, -d / 2 + t / 2]), np.array([w, back_h, t]))
    legs = [
        (np.array([sx * (w / 2 - leg / 2), h / 2, sz * (d / 2 - leg / 2)]), np.array([leg, h, leg]))
        for sx in (-1, 1)
        for sz in (-1, 1)
    ]
    surfaces: dict[int, list] = {}  # id(part) -> the solids its cloud samples
    leg_parts = [_node("leg", [b], surfaces) for b in legs]
    leg_edges = [
        Edge(0, 2, "REF_SYM", (0, h / 2, legs[0][0][2], 1, 0, 0), 0.0),
        Edge(1, 3, "REF_SYM", (0, h / 2, legs[1][0][2], 1, 0, 0), 0.0),
        Edge(0, 1, "ADJ", (), 0.1),
    ]
    s = surfaces
    base = _node("chair_base", legs, s, [_node("regular_leg_base", legs, s, leg_parts, leg_edges)])
    back_part = _node(
        "chair_back",
        [back],
        s,
        [_node("back_surface", [back], s, [_node("back_single_surface", [back], s)])],
    )
    seat_part = _node(
        "chair_seat",
        [seat],
        s,
        [_node("seat_surface", [seat], s, [_node("seat_single_surface", [seat], s)])],
    )
    root = _node(
        "chair",
        [seat, back, *legs],
        s,
        [back_part, seat_part, base],
        [Edge(0, 1, "ADJ", (), 0.0), Edge(1, 2, "ADJ", (), 0.0)],
    )
    shape = Shape(root, anno_id=anno_id, category="Chair")
    for part in shape.parts():
        points = sample_box_surfaces(surfaces[id(part)], num_points, rng)
        part.points = points.astype(np.float32)
    return shape


def make_toy_dataset(
    root: str | os.PathLike,
    num_train: int = 8,
    num_val: int = 2,
    seed: int = 0,
    num_points: int = 1000,
) -> Path:
    """Write a Chair dataset of toy chairs under ``root`` (hierarchies, npz, split lists:
    plain and ``_no_other_less_than_10_parts``, train / val / empty test). Returns root."""
    rng = np.random.default_rng(seed)
    ids = [str(1000 + i) for i in range(num_train + num_val)]
    for anno_id in ids:
        write_shape(root, "Chair", toy_chair(anno_id, rng, num_points))
    lists = {"train": ids[:num_train], "val": ids[num_train:], "test": []}
    for split, names in lists.items():
        for clean in (False, True):
            write_split_list(split_list_path(root, "Chair", split, clean), names)
    return Path(root)
