"""Position-based visual servoing (the paper's PbC baseline), Chaumette & Hutchinson 2006, sec. V.

The pose of the target is estimated on every frame with ``cv2.solvePnP`` from the target model and the
*estimated* intrinsics ``K_hat``; the law is the one that moves the camera origin on a straight line.

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike

from vsplan.camera import validate_K
from vsplan.control.base import REGULATOR_GAIN, Array, check_features, check_positive
from vsplan.errors import InvalidInputError
from vsplan.geometry import check_rigid, fast_matrix_to_rotvec, make_pose
from vsplan.planning.known import estimate_pose as estimate_pose_refined


def estimate_pose(
    oP: Array,
    s: Array,
    K_hat: Array,
    guess: tuple[Array, Array] | None = None,
) -> tuple[Array, Array, Array] | None:
    """Pose of the target in the camera, ``cMo``, by PnP.

    Without a guess: :func:`vsplan.planning.known.estimate_pose` (``SOLVEPNP_IPPE`` for a planar model, best of
    its two solutions, ``SOLVEPNP_SQPNP`` otherwise, then Levenberg-Marquardt refinement; IPPE alone is not the
    least-squares pose: 1.5 deg off on the fronto-parallel square, measured). With a guess ``(rvec, tvec)``
    (the previous frame's pose): ``SOLVEPNP_ITERATIVE`` (Levenberg-Marquardt) seeded with it.

    Parameters
    ----------
    oP : ndarray, shape (N, 3)
        Model points in the target frame (m).
    s : ndarray, shape (N, 2)
        Measured image points (px).
    K_hat : ndarray, shape (3, 3)
    guess : tuple of ndarray, optional
        ``(rvec (3,1), tvec (3,1))`` of the previous ``cMo``.

    Returns
    -------
    (cMo (4, 4), rvec (3, 1), tvec (3, 1)), or None if OpenCV fails or returns a non-finite pose.
    """
    img = np.ascontiguousarray(s, dtype=np.float64).reshape(-1, 1, 2)
    obj = np.ascontiguousarray(oP, dtype=np.float64).reshape(-1, 1, 3)
    if guess is None:
        try:
            cMo = estimate_pose_refined(oP, s, K_hat)
        except (InvalidInputError, cv2.error):
            return None
        rvec, _ = cv2.Rodrigues(cMo[:3, :3])
        return cMo, rvec, cMo[:3, 3].reshape(3, 1).copy()
    try:
        ok, rvec, tvec = cv2.solvePnP(
            obj, img, K_hat, None, guess[0].copy(), guess[1].copy(), True, cv2.SOLVEPNP_ITERATIVE
        )
    except cv2.error:
        return None
    if not ok or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        return None
    R, _ = cv2.Rodrigues(rvec)
    return make_pose(R, tvec.reshape(3)), rvec, tvec


class PBVS:
    r"""PBVS with ``e = (c*t_c, theta u)``: the camera origin moves on a straight line.

    Chaumette & Hutchinson 2006 (IEEE RAM, "Visual servo control part I", sec. V, first scheme): with
    ``c*Mc = c*Mo cMo^-1`` (current camera in the desired camera frame), ``t = c*t_c`` and ``theta u`` of
    ``c*Rc``::

        v = -lambda c*Rc^T c*t_c,     w = -lambda theta u

    so that ``d(c*t_c)/dt = c*Rc v = -lambda c*t_c`` (straight line to the goal, exponential decay) and
    ``d(theta u)/dt = L_w w = -lambda theta u`` (rotation about a fixed axis; ``L_w theta u = theta u``).
    The alternative scheme ``e = (c t_o - c* t_o, theta u)`` (target origin straight in the image) is
    not implemented.

    ``cMo`` comes from PnP with the target model and ``K_hat`` (:func:`estimate_pose`), seeded from the
    previous frame's estimate; ``c*Mo`` from PnP on the desired image ``s_goal`` (as a real system would,
    so a wrong ``K_hat`` biases both consistently) unless given.

    Parameters
    ----------
    oP : array_like, shape (N, 3)
        Target model points (m), in the same order as the image points, ``N >= 4``.
    s_goal : array_like, shape (N, 2)
        Desired image points (px).
    K_hat : array_like, shape (3, 3)
        Estimated intrinsics (px).
    lam : float
        Gain (1/s); default :data:`vsplan.control.base.REGULATOR_GAIN` (``servo.gain``'s default).
    cdMo : array_like, shape (4, 4), optional
        Desired pose of the target in the goal camera; default: PnP on ``s_goal``.
    """

    def __init__(
        self,
        oP: ArrayLike,
        s_goal: ArrayLike,
        K_hat: ArrayLike,
        lam: float = REGULATOR_GAIN,
        cdMo: ArrayLike | None = None,
    ) -> None:
        self.oP = np.asarray(oP, dtype=float)
        if self.oP.ndim != 2 or self.oP.shape[1] != 3 or not np.all(np.isfinite(self.oP)):
            raise InvalidInputError(f"oP must be a finite (N, 3) array, got shape {self.oP.shape}")
        self.s_goal = check_features(s_goal, "s_goal", n=self.oP.shape[0], min_points=4)
        self.K_hat = validate_K(K_hat).copy()
        self.lam = check_positive(lam, "lam")
        if cdMo is None:
            est = estimate_pose(self.oP, self.s_goal, self.K_hat)
            if est is None:
                raise InvalidInputError("PnP failed on the desired image s_goal")
            self.cdMo = est[0]
        else:
            self.cdMo = check_rigid(cdMo, "cdMo").copy()
        self._guess: tuple[Array, Array] | None = None

    def reset(self) -> None:
        """Forget the previous pose (the next PnP starts from scratch)."""
        self._guess = None

    def reference_ended(self, k: int) -> bool:
        """A regulator: the reference is constant."""
        return True

    def twist(self, s: Array, k: int) -> tuple[Array, dict[str, Any]]:
        """Camera screw from the estimated pose error.

        Parameters
        ----------
        s : ndarray, shape (N, 2)
            Measured points (px).
        k : int
            Control frame (unused).

        Returns
        -------
        T : ndarray, shape (6,)
            ``(v, w)`` (m/s, rad/s), camera frame; NaN if the pose estimation failed.
        info : dict
            ``phase``, ``error`` (6,) ``(c*t_c (m), theta u (rad))``, ``lambda``, ``cMo_hat`` (4, 4).
        """
        est = estimate_pose(self.oP, s, self.K_hat, self._guess)
        if est is None:
            return np.full(6, np.nan), {"phase": "regulate", "lambda": self.lam, "failure": "solvePnP failed"}
        cMo, rvec, tvec = est
        self._guess = (rvec, tvec)
        Ro, to = cMo[:3, :3], cMo[:3, 3]
        # c*Mc = c*Mo (cMo)^-1
        R = self.cdMo[:3, :3] @ Ro.T
        t = self.cdMo[:3, 3] - R @ to
        tu = fast_matrix_to_rotvec(R)  # scipy's conversion without its per-call overhead
        T = np.concatenate((-self.lam * (R.T @ t), -self.lam * tu))
        info = {
            "phase": "regulate",
            "error": np.concatenate((t, tu)),
            "lambda": self.lam,
            "cMo_hat": cMo,
        }
        return T, info
