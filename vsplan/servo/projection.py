"""A rendering-free plant: a free-flying camera, exact projections of the target model, optional noise.

Used by the fast tests and the Monte-Carlo sweeps; it implements :class:`vsplan.plant.Plant`, so
:func:`vsplan.servo.loop.run_servo` drives it exactly like the PyBullet plant. Also: a reference
generator (straight line in ``Upsilon``, projected through the model) to build planned-like image
trajectories without the planner.

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from vsplan.camera import Intrinsics, image_margin, validate_image_size, validate_K
from vsplan.cases import PlanningCase
from vsplan.errors import InvalidInputError
from vsplan.geometry import (
    check_rigid,
    inv_pose,
    make_pose,
    matrix_to_rotvec,
    rotvec_to_matrix,
    transform_points,
)
from vsplan.plant import ActuationResult, Array, Observation

#: The (empty) joint state of a free-flying camera, shared by every ActuationResult (read-only).
_NO_JOINTS = np.zeros(0)
_NO_JOINTS.flags.writeable = False


class ProjectionPlant:
    """Free-flying camera observing a static point target by exact pinhole projection.

    * Motion: ``wMc <- wMc exp(dt [T])`` (:func:`vsplan.geometry.integrate_twist`, exact for a constant
      screw over the period; per frame its compiled counterpart :func:`vsplan.servo._kernels.integrate_twist`,
      bit for bit).
    * Measurement: ``s = project(cMo oP; K)`` plus i.i.d. Gaussian noise of standard deviation
      ``noise_px`` on every coordinate, drawn from ``rng``.
    * Loss: a mark is lost when its depth is ``<= 0`` or the distance of its exact projection to the
      image border is ``< blob_radius_px`` (with the default 0: when it leaves the image);
      :attr:`Observation.lost` then names every lost mark, and its features are NaN where ``Z <= 0``.
    * Optional ``position_limits``: a box on the camera position in the world (a Cartesian robot's joint
      range); a step that leaves it is clamped to the box and reported in ``ActuationResult.joint_limit``.

    The camera has no joints: ``ActuationResult.joint_positions/velocities`` are empty.

    Parameters
    ----------
    model_points : array_like, shape (N, 3)
        Target points ``oP`` in the target frame (m).
    wMo : array_like, shape (4, 4)
        Target pose in the world.
    K : Intrinsics or array_like, shape (3, 3)
        *True* intrinsics (px). With an :class:`~vsplan.camera.Intrinsics`, ``image_size`` is taken from it.
    wMc0 : array_like, shape (4, 4)
        Initial camera pose in the world.
    image_size : (int, int), optional
        ``(width, height)`` px; required when ``K`` is a matrix.
    dt : float
        Control period (s).
    noise_px : float
        Standard deviation of the pixel noise (px); 0 for exact measurements.
    rng : numpy.random.Generator, optional
        Required when ``noise_px > 0`` (pass a seeded one for reproducible runs).
    blob_radius_px : float
        Loss margin (px), >= 0.
    position_limits : (array_like (3,), array_like (3,)), optional
        Lower and upper bounds of the camera position in the world (m).
    """

    def __init__(
        self,
        model_points: ArrayLike,
        wMo: ArrayLike,
        K: Intrinsics | ArrayLike,
        wMc0: ArrayLike,
        image_size: tuple[int, int] | None = None,
        dt: float = 1.0 / 25.0,
        noise_px: float = 0.0,
        rng: np.random.Generator | None = None,
        blob_radius_px: float = 0.0,
        position_limits: tuple[ArrayLike, ArrayLike] | None = None,
    ) -> None:
        if isinstance(K, Intrinsics):
            self.K = K.K
            self.image_size = K.image_size
        else:
            self.K = validate_K(K).copy()
            if image_size is None:
                raise InvalidInputError("image_size is required when K is a matrix")
            self.image_size = validate_image_size(image_size)
        if image_size is not None and isinstance(K, Intrinsics):
            if validate_image_size(image_size) != self.image_size:
                raise InvalidInputError(f"image_size {image_size} disagrees with intrinsics {self.image_size}")
        oP = np.asarray(model_points, dtype=float)
        if oP.ndim != 2 or oP.shape[1] != 3 or oP.shape[0] < 1 or not np.all(np.isfinite(oP)):
            raise InvalidInputError(f"model_points must be a finite (N, 3) array, got shape {oP.shape}")
        self.model_points = oP
        self._wMo = check_rigid(wMo, "wMo").copy()
        self._wP = np.ascontiguousarray(transform_points(self._wMo, oP))
        self._wMc = np.ascontiguousarray(check_rigid(wMc0, "wMc0"), dtype=float).copy()  # moved in place
        from vsplan.servo import _kernels  # numba: imported with the first plant

        self._project, self._integrate = _kernels.project_marks, _kernels.integrate_twist
        self.dt = float(dt)
        if not np.isfinite(self.dt) or self.dt <= 0:
            raise InvalidInputError(f"dt must be > 0, got {dt}")
        self.noise_px = float(noise_px)
        if not np.isfinite(self.noise_px) or self.noise_px < 0:
            raise InvalidInputError(f"noise_px must be >= 0, got {noise_px}")
        if self.noise_px > 0 and rng is None:
            raise InvalidInputError("noise_px > 0 needs a numpy Generator (rng)")
        self.rng = rng
        self.blob_radius_px = float(blob_radius_px)
        if not np.isfinite(self.blob_radius_px) or self.blob_radius_px < 0:
            raise InvalidInputError(f"blob_radius_px must be >= 0, got {blob_radius_px}")
        if position_limits is None:
            self.position_limits: tuple[Array, Array] | None = None
        else:
            lo = np.asarray(position_limits[0], dtype=float).reshape(3)
            hi = np.asarray(position_limits[1], dtype=float).reshape(3)
            if not np.all(lo < hi):
                raise InvalidInputError(f"position_limits: need lower < upper, got {lo} and {hi}")
            self.position_limits = (lo, hi)
        f = self.K
        self._f = np.array([f[0, 0], f[1, 1]])
        self._pp = np.array([f[0, 2], f[1, 2]])
        self._fl, self._ppl = tuple(self._f.tolist()), tuple(self._pp.tolist())

    @classmethod
    def from_case(cls, case: PlanningCase, **kwargs: Any) -> ProjectionPlant:
        """Plant for a :class:`vsplan.cases.PlanningCase`: the world is the goal camera frame.

        ``wMo = case.gMo``, the camera starts at ``case.gMi`` (so the goal pose is the identity), with the
        case's true intrinsics; ``kwargs`` go to the constructor (``dt``, ``noise_px``, ``rng``, ...).
        """
        return cls(case.model_points, case.gMo, case.intrinsics, case.gMi, **kwargs)

    # --- Plant protocol -------------------------------------------------------------------------------

    def _camera_points(self) -> Array:
        """Target points in the camera frame, shape (N, 3): ``cP = wRc^T (wP - wtc)``."""
        return (self._wP - self._wMc[:3, 3]) @ self._wMc[:3, :3]

    def observe(self) -> Observation:
        """Exact projections (+ noise) at the current pose; marks lost as described in the class docstring.

        The common case (every mark in front and inside) is projected and tested by the compiled
        :func:`vsplan.servo._kernels.project_marks` (the same arithmetic); the messages of lost marks are built
        only when one is lost.
        """
        w, h = self.image_size
        # the common frame compiled (vsplan.servo._kernels.project_marks: the same divide, multiply, add per
        # coordinate as the array expression below, and image_margin's test, every mark in front and
        # blob_radius_px inside)
        (fx, fy), (u0, v0) = self._fl, self._ppl
        cP = self._camera_points()
        p = np.empty((cP.shape[0], 2))
        if self._project(cP, fx, fy, u0, v0, self.blob_radius_px, float(w), float(h), p):
            if self.noise_px > 0:
                p = p + self.rng.normal(0.0, self.noise_px, size=p.shape)
            return Observation(features=p)
        Z = cP[:, 2]
        front = Z > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            p = cP[:, :2] / Z[:, None] * self._f + self._pp
        p[~front] = np.nan
        margin = image_margin(p, (w, h))
        lost = None
        bad_depth = np.flatnonzero(~front)
        bad_margin = np.flatnonzero(front & (margin < self.blob_radius_px))
        if bad_depth.size or bad_margin.size:
            parts = [f"mark {j} behind the camera (Z = {Z[j]:.3f} m)" for j in bad_depth]
            parts += [
                f"mark {j} left the image (margin {margin[j]:.1f} px < {self.blob_radius_px:g} px)" for j in bad_margin
            ]
            lost = "; ".join(parts)
        if self.noise_px > 0:
            p = p + self.rng.normal(0.0, self.noise_px, size=p.shape)
        return Observation(features=p, lost=lost)

    def apply_camera_twist(self, T: ArrayLike) -> ActuationResult:
        """Move for ``dt`` at the screw ``T = (v, w)`` (m/s, rad/s, camera frame).

        Raises
        ------
        InvalidInputError
            If ``T`` is not a finite (6,) vector (the loop checks before calling).
        """
        T = np.ascontiguousarray(T, dtype=float)
        # vsplan.servo._kernels.integrate_twist: vsplan.geometry.integrate_twist_rows compiled, in place
        if T.shape != (6,) or not self._integrate(self._wMc, T, self.dt):
            raise InvalidInputError(f"twist must be a finite (6,) vector, got {T!r}")
        if self.position_limits is None:
            return ActuationResult(_NO_JOINTS, _NO_JOINTS)
        limit = None
        lo, hi = self.position_limits
        t = self._wMc[:3, 3]
        for i, axis in enumerate("xyz"):
            if t[i] < lo[i]:
                limit = f"camera {axis} at lower limit {lo[i]:.3f} m"
            elif t[i] > hi[i]:
                limit = f"camera {axis} at upper limit {hi[i]:.3f} m"
            if limit is not None:
                break
        self._wMc[:3, 3] = np.clip(t, lo, hi)
        return ActuationResult(joint_limit=limit)

    def camera_pose(self) -> Array:
        """Ground-truth ``wMc``, shape (4, 4) (a copy)."""
        return self._wMc.copy()

    def target_pose(self) -> Array:
        """Ground-truth ``wMo``, shape (4, 4) (a copy)."""
        return self._wMo.copy()

    def move_target(self, oMo: ArrayLike) -> None:
        """Move the target by ``oMo'`` (4, 4), expressed in its own frame: ``wMo <- wMo oMo'``."""
        self._wMo = self._wMo @ check_rigid(oMo, "oMo")
        self._wP = np.ascontiguousarray(transform_points(self._wMo, self.model_points))

    def compiled_inputs(self) -> tuple[Array, Array, Array] | None:
        """What a compiled closed loop (:func:`vsplan.servo._kernels.tracking_frames`) needs to run this plant's
        frames as :meth:`observe` and :meth:`apply_camera_twist` do: the marks ``wP`` (N, 3) m, the camera pose
        ``wMc`` (4, 4) (the plant's own buffer, moved in place) and ``(fx, fy, u0, v0, blob_radius_px, w, h, dt)``
        (8,); None with noise or position limits (drawn and clamped here only)."""
        if self.noise_px > 0 or self.position_limits is not None:
            return None
        w, h = self.image_size
        (fx, fy), (u0, v0) = self._fl, self._ppl
        return self._wP, self._wMc, np.array([fx, fy, u0, v0, self.blob_radius_px, float(w), float(h), self.dt])

    # --- extras ---------------------------------------------------------------------------------------

    def true_depths(self) -> Array:
        """True depths ``Z_j`` (m) of the marks in the current camera, shape (N,)."""
        return self._camera_points()[:, 2].copy()

    def set_camera_pose(self, wMc: ArrayLike) -> None:
        """Teleport the camera (for sweeps that reuse one plant)."""
        self._wMc = np.ascontiguousarray(check_rigid(wMc, "wMc"), dtype=float).copy()


def project_model(wMc: ArrayLike, wMo: ArrayLike, model_points: ArrayLike, K: ArrayLike) -> tuple[Array, Array]:
    """Exact pixels (N, 2) and depths (N,) (m) of the model points seen from ``wMc``."""
    cP = transform_points(inv_pose(wMc) @ np.asarray(wMo, dtype=float), model_points)
    Z = cP[:, 2]
    K = np.asarray(K, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        p = np.column_stack((K[0, 0] * cP[:, 0] / Z + K[0, 2], K[1, 1] * cP[:, 1] / Z + K[1, 2]))
    return p, Z


def straight_line_reference(
    model_points: ArrayLike,
    wMo: ArrayLike,
    K: ArrayLike,
    wMc_start: ArrayLike,
    wMc_goal: ArrayLike,
    steps: int,
    profile: str = "linear",
) -> tuple[Array, Array, Array]:
    """Image trajectories of a camera moving on a straight line in ``Upsilon = [gtc, u theta(gRc)]``.

    ``Upsilon_k = (1 - sigma_k) Upsilon_start`` (``Upsilon_goal = 0``), which is the attractive-only path of
    Eq. (1)-(2) (the plan without repulsion), sampled by ``sigma_k``; each pose is projected through the
    model (sec. 2, "2D trajectories"). For tests and benchmarks that need a planned-like reference without
    running the planner.

    Parameters
    ----------
    model_points : array_like, shape (N, 3)
    wMo : array_like, shape (4, 4)
    K : array_like, shape (3, 3)
        Intrinsics used for the projection (px).
    wMc_start, wMc_goal : array_like, shape (4, 4)
    steps : int
        Number of samples (>= 2), including both ends.
    profile : {"linear", "smooth"}
        ``sigma_k = k / (steps - 1)`` (constant speed), or the quintic ``10 s^3 - 15 s^4 + 6 s^5``
        (zero velocity and acceleration at both ends).

    Returns
    -------
    s_star : ndarray, shape (steps, N, 2)
        Pixels.
    Z_star : ndarray, shape (steps, N)
        Depths (m).
    wMc : ndarray, shape (steps, 4, 4)
        The camera poses.
    """
    if steps < 2:
        raise InvalidInputError(f"steps must be >= 2, got {steps}")
    s = np.linspace(0.0, 1.0, int(steps))
    if profile == "smooth":
        s = s**3 * (10.0 - 15.0 * s + 6.0 * s * s)
    elif profile != "linear":
        raise InvalidInputError(f"profile must be 'linear' or 'smooth', got {profile!r}")
    wMg = check_rigid(wMc_goal, "wMc_goal")
    gMc0 = inv_pose(wMg) @ check_rigid(wMc_start, "wMc_start")
    t0, tu0 = gMc0[:3, 3], matrix_to_rotvec(gMc0[:3, :3])
    out_s, out_Z, out_M = [], [], []
    for sig in s:
        wMc = wMg @ make_pose(rotvec_to_matrix((1.0 - sig) * tu0), (1.0 - sig) * t0)
        p, Z = project_model(wMc, wMo, model_points, K)
        out_s.append(p)
        out_Z.append(Z)
        out_M.append(wMc)
    return np.array(out_s), np.array(out_Z), np.array(out_M)
