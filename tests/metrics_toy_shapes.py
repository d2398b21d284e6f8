"""Hand-built Chair hierarchies for the metric and interpolation tests (labels from the
bundled Chair semantics, boxes axis-aligned, legs exactly mirror-symmetric)."""

from __future__ import annotations

import copy

import numpy as np

from partgraph.hierarchy import Box, Edge, Part, Shape


def aabb(center, size) -> Box:
    return Box(np.asarray(center, float), np.asarray(size, float), np.eye(3))


def _leg(x: float, z: float, height: float, width: float) -> Part:
    return Part("leg", box=aabb([x, -height / 2 - 0.05, z], [width, height, width]))


def _ref(a: int, b: int, parent: Part) -> Edge:
    ca, cb = parent.children[a].box.center, parent.children[b].box.center
    normal = (cb - ca) / np.linalg.norm(cb - ca)
    return Edge(a, b, "REF_SYM", tuple((ca + cb) / 2) + tuple(normal), 0.0)


def toy_chair(anno_id: str = "toy", seat: float = 1.0, back: float = 0.9, leg: float = 0.7,
              width: float = 0.08, legs: int = 4) -> Shape:  # fmt: skip
    """chair -> seat (leaf), back (leaf), base -> regular_leg_base -> ``legs`` legs.

    Seat slab y in [-0.05, 0.05]; the back stands on it (ADJ, touching); legs hang below
    (ADJ to the seat through the base); legs 0/1 and 2/3 are mirror images (REF_SYM).
    """
    half = seat / 2 - width / 2
    corners = [(-half, -half), (half, -half), (-half, half), (half, half)][:legs]
    leg_base = Part("regular_leg_base", children=[_leg(x, z, leg, width) for x, z in corners])
    leg_base.box = aabb([0, -leg / 2 - 0.05, 0], [seat, leg, seat])
    if legs >= 2:
        leg_base.edges.append(_ref(0, 1, leg_base))
    if legs >= 4:
        leg_base.edges.append(_ref(2, 3, leg_base))
    base = Part("chair_base", children=[leg_base], box=leg_base.box)
    seat_part = Part("chair_seat", box=aabb([0, 0, 0], [seat, 0.1, seat]))
    back_part = Part("chair_back", box=aabb([0, 0.05 + back / 2, -seat / 2 + 0.05],
                                           [seat, back, 0.1]))  # fmt: skip
    root = Part("chair", children=[seat_part, back_part, base],
                edges=[Edge(0, 1, "ADJ"), Edge(0, 2, "ADJ")])  # fmt: skip
    root.box = aabb([0, (back - leg) / 2, 0], [seat, 0.1 + back + leg, seat])
    return Shape(root, anno_id=anno_id, category="Chair")


def random_chairs(count: int, seed: int) -> list[Shape]:
    """Chairs with random proportions and 2 or 4 legs."""
    rng = np.random.default_rng(seed)
    return [
        toy_chair(
            f"{seed}_{k}",
            seat=rng.uniform(0.7, 1.1),
            back=rng.uniform(0.5, 1.0),
            leg=rng.uniform(0.4, 0.8),
            width=rng.uniform(0.05, 0.12),
            legs=int(rng.choice([2, 4])),
        )  # fmt: skip
        for k in range(count)
    ]


def clone(shape: Shape) -> Shape:
    out = copy.deepcopy(shape)
    out.reindex()
    return out
