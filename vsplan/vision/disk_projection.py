"""Where the image centroid of a disk mark is, under perspective.

The image of a disk is an ellipse whose centre (= its area centroid) is *not* the projection of the
disk's centre unless the disk is fronto-parallel: the nearer half of the disk projects larger. This
module computes the exact centroid (centre of the image conic) and, as an independent check, the area
centroid of the densely projected boundary polygon.

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from vsplan._types import Array
from vsplan.camera import project_points
from vsplan.errors import PointBehindCameraError
from vsplan.geometry import transform_points


def disk_boundary(centre_o: ArrayLike, radius: float, n: int = 4096) -> Array:
    """``n`` points on the circle of ``radius`` (m) around ``centre_o`` in the plane z = 0, shape (n, 3)."""
    c = np.asarray(centre_o, dtype=float).reshape(3)
    a = 2.0 * np.pi * np.arange(n) / n
    return np.column_stack([c[0] + radius * np.cos(a), c[1] + radius * np.sin(a), np.full(n, c[2])])


def projected_disk_centroid(cMo: ArrayLike, centre_o: ArrayLike, radius: float, K: ArrayLike) -> Array:
    """Exact image centroid (px), shape (2,), of a disk lying in the plane ``z_o = 0``.

    With ``H = K [r1 r2 t]`` the plane-to-image homography of ``cMo`` and ``Q`` the circle's conic in
    plane coordinates, the image conic is ``C = H^-T Q H^-1``; the ellipse's centre ``p`` solves
    ``C[:2, :2] p = -C[:2, 2]``, and the centre of an ellipse is its area centroid.

    Parameters
    ----------
    cMo : array_like, shape (4, 4)
        Object pose in the camera optical frame (m).
    centre_o : array_like, shape (3,)
        Disk centre in the object frame (m), ``z = 0``.
    radius : float
        m.
    K : array_like, shape (3, 3)

    Raises
    ------
    PointBehindCameraError
        If part of the disk is not in front of the camera (the image would not be an ellipse).
    """
    cMo = np.asarray(cMo, dtype=float)
    c = np.asarray(centre_o, dtype=float).reshape(3)
    Z = transform_points(cMo, disk_boundary(c, radius, 64))[:, 2]
    if np.any(Z <= 0):
        raise PointBehindCameraError("disk not entirely in front of the camera")
    H = np.asarray(K, dtype=float) @ np.column_stack([cMo[:3, 0], cMo[:3, 1], cMo[:3, 3]])
    cx, cy = c[0], c[1]
    Q = np.array([[1.0, 0.0, -cx], [0.0, 1.0, -cy], [-cx, -cy, cx * cx + cy * cy - radius * radius]])
    Hinv = np.linalg.inv(H)
    C = Hinv.T @ Q @ Hinv
    return np.linalg.solve(C[:2, :2], -C[:2, 2])


def polygon_centroid(p: ArrayLike) -> Array:
    """Area centroid of a simple polygon (shoelace formula), vertices (n, 2) -> (2,)."""
    p = np.asarray(p, dtype=float)
    x, y = p[:, 0], p[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    A = 0.5 * cross.sum()
    return np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / (6.0 * A)


def projected_disk_centroid_numeric(
    cMo: ArrayLike, centre_o: ArrayLike, radius: float, K: ArrayLike, n: int = 4096
) -> Array:
    """Area centroid (px), shape (2,), of the projected boundary of the disk sampled at ``n`` points."""
    pts = transform_points(np.asarray(cMo, dtype=float), disk_boundary(centre_o, radius, n))
    if np.any(pts[:, 2] <= 0):
        raise PointBehindCameraError("disk not entirely in front of the camera")
    p, _ = project_points(pts, K)
    return polygon_centroid(p)


def disk_image_semi_axes(cMo: ArrayLike, oP: ArrayLike, radius: float, K: ArrayLike) -> Array:
    """Semi-axes (px) of the image ellipses of small disks in the plane ``z_o = 0``, shape (N, 2), major first.

    To first order in the radius ``R`` the projection maps the disk around its centre ``P_j`` (camera frame)
    through its Jacobian, so the ellipse's semi-axes are ``R`` times the singular values of

    .. math:: \\mathbf{A}_j = \\frac{1}{Z_j} \\begin{bmatrix} f_x & 0 & -f_x X_j / Z_j \\\\
              0 & f_y & -f_y Y_j / Z_j \\end{bmatrix} [\\mathbf{r}_1 \\ \\mathbf{r}_2]

    (``r_1, r_2`` the first two columns of ``cRo``: the disk's plane directions). The minor semi-axis is
    ``~ f R cos(theta) / Z`` with ``theta`` the angle between the line of sight and the plane normal: a disk
    seen edge-on is a line (minor axis 0).

    Parameters
    ----------
    cMo : array_like, shape (4, 4)
        Object pose in the camera optical frame (m).
    oP : array_like, shape (N, 3)
        Disk centres in the object frame (m), ``z = 0``.
    radius : float
        Disk radius (m).
    K : array_like, shape (3, 3)

    Raises
    ------
    PointBehindCameraError
        A disk centre is not in front of the camera.
    """
    cMo = np.asarray(cMo, dtype=float)
    K = np.asarray(K, dtype=float)
    cP = transform_points(cMo, np.atleast_2d(np.asarray(oP, dtype=float)))
    Z = cP[:, 2]
    if np.any(Z <= 0):
        raise PointBehindCameraError("a disk centre is not in front of the camera")
    E = cMo[:3, :2]
    out = np.empty((len(cP), 2))
    for j, (X, Y, Zj) in enumerate(cP):
        J = np.array([[K[0, 0], 0.0, -K[0, 0] * X / Zj], [0.0, K[1, 1], -K[1, 1] * Y / Zj]]) / Zj
        out[j] = radius * np.linalg.svd(J @ E, compute_uv=False)
    return out


def perspective_bias(cMo: ArrayLike, oP: ArrayLike, radius: float, K: ArrayLike) -> Array:
    """Image centroid minus the projection of the centre for each disk, shape (N, 2) (px)."""
    oP = np.atleast_2d(np.asarray(oP, dtype=float))
    centres, _ = project_points(transform_points(cMo, oP), K)
    cents = np.array([projected_disk_centroid(cMo, c, radius, K) for c in oP])
    return cents - centres
