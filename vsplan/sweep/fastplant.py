"""A leaner :class:`~vsplan.servo.projection.ProjectionPlant` for the sweeps' inner loop.

Same model, same results (``tests/test_sweep_trial.py`` checks poses and measurements against
:class:`~vsplan.servo.projection.ProjectionPlant`): only the per-frame cost differs. The measurement does
the loss test on a scalar first, building the messages only when a mark is lost.

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from vsplan.errors import InvalidInputError
from vsplan.geometry import integrate_twist
from vsplan.plant import ActuationResult, Observation
from vsplan.servo.projection import ProjectionPlant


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
        self._wMc = integrate_twist(self._wMc, T, self.dt)
        return ActuationResult()
