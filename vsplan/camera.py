"""Pinhole camera model: intrinsics, projection, pixel <-> normalized coordinates, interaction matrix.

Camera optical frame: z forward, x right, y down. Pixels: ``u`` to the right, ``v`` down, origin at the
top-left corner of the image, pixel centres at integer coordinates.

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from vsplan._types import Array
from vsplan.errors import InvalidInputError


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics and image size.

    Attributes
    ----------
    fx, fy : float
        Focal lengths in pixels (> 0).
    u0, v0 : float
        Principal point in pixels.
    width, height : int
        Image size in pixels (> 0).
    """

    fx: float
    fy: float
    u0: float
    v0: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "u0", "v0"):
            if not np.isfinite(getattr(self, name)):
                raise InvalidInputError(f"intrinsics.{name} must be finite, got {getattr(self, name)}")
        for name in ("fx", "fy"):
            if getattr(self, name) <= 0:
                raise InvalidInputError(f"intrinsics.{name} must be > 0, got {getattr(self, name)}")
        for name in ("width", "height"):
            if int(getattr(self, name)) <= 0:
                raise InvalidInputError(f"image size {name} must be > 0, got {getattr(self, name)}")

    @property
    def K(self) -> Array:
        """Intrinsic matrix ``A``, shape (3, 3)."""
        return np.array([[self.fx, 0.0, self.u0], [0.0, self.fy, self.v0], [0.0, 0.0, 1.0]])

    @property
    def image_size(self) -> tuple[int, int]:
        """``(width, height)`` in pixels."""
        return (int(self.width), int(self.height))

    @classmethod
    def from_K(cls, K: ArrayLike, image_size: tuple[int, int]) -> Intrinsics:
        """Build from a 3x3 matrix ``A`` and ``(width, height)``; refuses skew and a bad last row."""
        K = validate_K(K)
        w, h = validate_image_size(image_size)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), w, h)

    def scaled(self, factor: float) -> Intrinsics:
        """Intrinsics with ``fx, fy, u0, v0`` all multiplied by ``factor`` (the paper's 20% error case)."""
        return Intrinsics(
            self.fx * factor, self.fy * factor, self.u0 * factor, self.v0 * factor, self.width, self.height
        )


