"""The rotation modules: numpy (partgraph.geometry.rotation) against torch
(partgraph_model.ops.rotation), and each against scipy's Rotation."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from partgraph.geometry import rotation as R
from partgraph_model.ops import rotation as T

# Angles near the two ends of [0, pi], where axis-angle extraction changes method.
EDGE_ANGLES = [0.0, 1e-9, 1e-7, 1e-5, 1e-3, 1.0, np.pi - 1e-3, np.pi - 1e-5, np.pi - 1e-7, np.pi]


def random_quaternions(rng: np.random.Generator, count: int) -> np.ndarray:
    q = rng.normal(size=(count, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def scipy_matrix(quaternion: np.ndarray) -> np.ndarray:
    """scipy orders quaternions (x, y, z, w); ours are (w, x, y, z)."""
    return Rotation.from_quat(quaternion[..., [1, 2, 3, 0]]).as_matrix()


def half_turns() -> list[np.ndarray]:
    """Rotations by pi (trace -1, where Shepperd's method leaves the w branch)."""
    return [np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]


# -- quaternions ----------------------------------------------------------------


def test_quaternion_to_matrix_matches_scipy_and_torch():
    q = random_quaternions(np.random.default_rng(0), 200)
    ours = R.quaternion_to_matrix(q)
    assert ours.shape == (200, 3, 3)
    np.testing.assert_allclose(ours, scipy_matrix(q), atol=1e-12)
    np.testing.assert_allclose(T.quaternion_to_matrix(torch.tensor(q)).numpy(), ours, atol=1e-12)
    # A single quaternion gives the same matrix as in a batch.
    np.testing.assert_array_equal(R.quaternion_to_matrix(q[5]), ours[5])


def test_quaternion_sign_convention_is_scalar_first_right_handed():
    angle = 0.3
    q = np.array([np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)])  # (w, x, y, z)
    c, s = np.cos(angle), np.sin(angle)
    expected = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    np.testing.assert_allclose(R.quaternion_to_matrix(q), expected, atol=1e-15)
    np.testing.assert_allclose(T.quaternion_to_matrix(torch.tensor(q)).numpy(), expected)
    np.testing.assert_allclose(R.matrix_to_quaternion(expected), q, atol=1e-15)
    # -q is the same rotation; back to a quaternion, w >= 0 picks q.
    np.testing.assert_allclose(R.matrix_to_quaternion(R.quaternion_to_matrix(-q)), q, atol=1e-15)


