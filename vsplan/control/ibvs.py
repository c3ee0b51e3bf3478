"""Classical image-based visual servoing (the paper's baseline): ``T = -lambda L-hat^+ (s - s*)``.

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

from collections.abc import Callable
from enum import StrEnum
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from vsplan.camera import interaction_matrix
from vsplan.control.base import (
    REGULATOR_GAIN,
    Array,
    NormalizedCamera,
    check_depths,
    check_features,
    check_positive,
    pinv_full_rank,
)
from vsplan.errors import InvalidInputError


class InteractionModel(StrEnum):
    """Where the interaction matrix ``L-hat`` of classical IBVS is evaluated."""

    #: ``L(s*, Z*)``: constant, computed once (the usual choice, and the one the paper says fails).
    DESIRED = "desired"
    #: ``L(s, Z-hat)`` at the current features (ViSP's ``vpServo::CURRENT``).
    CURRENT = "current"
    #: ``0.5 (L(s, Z-hat) + L(s*, Z*))`` (Malis' "mean" / ViSP's ``MEAN``).
    MEAN = "mean"


class ClassicalIBVS:
    r"""Point-feature IBVS regulating ``s`` to a constant ``s*``.

    ``e = s - s*`` in normalized coordinates (pixels converted with ``K_hat``) and::

        T = -lambda L-hat^+ e,     L(p, Z) of Eq. (4) stacked for the N points

    with ``L-hat`` one of :class:`InteractionModel`.

    **Depth of the current features** (``CURRENT`` and ``MEAN``): point IBVS cannot measure it. If a
    ``current_depth`` callable is given (e.g. the true depths of a simulator,
    :meth:`vsplan.servo.projection.ProjectionPlant.true_depths`, or a pose-based estimate), its value is
    used at every frame; otherwise the desired depths ``Z*`` are used for the current points too, which
    is the common practice with a point target when no depth estimate exists (ViSP's ``vpServo::CURRENT``
    likewise uses whatever depth the user stores in the current feature). The choice is recorded in
    ``info["depth_source"]``. Non-finite or non-positive depth estimates are *not* repaired: they give a
    non-finite twist, which :func:`vsplan.servo.loop.run_servo` reports as ``diverged``.

    Parameters
    ----------
    s_goal : array_like, shape (N, 2)
        Desired image points ``s*`` (px), ``N >= 3``.
    Z_goal : array_like, shape (N,)
        Desired depths ``Z*`` (m) (known target: from the goal pose; planar: ``rho* d*-hat``).
    K_hat : array_like, shape (3, 3)
        Estimated intrinsics (px).
    lam : float
        Gain ``lambda`` (1/s); default :data:`vsplan.control.base.REGULATOR_GAIN` (``servo.gain``'s default).
    interaction : InteractionModel or str
        ``"desired"``, ``"current"`` or ``"mean"``.
    current_depth : callable, optional
        ``current_depth() -> (N,)`` depths (m) of the current points, called once per frame.
    """

    def __init__(
        self,
        s_goal: ArrayLike,
        Z_goal: ArrayLike,
        K_hat: ArrayLike,
        lam: float = REGULATOR_GAIN,
        interaction: InteractionModel | str = InteractionModel.DESIRED,
        current_depth: Callable[[], ArrayLike] | None = None,
    ) -> None:
        self.s_goal = check_features(s_goal, "s_goal")
        n = self.s_goal.shape[0]
        self.Z_goal = check_depths(Z_goal, "Z_goal", (n,))
        self.lam = check_positive(lam, "lam")
        try:
            self.interaction = InteractionModel(interaction)
        except ValueError as exc:
            raise InvalidInputError(f"interaction must be one of {[m.value for m in InteractionModel]}") from exc
        self.current_depth = current_depth
        self._norm = NormalizedCamera(K_hat)
        self.K_hat = self._norm.K_hat
        self.x_goal = self._norm(self.s_goal)
        self._flat_goal = self.x_goal.reshape(-1)
        self.L_goal = interaction_matrix(self.x_goal, self.Z_goal)
        self.L_goal_pinv = pinv_full_rank(self.L_goal)
        self.depth_source = "estimate" if current_depth is not None else "desired"

    def reset(self) -> None:
        """Stateless."""

    def reference_ended(self, k: int) -> bool:
        """A regulator: the reference is constant."""
        return True

    def twist(self, s: Array, k: int) -> tuple[Array, dict[str, Any]]:
        """Camera screw ``T = -lambda L-hat^+ (s - s*)``.

        Parameters
        ----------
        s : ndarray, shape (N, 2)
            Measured points (px).
        k : int
            Control frame (unused: the law is time-invariant).

        Returns
        -------
        T : ndarray, shape (6,)
            ``(v, w)`` in the camera frame (m/s, rad/s).
        info : dict
            ``phase`` ("regulate"), ``error`` (2N,) normalized ``x - x*``, ``lambda``, ``interaction``,
            ``depth_source`` and, for ``current``/``mean``, ``Z_current`` (N,) the depths used.
        """
        x = self._norm(s)
        e = x.reshape(-1) - self._flat_goal
        info: dict[str, Any] = {
            "phase": "regulate",
            "error": e,
            "lambda": self.lam,
            "interaction": self.interaction.value,
        }
        if self.interaction is InteractionModel.DESIRED:
            P = self.L_goal_pinv
        else:
            Z = (
                np.asarray(self.current_depth(), dtype=float).reshape(-1)
                if self.current_depth is not None
                else self.Z_goal
            )
            L = interaction_matrix(x, Z)
            if self.interaction is InteractionModel.MEAN:
                L = 0.5 * (L + self.L_goal)
            if np.all(np.isfinite(L)):
                P = pinv_full_rank(L)
            else:
                P = np.full((6, L.shape[0]), np.nan)
                info["failure"] = "non-finite interaction matrix (current depth estimate)"
            info["depth_source"] = self.depth_source
            info["Z_current"] = Z
        return -self.lam * (P @ e), info
