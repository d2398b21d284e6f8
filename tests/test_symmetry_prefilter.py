"""The symmetry pre-filter drops only pairs the rule rejects: parts whose areas differ a
lot but that a transform maps within the threshold (two boards of one length and
different widths, as on real furniture) are still tested and found."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from partgraph.geometry.hull import directional_widths, hull_measures, may_be_translates
from partgraph.hierarchy import PartMesh
from partgraph.relations.detect import (
    RelationConfig,
    could_be_symmetric,
    could_be_translated,
    detect_sibling_relations,
)
from partgraph.relations.features import pair_threshold, prepare_part


def _board(width: float, centre_y: float, length: float = 1.0) -> PartMesh:
    box = trimesh.creation.box([length, width, 0.02])
    box.apply_translation([0.0, centre_y, 0.0])
    return PartMesh(np.asarray(box.vertices), np.asarray(box.faces))


def test_two_boards_of_different_width_are_symmetric_as_the_rule_says():
    wide, narrow = _board(0.147, 0.0), _board(0.111, 0.4)
    a, b = prepare_part(wide), prepare_part(narrow)
    assert abs(a.area - b.area) > 0.2 * max(a.area, b.area)  # the old filter dropped them
    threshold = pair_threshold(a, b)
    error = (0.147 - 0.111) / 2  # the wide board's long edges stick out this far
    assert 0.5 * threshold < error < threshold
    assert could_be_symmetric(a, b, threshold)
    edges = detect_sibling_relations([wide, narrow], ["slat", "slat"], RelationConfig())
    found = {e.type: e for e in edges}
    assert {"TRANS_SYM", "REF_SYM"} <= set(found)
    assert found["TRANS_SYM"].dist == pytest.approx(error, rel=0.05)
    assert np.allclose(found["TRANS_SYM"].params, [0.0, 0.4, 0.0], atol=1e-3)


@pytest.mark.parametrize(
    ("width", "length"),
    [(0.147, 0.8), (0.02, 1.0)],  # shorter: radius; a stick, not a board: hull width
)
def test_boards_too_different_for_the_rule_are_dropped_before_any_fit(width, length):
    a, b = prepare_part(_board(0.147, 0.0)), prepare_part(_board(width, 0.4, length))
    threshold = pair_threshold(a, b)
    assert not could_be_symmetric(a, b, threshold)
    edges = detect_sibling_relations([a.mesh, b.mesh], ["slat", "slat"], RelationConfig())
    assert not [e for e in edges if e.type != "ADJ"]


@pytest.mark.parametrize("seed", range(20))
def test_hull_bounds_never_reject_a_pair_within_the_distance(seed):
    """Soundness: every vertex of a random hull moved by at most r (so the two sets are
    within Hausdorff distance r), then rotated or mirrored: never rejected at r."""
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(int(rng.integers(4, 200)), 3)) * rng.uniform(0.1, 2.0, size=3)
    if seed % 4 == 0:
        points[:, 2] = 0.0  # flat parts too
    r = float(rng.uniform(0.001, 0.2))
    moved = points + r * rng.uniform(0.0, 1.0, size=(len(points), 1)) * _unit(rng, len(points))
    rotation, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    moved = moved @ rotation.T + rng.normal(size=3)
    assert hull_measures(points).may_be_within(hull_measures(moved), r)


@pytest.mark.parametrize("seed", range(20))
def test_width_bound_never_rejects_a_translate_within_the_distance(seed):
    """Soundness of the translation pre-filter: vertices moved by at most r, then
    translated, are never rejected at r; turned a quarter, a flat bar is."""
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(int(rng.integers(1, 200)), 3)) * rng.uniform(0.1, 2.0, size=3)
    r = float(rng.uniform(0.001, 0.2))
    moved = points + r * rng.uniform(0.0, 1.0, size=(len(points), 1)) * _unit(rng, len(points))
    moved += rng.normal(size=3)
    assert may_be_translates(directional_widths(points), directional_widths(moved), r)
    bar = np.array([[x, y, 0.0] for x in (0.0, 1.0) for y in (0.0, 0.1)])
    turned = bar[:, [1, 0, 2]] + rng.normal(size=3)
    assert not may_be_translates(directional_widths(bar), directional_widths(turned), 0.1)


def test_a_turned_copy_skips_the_translation_search_and_keeps_its_rotation():
    board = _board(0.147, 0.0)
    turned = PartMesh(board.vertices[:, [1, 0, 2]] + [0.8, 0.0, 0.0], board.faces)
    a, b = prepare_part(board), prepare_part(turned)
    threshold = pair_threshold(a, b)
    assert could_be_symmetric(a, b, threshold)
    assert not could_be_translated(a, b, threshold)
    edges = detect_sibling_relations([board, turned], ["slat", "slat"], RelationConfig())
    assert {e.type for e in edges} == {"ROT_SYM"}  # a quarter turn, no mirror, no shift


def _unit(rng: np.random.Generator, count: int) -> np.ndarray:
    v = rng.normal(size=(count, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_hull_measures_of_known_solids():
    cube = np.array([[x, y, z] for x in (0, 1) for y in (0, 2) for z in (0, 3)], dtype=float)
    measures = hull_measures(cube)
    assert measures.volume == pytest.approx(6.0)
    assert measures.area == pytest.approx(22.0)
    assert measures.mean_width == pytest.approx(3.0)  # (a + b + c) / 2 for a box
    square = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=float)
    flat = hull_measures(square)
    assert (flat.volume, flat.area, flat.mean_width) == pytest.approx((0.0, 2.0, 1.0))
    segment = hull_measures(np.array([[0, 0, 0], [2, 0, 0], [1, 0, 0]], dtype=float))
    assert segment.mean_width == pytest.approx(1.0)


def test_a_pair_settled_below_half_the_threshold_refines_no_more_candidates(monkeypatch):
    from partgraph.relations import symmetry

    refined = []
    refine = symmetry.refine
    monkeypatch.setattr(symmetry, "refine", lambda *a, **k: refined.append(1) or refine(*a, **k))
    a, b = prepare_part(_board(0.147, 0.0)), prepare_part(_board(0.13, 0.4))
    threshold = pair_threshold(a, b)
    settled = symmetry.fit_symmetry("ROT_SYM", a, b, threshold)
    assert 0.25 * threshold < settled.error < symmetry.SETTLED * threshold
    assert refined == []  # the half-turn decided the pair; no ICP on the frame candidates
    # The full search (no settling) refines them and finds nothing better here.
    monkeypatch.setattr(symmetry, "SETTLED", 0.0)
    full = symmetry.fit_symmetry("ROT_SYM", prepare_part(_board(0.147, 0.0)), b, threshold)
    assert refined and full.error == settled.error
    # Above half the threshold the search still refines.
    refined.clear()
    monkeypatch.setattr(symmetry, "SETTLED", 0.5)
    c = prepare_part(_board(0.12, 0.4))
    assert symmetry.fit_symmetry("ROT_SYM", a, c, pair_threshold(a, c)) is not None
    assert refined


def test_a_probing_error_stops_on_the_first_samples_and_never_undercuts_the_stop():
    from partgraph.relations import symmetry

    a, b = prepare_part(_board(0.147, 0.0)), prepare_part(_board(0.12, 0.4))
    shift = (np.eye(3), np.array([0.0, 0.4, 0.0]))
    full = symmetry.fitting_error(a, b, *shift, points=128)
    queried = []
    distance_to = b.surface_distance_to
    b.surface_distance_to = lambda pts: queried.append(len(pts)) or distance_to(pts)
    low = full / 4  # a stop the first samples already exceed
    probed = symmetry.fitting_error(a, b, *shift, points=128, stop_above=low, probe=True)
    assert queried == [symmetry.PROBE_POINTS] and low < probed <= full
    # Above the error the probe changes nothing: the same floats, two-way.
    assert symmetry.fitting_error(a, b, *shift, points=128, stop_above=2 * full, probe=True) == full
