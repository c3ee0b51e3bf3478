"""Camera and hand-eye calibration from chessboard views (OpenCV).

This module imports neither PyBullet nor MCAP: it takes images and flange poses, and returns estimates.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from vsplan._types import Array
from vsplan.errors import CalibrationError
from vsplan.geometry import make_pose


def chessboard_points(cols: int, rows: int, square: float) -> Array:
    """Inner-corner positions of a chessboard in its own frame, shape (cols*rows, 3), metres.

    Corner ``(i, j)`` (row ``i``, column ``j``) is at ``(j * square, i * square, 0)``, in OpenCV's order.
    """
    j, i = np.meshgrid(np.arange(cols), np.arange(rows))
    return np.column_stack((j.ravel() * square, i.ravel() * square, np.zeros(cols * rows)))


def detect_chessboard(rgb: NDArray[np.uint8], cols: int, rows: int) -> Array | None:
    """Subpixel inner corners of a ``cols x rows`` chessboard, shape (cols*rows, 2) px, or ``None``."""
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    found, corners = cv2.findChessboardCorners(
        gray, (cols, rows), cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    )
    if not found:
        return None
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), crit)
    return corners.reshape(-1, 2).astype(float)


@dataclass(frozen=True)
class IntrinsicsEstimate:
    """Result of :func:`calibrate_intrinsics`.

    Attributes
    ----------
    K : ndarray, shape (3, 3)
    rms_px : float
        RMS reprojection error (px).
    cMb : list of ndarray, shape (4, 4)
        Board pose in the camera frame, per used view.
    """

    K: Array
    rms_px: float
    cMb: list[Array]


def calibrate_intrinsics(
    object_points: ArrayLike, image_points: list[Array], image_size: tuple[int, int]
) -> IntrinsicsEstimate:
    """Pinhole intrinsics by ``cv2.calibrateCamera`` (no distortion: the simulated camera has none).

    Parameters
    ----------
    object_points : array_like, shape (M, 3)
        Board corners in the board frame (m), the same for every view.
    image_points : list of ndarray, shape (M, 2)
        Detected corners (px), one array per view (>= 3 views).
    image_size : (int, int)
        ``(width, height)``.
    """
    if len(image_points) < 3:
        raise CalibrationError(f"calibration needs >= 3 views with a detected board, got {len(image_points)}")
    obj = np.asarray(object_points, dtype=np.float32)
    # Skew is always zero in calibrateCamera's pinhole model; distortion is fixed at zero.
    flags = cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3
    rms, K, _dist, rvecs, tvecs = cv2.calibrateCamera(
        [obj] * len(image_points),
        [np.asarray(p, dtype=np.float32).reshape(-1, 1, 2) for p in image_points],
        tuple(int(x) for x in image_size),
        None,
        None,
        flags=flags,
    )
    cMb = [make_pose(cv2.Rodrigues(r)[0], t.reshape(3)) for r, t in zip(rvecs, tvecs, strict=True)]
    return IntrinsicsEstimate(np.asarray(K, dtype=float), float(rms), cMb)


def calibrate_hand_eye(wMe: list[Array], cMb: list[Array]) -> Array:
    """Hand-eye transform ``eMc`` (4, 4) from flange poses and board poses (``cv2.calibrateHandEye``, Tsai).

    Parameters
    ----------
    wMe : list of ndarray, shape (4, 4)
        Flange pose in the world (robot base) at each view.
    cMb : list of ndarray, shape (4, 4)
        Board pose in the camera frame at the same views.
    """
    if len(wMe) != len(cMb) or len(wMe) < 3:
        raise CalibrationError(f"hand-eye calibration needs >= 3 paired poses, got {len(wMe)} and {len(cMb)}")
    R, t = cv2.calibrateHandEye(
        [M[:3, :3] for M in wMe],
        [M[:3, 3].reshape(3, 1) for M in wMe],
        [M[:3, :3] for M in cMb],
        [M[:3, 3].reshape(3, 1) for M in cMb],
        method=cv2.CALIB_HAND_EYE_TSAI,
    )
    return make_pose(R, t.reshape(3))


def intrinsics_error(K_est: ArrayLike, K_true: ArrayLike) -> dict[str, float]:
    """Relative errors of ``fx, fy, u0, v0`` (estimate / truth - 1)."""
    Ke = np.asarray(K_est, dtype=float)
    Kt = np.asarray(K_true, dtype=float)
    return {
        "fx": float(Ke[0, 0] / Kt[0, 0] - 1),
        "fy": float(Ke[1, 1] / Kt[1, 1] - 1),
        "u0": float(Ke[0, 2] / Kt[0, 2] - 1),
        "v0": float(Ke[1, 2] / Kt[1, 2] - 1),
    }