def test_torch_quaternion_to_matrix_normalises_raw_vectors():
    q = torch.tensor(random_quaternions(np.random.default_rng(1), 20))
    scaled = q * torch.linspace(0.1, 5.0, 20)[:, None]
    torch.testing.assert_close(T.quaternion_to_matrix(scaled), T.quaternion_to_matrix(q))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_matrix_to_quaternion_numpy_torch_and_scipy_agree(dtype):
    rng = np.random.default_rng(2)
    mats = list(scipy_matrix(random_quaternions(rng, 100))) + half_turns()
    mats += [R.axis_angle_to_matrix(R.unit_vector(rng.normal(size=3)), a) for a in EDGE_ANGLES]
    mats = np.stack(mats)
    ours = np.stack([R.matrix_to_quaternion(m) for m in mats])
    batched = T.matrix_to_quaternion(torch.tensor(mats, dtype=dtype)).double().numpy()
    reference = Rotation.from_matrix(mats).as_quat()[:, [3, 0, 1, 2]]
    reference *= np.where(reference[:, :1] < 0, -1.0, 1.0)
    tol = 1e-12 if dtype == torch.float64 else 1e-6
    assert np.all(ours[:, 0] >= 0) and np.all(batched[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(ours, axis=1), 1.0, atol=1e-15)
    # At w = 0 (half turns) q and -q both have w >= 0: compare rotations there.
    general = reference[:, 0] > 1e-6
    np.testing.assert_allclose(ours[general], reference[general], atol=1e-12)
    np.testing.assert_allclose(batched[general], reference[general], atol=tol)
    np.testing.assert_allclose(R.quaternion_to_matrix(ours), mats, atol=1e-12)
    np.testing.assert_allclose(R.quaternion_to_matrix(batched), mats, atol=10 * tol)


# -- axis-angle -----------------------------------------------------------------


def test_skew_is_the_cross_product():
    rng = np.random.default_rng(3)
    v, u = rng.normal(size=(10, 3)), rng.normal(size=(10, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", R.skew(v), u), np.cross(v, u), atol=1e-14)


@pytest.mark.parametrize("angle", EDGE_ANGLES)
def test_axis_angle_round_trip_near_zero_and_pi(angle):
    rng = np.random.default_rng(4)
    for _ in range(20):
        axis = R.unit_vector(rng.normal(size=3))
        mat = R.axis_angle_to_matrix(axis, angle)
        np.testing.assert_allclose(mat, Rotation.from_rotvec(axis * angle).as_matrix(), atol=1e-14)
        back_axis, back_angle = R.matrix_to_axis_angle(mat)
        assert 0.0 <= back_angle <= np.pi
        assert abs(back_angle - angle) < 1e-6
        np.testing.assert_allclose(np.linalg.norm(back_axis), 1.0, atol=1e-12)
        np.testing.assert_allclose(R.axis_angle_to_matrix(back_axis, back_angle), mat, atol=1e-6)
        if 1e-5 <= angle <= np.pi - 1e-5:  # the axis is well defined: it is recovered
            np.testing.assert_allclose(back_axis, axis, atol=1e-6)
        if angle == np.pi:  # sign rule: largest component positive
            assert back_axis[np.argmax(np.abs(back_axis))] > 0
            np.testing.assert_allclose(np.abs(back_axis @ axis), 1.0, atol=1e-12)


def test_axis_angle_batches_and_rotation_vectors():
    rng = np.random.default_rng(5)
    axes = rng.normal(size=(6, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = rng.uniform(-3, 3, size=(4, 1))
    batch = R.axis_angle_to_matrix(axes, angles)
    assert batch.shape == (4, 6, 3, 3)
    np.testing.assert_allclose(batch[2, 3], R.axis_angle_to_matrix(axes[3], angles[2, 0]))
    for vector in rng.normal(size=(10, 3)):
        reference = Rotation.from_rotvec(vector).as_matrix()
        np.testing.assert_allclose(R.rotation_vector_to_matrix(vector), reference, atol=1e-14)
    np.testing.assert_array_equal(R.rotation_vector_to_matrix(np.zeros(3)), np.eye(3))


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_coordinate_rotation_is_the_axis_angle_rotation(axis):
    for angle in (-2.0, 0.3, np.pi):
        expected = Rotation.from_rotvec(np.eye(3)[axis] * angle).as_matrix()
        np.testing.assert_allclose(R.coordinate_rotation(axis, angle), expected, atol=1e-15)


# -- signed permutations --------------------------------------------------------


def test_signed_permutation_tables():
    mats, rows = R.signed_permutations()
    assert mats.shape == (48, 3, 3) and rows.shape == (48, 3)
    assert len({m.tobytes() for m in mats}) == 48
    for m, perm in zip(mats, rows, strict=True):
        np.testing.assert_array_equal(np.abs(m).sum(axis=0), 1.0)
        np.testing.assert_array_equal(np.abs(m).sum(axis=1), 1.0)
        np.testing.assert_array_equal(np.abs(m[perm, [0, 1, 2]]), 1.0)
    dets = np.round(np.linalg.det(mats))
    assert sorted(dets.tolist()) == [-1.0] * 24 + [1.0] * 24
    # Documented order: the identity first, then the third column's sign flipped.
    np.testing.assert_array_equal(mats[0], np.eye(3))
    np.testing.assert_array_equal(mats[1], np.diag([1.0, 1.0, -1.0]))

    proper = R.proper_signed_permutations()
    assert proper.shape == (24, 3, 3)
    np.testing.assert_array_equal(proper, mats[dets > 0])
    np.testing.assert_allclose(np.linalg.det(proper), 1.0)
    # A group: closed under products.
    keys = {m.tobytes() for m in proper}
    assert all((a @ b).tobytes() in keys for a in proper for b in proper)

    table = T.proper_signed_permutations(dtype=torch.float64)
    np.testing.assert_array_equal(table.numpy(), proper)
    assert T.proper_signed_permutations().dtype == torch.float32


# -- frames ---------------------------------------------------------------------


def test_orthonormal_frame_gram_schmidt_and_errors():
    frame = R.orthonormal_frame(np.array([2.0, 0, 0]), np.array([0.1, 3.0, 0]))
    np.testing.assert_allclose(frame, np.eye(3), atol=1e-15)
    rng = np.random.default_rng(6)
    for _ in range(10):
        x, y = rng.normal(size=(2, 3))
        frame = R.orthonormal_frame(x, y)
        np.testing.assert_allclose(frame.T @ frame, np.eye(3), atol=1e-14)
        np.testing.assert_allclose(np.linalg.det(frame), 1.0)
        np.testing.assert_allclose(frame[:, 0], x / np.linalg.norm(x))
    # Without a second direction: y from the world axis least aligned with x (here z).
    x = np.array([1.0, 0.2, 0.1])
    y = R.orthonormal_frame(x)[:, 1]
    np.testing.assert_allclose(y @ np.cross(x, [0, 0, 1.0]), 0, atol=1e-15)
    assert y[2] > 0.99
    with pytest.raises(ValueError, match="zero or non-finite"):
        R.orthonormal_frame(np.zeros(3), np.ones(3))
    with pytest.raises(ValueError, match="zero or non-finite"):
        R.orthonormal_frame(np.ones(3), 2 * np.ones(3))


def test_nearest_rotation_and_right_handed():
    rng = np.random.default_rng(7)
    rot = scipy_matrix(random_quaternions(rng, 1))[0]
    noisy = rot + 1e-6 * rng.normal(size=(3, 3))
    np.testing.assert_allclose(R.nearest_rotation(noisy), rot, atol=1e-5)
    mirrored = rot @ np.diag([1.0, 1, -1])
    np.testing.assert_allclose(np.linalg.det(R.nearest_rotation(mirrored)), 1.0)
    np.testing.assert_allclose(R.right_handed(mirrored), rot)
    assert R.right_handed(rot) is rot


def test_principal_frames_sign_rule_and_agreement():
    rng = np.random.default_rng(8)
    rot = scipy_matrix(random_quaternions(rng, 1))[0]
    points = rng.normal(size=(500, 3)) * [3.0, 2.0, 0.5] @ rot.T
    centred = points - points.mean(axis=0)
    by_points = R.principal_axes(centred)
    by_covariance = R.principal_frame(centred.T @ centred / len(centred))
    for frame in (by_points, by_covariance):
        np.testing.assert_allclose(frame.T @ frame, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(frame), 1.0)
        np.testing.assert_allclose(np.abs(frame.T @ rot), np.eye(3), atol=0.1)
    # Same axes up to sign; the covariance frame has the canonical signs.
    np.testing.assert_allclose(np.abs(by_points.T @ by_covariance), np.eye(3), atol=1e-9)
    for k in range(2):
        axis = by_covariance[:, k]
        assert axis[np.argmax(np.abs(axis))] > 0
    # Fewer than three points are completed to a frame.
    for count in (1, 2):
        few = R.principal_axes(centred[:count] - centred[:count].mean(axis=0))
        np.testing.assert_allclose(few.T @ few, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(few), 1.0)


def test_the_sign_rule_with_and_without_tie_rounding():
    # Two components equal in magnitude up to one ulp: exact magnitudes pick the
    # negative one (so the axis flips), rounded magnitudes tie and pick the first.
    x = np.array([0.7071067811865475, -0.7071067811865476, 0.0])
    y = np.array([0.0, 0.0, 1.0])
    exact = R.signed_axes_frame(x, y, tie_decimals=None)
    rounded = R.signed_axes_frame(x, y, tie_decimals=12)
    np.testing.assert_array_equal(exact[:, 0], -x)
    np.testing.assert_array_equal(rounded[:, 0], x)
    for frame in (exact, rounded):
        np.testing.assert_array_equal(frame[:, 1], y)
        np.testing.assert_allclose(np.linalg.det(frame), 1.0)
    # Away from ties the two agree.
    z = R.unit_vector(np.array([-0.2, 0.9, -0.3]))
    w = R.unit_vector(np.cross(z, [1.0, 0, 0]))
    np.testing.assert_array_equal(
        R.signed_axes_frame(z, w, tie_decimals=None), R.signed_axes_frame(z, w, tie_decimals=12)
    )


def test_plain_float_products_match_numpy():
    """vec3's 3x3 products (used once a sibling pair, where numpy's call overhead is
    most of the cost) give numpy's values to rounding."""
    from partgraph.geometry import vec3

    rng = np.random.default_rng(3)
    for _ in range(20):
        m, n, p = rng.normal(size=(3, 3)), rng.normal(size=(3, 3)), rng.normal(size=3)
        rows_m, rows_n = m.tolist(), n.tolist()
        np.testing.assert_array_equal(vec3.transpose(rows_m), m.T)
        np.testing.assert_allclose(vec3.matmul(rows_m, rows_n), m @ n, rtol=0, atol=1e-14)
        np.testing.assert_allclose(vec3.apply(rows_m, tuple(p)), m @ p, rtol=0, atol=1e-14)
