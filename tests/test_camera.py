"""Camera model: projection, coordinates, the interaction matrix (Eq. 4) against finite differences."""

import numpy as np
import pytest

from vsplan.camera import (
    Intrinsics,
    interaction_matrix,
    interaction_matrix_pixels,
    normalized_to_pixel,
    pixel_to_normalized,
    project_points,
)
from vsplan.errors import InvalidInputError
from vsplan.geometry import integrate_twist, inv_pose, make_pose, rotvec_to_matrix, transform_points


def random_scene(rng, n=5):
    cP = np.column_stack((rng.uniform(-0.3, 0.3, n), rng.uniform(-0.3, 0.3, n), rng.uniform(0.3, 2.0, n)))
    return cP


@pytest.mark.parametrize("seed", range(20))
def test_interaction_matrix_matches_finite_differences_of_projections(seed):
    """s(t) of fixed world points seen by a camera moving at screw T: ds/dt = L T (Eq. 4), rel. 1e-6."""
    rng = np.random.default_rng(seed)
    K = Intrinsics(
        rng.uniform(300, 1000), rng.uniform(300, 1000), rng.uniform(100, 500), rng.uniform(100, 400), 640, 480
    ).K
    cP = random_scene(rng)
    T = rng.normal(size=6)
    h = 1e-6

    def proj(dt):
        wMc = integrate_twist(np.eye(4), T, dt)  # camera moved; points fixed in the old camera frame
        return project_points(transform_points(inv_pose(wMc), cP), K)[0]

    p0, Z = project_points(cP, K)
    ds_fd = ((proj(h) - proj(-h)) / (2 * h)).reshape(-1)
    ds_L = interaction_matrix_pixels(p0, Z, K) @ T
    np.testing.assert_allclose(ds_L, ds_fd, rtol=1e-6, atol=1e-6 * np.abs(ds_fd).max())
    x = pixel_to_normalized(p0, K)
    dx_fd = ds_fd.reshape(-1, 2) / [K[0, 0], K[1, 1]]
    np.testing.assert_allclose(interaction_matrix(x, Z) @ T, dx_fd.reshape(-1), rtol=1e-6, atol=1e-9)


def test_interaction_matrix_of_a_few_points_equals_the_vectorized_form_bit_for_bit():
    """Up to 16 points L is built on floats (a control frame), beyond with array operations: the rows of 4-point
    blocks equal those of the 40-point matrix exactly (np.array_equal), NaN and inf included; a zero depth
    takes the array form (inf, as before); one depth for all points broadcasts as before."""
    rng = np.random.default_rng(3)
    x = rng.uniform(-0.6, 0.6, (40, 2))
    Z = rng.uniform(0.2, 3.0, 40)
    x[5, 0], Z[9], x[13, 1] = np.nan, np.inf, np.inf
    L = interaction_matrix(x, Z)
    assert L.shape == (80, 6)
    for j in range(0, 40, 4):
        assert np.array_equal(interaction_matrix(x[j : j + 4], Z[j : j + 4]), L[2 * j : 2 * j + 8], equal_nan=True)
    with np.errstate(divide="ignore"):
        L0 = interaction_matrix(x[:4], np.array([0.0, 1.0, 1.0, 1.0]))
    assert L0[0, 0] == -np.inf and L0.shape == (8, 6)
    np.testing.assert_array_equal(interaction_matrix(x[:4], [0.7]), interaction_matrix(x[:4], np.full(4, 0.7)))


def test_pixel_normalized_round_trip():
    K = Intrinsics(800, 790, 330, 250, 640, 480).K
    p = np.array([[0.0, 0.0], [640, 480], [123.4, 56.7]])
    np.testing.assert_allclose(normalized_to_pixel(pixel_to_normalized(p, K), K), p, atol=1e-9)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"fx": 0.0}, "fx"),
        ({"fy": -5.0}, "fy"),
        ({"u0": float("nan")}, "u0"),
        ({"width": 0}, "width"),
        ({"height": -1}, "height"),
    ],
)
def test_intrinsics_refuse_bad_values(kwargs, field):
    args = {"fx": 800.0, "fy": 800.0, "u0": 320.0, "v0": 240.0, "width": 640, "height": 480} | kwargs
    with pytest.raises(InvalidInputError, match=field):
        Intrinsics(**args)


def test_scaled_intrinsics_is_the_paper_error_model():
    k = Intrinsics(800, 800, 320, 240, 640, 480).scaled(1.2)
    assert (k.fx, k.fy, k.u0, k.v0, k.width) == (960, 960, 384, 288, 640)


def test_pose_helpers_consistent():
    R = rotvec_to_matrix([0.1, 0.2, 0.3])
    M = make_pose(R, [1, 2, 3])
    np.testing.assert_allclose(transform_points(M, [[0, 0, 0]])[0], [1, 2, 3])
