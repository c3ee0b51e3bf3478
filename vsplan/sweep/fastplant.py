"""A leaner :class:`~vsplan.servo.projection.ProjectionPlant` for the sweeps' inner loop.

Same model, same results (``tests/test_sweep_trial.py`` checks poses and measurements against
:class:`~vsplan.servo.projection.ProjectionPlant`): only the per-frame cost differs. Profiling a
projection-mode trial showed about half of the closed-loop time in the plant, mostly in
:func:`vsplan.geometry.integrate_twist` building the rotation through ``scipy.spatial.transform``; here the
SE(3) exponential is written out (Rodrigues' formula) and the measurement does the loss test on a scalar
first, building the messages only when a mark is lost.

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from vsplan.camera import InvalidInputError
from vsplan.servo.plant import ActuationResult, Array, Observation
from vsplan.servo.projection import ProjectionPlant

_I3 = np.eye(3)


def se3_exp_step(M: Array, T: Array, dt: float) -> Array:
    """``M @ exp(dt [T])`` for a screw ``T = (v, w)`` in the moving frame (as :func:`vsplan.geometry.integrate_twist`).

    With ``w dt = theta u``: ``R = I + a [w] + b [w]^2``, ``V = I + b [w] + c [w]^2``, ``a = sin(theta) /
    theta``, ``b = (1 - cos theta) / theta^2``, ``c = (theta - sin theta) / theta^3`` (their limits at 0),
    and the step is ``[R | V v dt]``.
    """
    vx, vy, vz, wx, wy, wz = (float(x) * dt for x in T)
    th2 = wx * wx + wy * wy + wz * wz
    if th2 < 1e-16:
        a, b, c = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0, 1.0 / 6.0 - th2 / 120.0
    else:
        th = math.sqrt(th2)
        s, co = math.sin(th), math.cos(th)
        a, b, c = s / th, (1.0 - co) / th2, (th - s) / (th2 * th)
    W = np.array([[0.0, -wz, wy], [wz, 0.0, -wx], [-wy, wx, 0.0]])
    W2 = W @ W
    R = _I3 + a * W + b * W2
    V = _I3 + b * W + c * W2
    out = M.copy()
    Rm = M[:3, :3]
    out[:3, :3] = Rm @ R
    out[:3, 3] = Rm @ (V @ np.array([vx, vy, vz])) + M[:3, 3]
    return out


class FastProjectionPlant(ProjectionPlant):
    """:class:`~vsplan.servo.projection.ProjectionPlant` with a cheaper :meth:`observe` and
    :meth:`apply_camera_twist` (same results; see the module docstring). Same constructor."""

    def observe(self) -> Observation:
        """Exact projections (+ noise); lost marks named as in :meth:`ProjectionPlant.observe`."""
        cP = (self._wP - self._wMc[:3, 3]) @ self._wMc[:3, :3]
        Z = cP[:, 2]
        w, h = self.image_size
        if Z.min() > 0:
            p = cP[:, :2] / Z[:, None] * self._f + self._pp
            m = min(p[:, 0].min(), w - p[:, 0].max(), p[:, 1].min(), h - p[:, 1].max())
            if m >= self.blob_radius_px:
                if self.noise_px > 0:
                    p = p + self.rng.normal(0.0, self.noise_px, size=p.shape)
                return Observation(features=p)
        return super().observe()

    def apply_camera_twist(self, T: ArrayLike) -> ActuationResult:
        """Move for ``dt`` at the screw ``T = (v, w)`` (m/s, rad/s, camera frame)."""
        if self.position_limits is not None:
            return super().apply_camera_twist(T)
        T = np.asarray(T, dtype=float)
        if T.shape != (6,) or not math.isfinite(T.sum()):
            raise InvalidInputError(f"twist must be a finite (6,) vector, got {T!r}")
        self._wMc = se3_exp_step(self._wMc, T, self.dt)
        return ActuationResult()
