"""partgraph.geometry.arrays gives the floats of the numpy calls it replaces: written
boxes, spheres and relations depend on them to the last bit."""

import numpy as np
import pytest

from partgraph.geometry.arrays import column_means, extents, row_norms


@pytest.mark.parametrize("count", [1, 2, 7, 1000, 30001])
@pytest.mark.parametrize("scale", [1e-6, 1.0, 1e6])
def test_reductions_match_numpy_bit_for_bit(count, scale):
    rng = np.random.default_rng(count)
    # Off the origin and of mixed magnitudes, where summation order shows in the last bits.
    points = rng.normal(size=(count, 3)) * rng.uniform(0.01, 10.0, size=(count, 1)) * scale
    points += rng.normal(size=3) * 3.0 * scale
    origin = rng.normal(size=3) * scale
    every_third = points[::3]  # a strided view, as callers pass column slices
    for x in (points, every_third):
        assert np.array_equal(row_norms(x), np.linalg.norm(x, axis=1))
        assert np.array_equal(row_norms(x, origin), np.linalg.norm(x - origin, axis=1))
        assert np.array_equal(extents(x), np.ptp(x, axis=0))
        assert np.array_equal(column_means(x), x.mean(axis=0))


def test_row_norms_leaves_its_input_alone():
    points = np.arange(12.0).reshape(4, 3)
    before = points.copy()
    row_norms(points)
    row_norms(points, np.ones(3))
    assert np.array_equal(points, before)
