r"""Online estimate of the target plane's depths from the image motion, for the tracking law's ``L-hat``.

**Why.** The tracking law (Eq. 14-16) is stable while the loop matrix ``L-hat^+ L`` has eigenvalues with
positive real parts. With a planar target ``L-hat = L(s*_k, rho_k d*-hat)`` (Eq. 4, 8-9) takes its depth
*ratios* from the normal ``n*`` of the initial-desired homography's decomposition (Eq. 7); with a wrong
``K_hat`` that homography is ``A~^-1 A H A^-1 A~`` (Eq. 12), its normal is biased, and on small or nearly
fronto-parallel targets the loop matrix can get an eigenvalue with a negative real part. In the ``K_hat``
normalized coordinates the scene is still a plane with the true depths (the third row of ``K_hat^-1 K`` is
``(0, 0, 1)``), which the camera's own motion shows.

**What is observed.** With the twist ``T = (v, w)`` applied over a period, the image of a point of the plane
moves by (Eq. 4)

.. math::

   \dot{\mathbf{x}}_j = \frac{1}{Z_j} \mathbf{L}_v(\mathbf{x}_j)\, \mathbf{v} + \mathbf{L}_\omega(\mathbf{x}_j)\,
   \boldsymbol{\omega}, \qquad \frac{1}{Z_j} = \bar{\mathbf{x}}_j^T \mathbf{w}, \quad
   \mathbf{w} = \frac{\mathbf{n}}{d}

(``n``, ``d``: the plane's unit normal and distance in the *current* camera frame, ``x-bar = (x, y, 1)``):
linear in the plane parameter ``w`` (3,). The plane is fixed in the world, so in the moving camera frame
(``dX/dt = -v - w x X``) ``dn/dt = -omega x n`` and ``dd/dt = -n^T v``, hence

.. math::

   \dot{\mathbf{w}} = -\boldsymbol{\omega} \times \mathbf{w} + \mathbf{w}\, (\mathbf{w}^T \mathbf{v}).

:class:`PlaneDepthObserver` is the extended Kalman filter of this model (a depth observer in the sense of
De Luca, Oriolo & Robuffo Giordano, ICRA 2008, with the planar constraint: 3 unknowns for all the marks):
prediction with the applied twist (Euler step, Jacobian ``F = I + dt (-[omega]_x + (w^T v) I + w v^T)``,
:meth:`~PlaneDepthObserver.transition_jacobian`; process noise proportional to the predicted change,
:data:`PROCESS_SIGMA`, shaped to the directions the frame's measurement observes, :func:`process_noise`),
update with the measured displacement ``(x_k - x_{k-1}) / dt - L_omega w`` (at the mid-point of the two
images, measurement matrix ``D_j = (L_v(x_j) v) x-bar_j^T``). It starts from the plan's
depths at the first reference sample (the least-squares ``w`` with ``x-bar_j^T w = 1 / Z*_0j``), so it gives
the plan's model until the motion says otherwise, and it estimates the depths *the loop sees* in ``K_hat``
coordinates (those that make ``L-hat`` match the measured image motion). Without translation (``v = 0``) the
update carries no information and the estimate is only propagated.

The tracking law uses these depths in its feedback term only (:class:`~vsplan.control.TrajectoryTrackingIBVS`,
``depth_observer``; ``servo.tracking_depth = "observer"``, the default for planar plans). A known-target plan
measures its marks' depths in each image instead (:mod:`vsplan.control.model_depths`): the observer reads
motion the twist did not command, e.g. a push, as a depth change. Measured effect: docs/DESIGN.md, hazards.
The filter costs a few 3x3 and (2N)x(2N) products per frame. This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from vsplan._types import Array
from vsplan.camera import interaction_matrix
from vsplan.errors import InvalidInputError

#: Initial standard deviation of ``w``, relative to ``|w|`` (the plan's ``d*`` is 20 % wrong in the
#: calibration-error sweeps and the normal 5-8 deg: 0.3 covers both).
INITIAL_SIGMA = 0.3
#: Process noise of ``w``: standard deviation of the prediction's error as a fraction of the change it predicts,
#: ``|w_{k+1|k} - w_k|`` (the Euler step and the applied twist are the model's errors; they scale with the
#: motion, so a camera at rest neither drifts nor inflates the covariance: near the goal the estimate keeps
#: what the motion showed, and the noise of a nearly static image cannot move it). Measured on the failing
#: broad_targets_20pct seeds of tests/test_depth_observer.py: 0.5 left trial 8 diverging, 3.0 trial 15; 1.5
#: converges all. (A constant drift instead, 0.1 ``|w|`` per sqrt(s), made a rendered 320x240 run time out near the
#: goal: a camera at rest inflated the covariance until the blob noise moved the estimate.)
PROCESS_SIGMA = 1.5
#: Standard deviation of a measured image position (px), converted to a displacement rate per period.
PIXEL_SIGMA = 0.5


def _skew(a: Array) -> Array:
    return np.array(((0.0, -a[2], a[1]), (a[2], 0.0, -a[0]), (-a[1], a[0], 0.0)))


class PlaneDepthObserver:
    r"""Extended Kalman filter of the plane ``w = n / d`` in the current camera frame (module docstring).

    Parameters
    ----------
    x0 : array_like, shape (N, 2)
        Normalized image points (with ``K_hat``) at which ``Z0`` is given.
    Z0 : array_like, shape (N,)
        Their depths (m), ``> 0``: the plan's model at the first reference sample.
    dt : float
        Control period (s).
    fx : float
        Estimated focal length (px), to express :data:`PIXEL_SIGMA` in normalized units.
    initial_sigma, process_sigma, pixel_sigma : float
        :data:`INITIAL_SIGMA`, :data:`PROCESS_SIGMA`, :data:`PIXEL_SIGMA`.
    """

    def __init__(
        self,
        x0: ArrayLike,
        Z0: ArrayLike,
        dt: float,
        fx: float,
        initial_sigma: float = INITIAL_SIGMA,
        process_sigma: float = PROCESS_SIGMA,
        pixel_sigma: float = PIXEL_SIGMA,
    ) -> None:
        x0 = np.asarray(x0, dtype=float)
        Z0 = np.asarray(Z0, dtype=float)
        if x0.ndim != 2 or x0.shape[1] != 2 or x0.shape[0] < 3 or Z0.shape != (x0.shape[0],):
            raise InvalidInputError(f"x0 must be (N >= 3, 2) and Z0 (N,), got {x0.shape} and {Z0.shape}")
        if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(Z0)) and np.all(Z0 > 0)):
            raise InvalidInputError("x0 and Z0 must be finite, Z0 > 0")
        for name, v in (("dt", dt), ("fx", fx), ("initial_sigma", initial_sigma), ("process_sigma", process_sigma),
                        ("pixel_sigma", pixel_sigma)):  # fmt: skip
            if not (math.isfinite(v) and v > 0):
                raise InvalidInputError(f"{name} must be finite and > 0, got {v}")
        self.dt = float(dt)
        self.q = float(process_sigma)
        self.r = 2.0 * (float(pixel_sigma) / float(fx) / self.dt) ** 2  # the difference of two noisy images
        self.w0 = np.linalg.lstsq(_homogeneous(x0), 1.0 / Z0, rcond=None)[0]
        self.P0 = (float(initial_sigma) * float(np.linalg.norm(self.w0))) ** 2 * np.eye(3)
        from vsplan.control._kernels import observer_update  # numba: imported with the first observer

        self._compiled_update = observer_update
        self.reset()

    def reset(self) -> None:
        """Back to the initial estimate."""
        self.w = self.w0.copy()
        self.P = self.P0.copy()

    def transition(self, w: Array, T: Array) -> Array:
        r"""One Euler step of ``dw/dt = -omega x w + w (w^T v)`` over ``dt`` (:func:`plane_transition`)."""
        return plane_transition(w, T, self.dt)

    def transition_jacobian(self, w: Array, T: Array) -> Array:
        r"""``d transition / d w = I + dt (-[omega]_x + (w^T v) I + w v^T)``, shape (3, 3)."""
        v, om = T[:3], T[3:]
        return np.eye(3) + self.dt * (-_skew(om) + float(w @ v) * np.eye(3) + np.outer(w, v))

    @staticmethod
    def measurement_matrix(x: Array, v: Array) -> Array:
        r"""``D`` (2N, 3) with ``L_v(x_j) v / Z_j = D_j w`` for ``1 / Z_j = x-bar_j^T w``.

        ``D_j = (L_v(x_j) v) x-bar_j^T`` (``x`` (N, 2) normalized, ``v`` (3,) m/s).
        """
        Lv = interaction_matrix(x, np.ones(len(x))).reshape(-1, 2, 6)[:, :, :3] @ v
        return np.einsum("ni,nj->nij", Lv, _homogeneous(x)).reshape(-1, 3)

    def update(self, x_prev: Array, x: Array, T: Array) -> None:
        """Predict with the twist ``T`` (6,) applied between the images ``x_prev`` and ``x`` (N, 2, normalized),
        then correct with their displacement. Rows with NaN (marks not measured) are left out.

        With every mark measured (the common frame) this is :func:`vsplan.control._kernels.observer_update`, the
        compiled counterpart of :meth:`_update_general` (equal to rounding); otherwise, or if the innovation
        covariance is singular, :meth:`_update_general` itself.
        """
        xf = np.ascontiguousarray(x, dtype=float).reshape(-1)
        pf = np.ascontiguousarray(x_prev, dtype=float).reshape(-1)
        Tf = np.ascontiguousarray(T, dtype=float)
        if xf.shape[0] >= 4 and xf.shape == pf.shape and Tf.shape == (6,):
            if (
                self.w.flags.writeable
                and self.P.flags.writeable
                and self._compiled_update(self.w, self.P, pf, xf, Tf, self.dt, self.q, self.r)
            ):
                return
        self._update_general(x_prev, x, T)

    def _update_general(self, x_prev: Array, x: Array, T: Array) -> None:
        """:meth:`update` in matrix form (:meth:`transition`, :meth:`transition_jacobian`,
        :meth:`measurement_matrix`), for any set of measured marks."""
        F = self.transition_jacobian(self.w, T)
        w = self.transition(self.w, T)
        ok = np.isfinite(x).all(axis=1) & np.isfinite(x_prev).all(axis=1)
        measured = ok.sum() >= 2
        if measured:
            xm = 0.5 * (x[ok] + x_prev[ok])
            D = self.measurement_matrix(xm, T[:3])
        sigma = self.q * float(np.linalg.norm(w - self.w))
        P = F @ self.P @ F.T + (process_noise(sigma, D, self.r) if measured else np.zeros((3, 3)))
        if measured:
            L = interaction_matrix(xm, np.ones(len(xm))).reshape(-1, 2, 6)
            y = ((x[ok] - x_prev[ok]) / self.dt - L[:, :, 3:] @ T[3:]).reshape(-1)
            S = D @ P @ D.T + self.r * np.eye(len(y))
            G = np.linalg.solve(S, D @ P).T  # Kalman gain P D^T S^-1 (S symmetric)
            w = w + G @ (y - D @ w)
            P = (np.eye(3) - G @ D) @ P
        self.w, self.P = w, 0.5 * (P + P.T)

    def depths(self, x: Array) -> Array | None:
        """``Z_j = 1 / (x-bar_j^T w)`` (m) at the normalized points ``x`` (N, 2); None if one is not > 0."""
        inv = _homogeneous(x) @ self.w
        if not all(z > 0 for z in inv.tolist()):
            return None
        return 1.0 / inv


def process_noise(sigma: float, D: Array, r: float) -> Array:
    r"""The prediction's covariance ``Q`` (3, 3), shaped to what the frame's measurement observes.

    .. math:: \mathbf{Q} = \sigma^2\, \mathbf{B} (\mathbf{B} + \mathbf{I})^{-1}, \qquad
              \mathbf{B} = \sigma^2 \mathbf{D}^T \mathbf{D} / r

    with ``sigma`` the prediction's standard deviation (:data:`PROCESS_SIGMA` times the predicted change, 1/m),
    ``D`` (2N, 3) the measurement matrix (Eq. 4) and ``r`` the measurement variance. Along a direction the
    measurement observes well (information ``>> 1 / sigma^2``) ``Q`` is ``sigma^2``; along one it barely
    observes, ``sigma^4`` times that information, i.e. nearly 0. An isotropic ``sigma^2 I`` inflates the
    covariance there too, and the gain then amplifies the pixel noise into the estimate (a Kalman gain of
    ``~ 1 / d`` for a direction observed with a small ``d``).
    """
    B = (sigma * sigma / r) * (D.T @ D)
    X = np.linalg.solve(B + np.eye(3), B)
    return sigma * sigma * 0.5 * (X + X.T)


def plane_transition(w: Array, T: Array, dt: float) -> Array:
    r"""One Euler step of the plane ``w = n / d`` seen from a camera moving at ``T = (v, omega)`` (module docstring).

    .. math:: \mathbf{w} \leftarrow \mathbf{w} + \Delta t \left(-\boldsymbol{\omega} \times \mathbf{w}
              + \mathbf{w}\, (\mathbf{w}^T \mathbf{v})\right)

    Parameters
    ----------
    w : ndarray, shape (3,) or (M, 3)
        One plane, or M planes (1/m), in the camera frame.
    T : ndarray, shape (6,)
        ``(v, omega)`` (m/s, rad/s).
    dt : float
        Step (s).
    """
    v, om = T[:3], T[3:]
    return w + dt * (-np.cross(om, w) + w * (w @ v)[..., None])


def _homogeneous(x: Array) -> Array:
    """``(x, y, 1)`` rows, shape (N, 2) -> (N, 3) (built from floats: ``column_stack``'s cost is per call)."""
    return np.array([(a, b, 1.0) for a, b in x.tolist()]).reshape(-1, 3)


__all__ = ["INITIAL_SIGMA", "PIXEL_SIGMA", "PROCESS_SIGMA", "PlaneDepthObserver", "plane_transition", "process_noise"]