def validate_K(K: ArrayLike) -> Array:
    """Check an intrinsic matrix: 3x3, finite, ``fx, fy > 0``, no skew, last row ``[0 0 1]``."""
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3):
        raise InvalidInputError(f"K must be 3x3, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise InvalidInputError("K contains NaN or inf")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InvalidInputError(f"K: focal lengths must be > 0, got fx={K[0, 0]}, fy={K[1, 1]}")
    if K[0, 1] != 0 or K[1, 0] != 0 or not np.allclose(K[2], [0, 0, 1]):
        raise InvalidInputError(f"K must be [[fx,0,u0],[0,fy,v0],[0,0,1]], got {K.tolist()}")
    return K


def validate_image_size(image_size: ArrayLike) -> tuple[int, int]:
    """Check ``(width, height)``: two positive integers."""
    arr = np.asarray(image_size)
    if arr.shape != (2,) or not np.all(np.isfinite(arr.astype(float))):
        raise InvalidInputError(f"image_size must be (width, height), got {image_size!r}")
    w, h = (int(x) for x in arr)
    if w <= 0 or h <= 0 or w != arr[0] or h != arr[1]:
        raise InvalidInputError(f"image_size must be two positive integers, got {image_size!r}")
    return w, h


def pixel_to_normalized(p: ArrayLike, K: ArrayLike) -> Array:
    """Normalized coordinates ``(x, y) = A^-1 (u, v, 1)``: shape (N, 2) px -> (N, 2), unitless."""
    K = np.asarray(K, dtype=float)
    p = np.atleast_2d(np.asarray(p, dtype=float))
    return np.column_stack(((p[:, 0] - K[0, 2]) / K[0, 0], (p[:, 1] - K[1, 2]) / K[1, 1]))


def normalized_to_pixel(x: ArrayLike, K: ArrayLike) -> Array:
    """Pixel coordinates ``(u, v)`` from normalized ``(x, y)``: shape (N, 2) -> (N, 2) px."""
    K = np.asarray(K, dtype=float)
    x = np.atleast_2d(np.asarray(x, dtype=float))
    return np.column_stack((K[0, 0] * x[:, 0] + K[0, 2], K[1, 1] * x[:, 1] + K[1, 2]))


def project_points(cP: ArrayLike, K: ArrayLike) -> tuple[Array, Array]:
    """Pinhole projection ``p = A [X/Z, Y/Z, 1]`` of points in the camera frame.

    Parameters
    ----------
    cP : array_like, shape (N, 3)
        Points in the camera optical frame (m).
    K : array_like, shape (3, 3)

    Returns
    -------
    p : ndarray, shape (N, 2)
        Pixel coordinates (meaningless where ``Z <= 0``).
    Z : ndarray, shape (N,)
        Depths (m).
    """
    cP = np.atleast_2d(np.asarray(cP, dtype=float))
    Z = cP[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = cP[:, :2] / Z[:, None]
    return normalized_to_pixel(x, K), Z


#: Up to this many points :func:`interaction_matrix` is built on Python floats (a control frame's marks).
_FEW_POINTS = 16


def interaction_matrix(x: ArrayLike, Z: ArrayLike) -> Array:
    r"""Point interaction matrix in normalized coordinates, Eq. (4), stacked for ``n`` points.

    .. math:: \mathbf{L}(\mathbf{p}, Z) = \begin{pmatrix} -\frac{1}{Z} & 0 & \frac{x}{Z} & xy & -(1+x^2) & y \\
              0 & -\frac{1}{Z} & \frac{y}{Z} & 1+y^2 & -xy & -x \end{pmatrix}, \quad
              \mathbf{L}(\mathbf{s}, \mathbf{Z}) = [\mathbf{L}^T(p_1, Z_1) \dots \mathbf{L}^T(p_n, Z_n)]^T
              \qquad (4)

    ``ds/dt = L T`` with ``s = (x1, y1, ..., xn, yn)`` and ``T = (v, w)`` the camera screw in the
    camera frame (m/s, rad/s)::

        L(p, Z) = [[-1/Z, 0, x/Z, x y, -(1 + x^2), y], [0, -1/Z, y/Z, 1 + y^2, -x y, -x]]

    Parameters
    ----------
    x : array_like, shape (n, 2)
        Normalized coordinates.
    Z : array_like, shape (n,)
        Depths (m), or any positive scale (``rho_j = Z_j / d*`` gives Eq. (9)'s ``S``).

    Returns
    -------
    ndarray, shape (2n, 6)
    """
    x = np.atleast_2d(np.asarray(x, dtype=float))
    Z = np.asarray(Z, dtype=float).reshape(-1)
    n = x.shape[0]
    if 0 < n <= _FEW_POINTS and x.shape[1] == 2 and Z.shape[0] == n and all(zl := Z.tolist()):
        # a few points (a control frame's L): the same products and sums on floats, without numpy's per-call
        # cost of the eleven array operations below (the vectorized form serves whole trajectories)
        rows = []
        for (xj, yj), zj in zip(x.tolist(), zl, strict=True):
            iz = 1.0 / zj
            rows.append((-iz, 0.0, xj * iz, xj * yj, -(1.0 + xj * xj), yj))
            rows.append((0.0, -iz, yj * iz, 1.0 + yj * yj, -xj * yj, -xj))
        return np.array(rows)
    xs, ys = x[:, 0], x[:, 1]
    iz = 1.0 / Z
    L = np.zeros((n, 2, 6))
    L[:, 0, 0] = -iz
    L[:, 0, 2] = xs * iz
    L[:, 0, 3] = xs * ys
    L[:, 0, 4] = -(1.0 + xs * xs)
    L[:, 0, 5] = ys
    L[:, 1, 1] = -iz
    L[:, 1, 2] = ys * iz
    L[:, 1, 3] = 1.0 + ys * ys
    L[:, 1, 4] = -xs * ys
    L[:, 1, 5] = -xs
    return L.reshape(2 * n, 6)


def interaction_matrix_pixels(p: ArrayLike, Z: ArrayLike, K: ArrayLike) -> Array:
    r"""Interaction matrix of pixel coordinates, Eq. (4) in pixels, shape (2n, 6): ``diag(fx, fy, ...) @ L(x, Z)``.

    .. math:: \frac{\partial (u, v)}{\partial \mathbf{r}} = \mathrm{diag}(f_x, f_y) \mathbf{L}(\mathbf{p}, Z) \qquad (4)

    Parameters
    ----------
    p : array_like, shape (n, 2)
        Pixel coordinates.
    Z : array_like, shape (n,)
        Depths (m).
    K : array_like, shape (3, 3)
    """
    K = np.asarray(K, dtype=float)
    L = interaction_matrix(pixel_to_normalized(p, K), Z)
    L[0::2] *= K[0, 0]
    L[1::2] *= K[1, 1]
    return L


def image_margin(p: ArrayLike, image_size: tuple[int, int]) -> Array:
    """Distance (px) of each point to the nearest image border, shape (N, 2) -> (N,); negative outside.

    The image spans ``[0, width] x [0, height]`` in continuous pixel coordinates.
    """
    p = np.atleast_2d(np.asarray(p, dtype=float))
    w, h = image_size
    return np.minimum.reduce([p[:, 0], w - p[:, 0], p[:, 1], h - p[:, 1]])
