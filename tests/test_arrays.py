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


@pytest.mark.parametrize("kind", ["grid", "rounded", "specials", "magnitudes", "strided"])
def test_lexicographic_order_is_lexsorts_order(kind):
    """The welding sort of every clean-up: the order (ties included) of np.lexsort, on
    which vertex order and so every written byte depends."""
    from partgraph.geometry.mesh import lexicographic_order

    rng = np.random.default_rng(len(kind))
    for columns in (1, 3, 12):
        shape = (2000, columns)
        if kind == "grid":
            rows = rng.integers(-3, 4, size=shape).astype(float)
        elif kind == "rounded":
            rows = np.round(rng.normal(size=shape), 1)
        elif kind == "specials":
            values = [0.0, -0.0, 0.5, -1.0, 5e-324, -5e-324, 1e300, -1e300, np.inf, -np.inf]
            rows = rng.choice(values, size=shape)
        elif kind == "magnitudes":
            rows = rng.normal(size=shape) * 10.0 ** rng.integers(-300, 300, size=shape)
        else:  # not C-contiguous
            rows = np.asfortranarray(rng.integers(-2, 2, size=shape).astype(float))[:, ::-1]
        np.testing.assert_array_equal(lexicographic_order(rows), np.lexsort(rows.T[::-1]))
    with_nan = rng.normal(size=(100, 3))
    with_nan[::7, 1] = np.nan
    np.testing.assert_array_equal(lexicographic_order(with_nan), np.lexsort(with_nan.T[::-1]))
