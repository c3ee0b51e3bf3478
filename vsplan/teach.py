r"""Teach by showing: the desired image measured at the goal, as a user measures it, and the pose it implies.

A user puts the robot at the goal, lets the camera measure the marks for a while and stores the mean image
as the desired one (:func:`teach_view`); the closed loop then converges to *that* image. The initial image
the planners are given is measured the same way, at rest at the initial pose before the run starts
(:func:`measure_at_rest`). Under noise it is
not the exact projection from the goal: it is seen exactly from the camera :func:`view_pose` computes,
which is what the convergence rule's pose criterion is checked against
(:class:`vsplan.servo.loop.ServoSettings` ``wMc_view``); the pose error to the true goal stays in the record.

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from vsplan._types import Array
from vsplan.errors import InvalidInputError
from vsplan.geometry import inv_pose


@dataclass(frozen=True)
class TaughtView:
    """A desired image measured at the goal.

    Attributes
    ----------
    s_goal : ndarray, shape (N, 2)
        Mean of the frames (px); the first frame itself when every frame is identical (bit for bit).
    noise_px : float
        Pooled sample standard deviation of one frame's coordinates about the mean (px; 0 for identical
        frames): ``sqrt(sum_i |s_i - s_goal|^2 / (2 N (F - 1)))`` over ``F`` frames of ``N`` marks.
    frames : int
        Frames measured.
    """

    s_goal: Array
    noise_px: float
    frames: int


def teach_view(observe: Callable[[], Array], frames: int) -> TaughtView:
    r"""Measure the desired image as the mean of ``frames`` frames taken at rest at the goal.

    .. math:: s^* = \frac{1}{F} \sum_{i=1}^{F} s_i, \qquad
              \hat\sigma^2 = \frac{1}{2N(F-1)} \sum_{i=1}^{F} \lVert s_i - s^* \rVert^2

    The mean's noise is ``sigma / sqrt(F)`` per coordinate. A camera whose first two frames are identical
    (exact projections, a noise-free renderer) has nothing to average: it is measured twice, and its first
    frame is the desired image (so noise-free runs keep the one-frame image exactly).

    Parameters
    ----------
    observe : callable
        ``() -> (N, 2)`` px: one measurement at the goal (the servo's measurement path).
    frames : int
        ``F >= 1``.

    Raises
    ------
    InvalidInputError
        ``frames < 1``, or a frame that is not a finite (N, 2) array of the first frame's shape.
    """
    return _mean_at_rest(observe, frames, "teach_frames", "teach by showing: a frame at the goal")


def _mean_at_rest(observe: Callable[[], Array], frames: int, setting: str, what: str) -> TaughtView:
    """:func:`teach_view`'s measurement; ``setting`` and ``what`` name the frame count and a frame in errors."""
    if int(frames) < 1:
        raise InvalidInputError(f"{setting} must be >= 1, got {frames}")
    first = _frame(observe(), None, what)
    if frames == 1:
        return TaughtView(first, 0.0, 1)
    stack = [first, _frame(observe(), first.shape, what)]
    if np.array_equal(stack[0], stack[1]):
        return TaughtView(first, 0.0, 2)
    stack += [_frame(observe(), first.shape, what) for _ in range(int(frames) - 2)]
    S = np.array(stack)
    mean = S.mean(axis=0)
    dof = S.shape[1] * S.shape[2] * (S.shape[0] - 1)
    return TaughtView(mean, math.sqrt(float(((S - mean) ** 2).sum()) / dof), int(frames))


def _frame(s: Array, shape: tuple[int, ...] | None, what: str) -> Array:
    s = np.array(s, dtype=float)
    if s.ndim != 2 or s.shape[1] != 2 or not np.all(np.isfinite(s)) or (shape is not None and s.shape != shape):
        raise InvalidInputError(f"{what} is not a finite {shape or '(N, 2)'} array (got shape {s.shape}): a mark "
                                "is not measured there")  # fmt: skip
    return s


def measure_at_rest(observe: Callable[[], Array], frames: int) -> Array:
    r"""The initial image the planners are given: the mean of ``frames`` frames at rest at the initial pose.

    .. math:: s_0 = \frac{1}{F} \sum_{i=1}^{F} s_i

    :func:`teach_view` at the initial pose (identical frames measured twice, the first one kept). Why: the
    planned path starts from the homography (planar target, Eq. 5-7) or the pose (known target) of this image,
    and one noisy frame of a small, oblique target puts the noise into the whole plan (the initial image's
    points nearly collinear: a pose behind the camera, a homography with a near-zero singular value); the
    mean's noise is ``sigma / sqrt(F)``.

    Parameters
    ----------
    observe : callable
        ``() -> (N, 2)`` px: one measurement at the initial pose (the servo's measurement path).
    frames : int
        ``F >= 1`` (``servo.initial_frames``).

    Returns
    -------
    ndarray, shape (N, 2)
        px.

    Raises
    ------
    InvalidInputError
        ``frames < 1``, or a frame that is not a finite (N, 2) array of the first frame's shape.
    """
    return _mean_at_rest(observe, frames, "initial_frames", "the initial image: a frame at the initial pose").s_goal


def view_pose(model_points: Array, s_goal: Array, K: Array, gMo: Array) -> Array | None:
    r"""The camera pose ``g\hat{M}_c`` (4, 4), in the goal camera's frame, from which ``s_goal`` is seen best.

    .. math:: {}^g\hat{M}_c = {}^gM_o\,({}^c\hat{M}_o)^{-1}

    with ``cMo-hat`` the true model's pose estimated from ``s_goal`` with the true intrinsics ``K``
    (:func:`vsplan.planning.known.estimate_pose`: IPPE then Levenberg-Marquardt on the reprojection error in
    pixels, the error IBVS regulates). None when the pose cannot be estimated.

    Parameters
    ----------
    model_points : ndarray, shape (N, 3)
        ``oP`` (m).
    s_goal : ndarray, shape (N, 2)
        The measured desired image (px).
    K : ndarray, shape (3, 3)
        True intrinsics (px).
    gMo : ndarray, shape (4, 4)
        True target pose in the goal camera.
    """
    from vsplan.planning.known import estimate_pose

    try:
        cMo = estimate_pose(model_points, s_goal, K, "desired view")
    except InvalidInputError:
        return None
    return np.asarray(gMo, dtype=float) @ inv_pose(cMo)


def view_information(model_points: Array, K: Array, vMo: Array, step: float = 1e-6) -> Array:
    r"""``J^T J`` (6, 6) of the image of the model seen from the view camera ``v``, w.r.t. the camera's pose.

    ``J`` (2N, 6) is ``d s / d(t, u theta)`` (px per m, px per rad) of the exact projections seen from
    ``vMc = [exp([u theta]_x) | t]`` at ``vMc = I``, by central differences of step ``step``. The pose error
    ``e = (t, u theta)`` of a camera near ``v`` moves the image by ``J e``; with pixel noise of standard
    deviation ``sigma_e`` per coordinate the poses whose ``e^T J^T J e / sigma_e^2`` is below a chi-square
    quantile are those the noise cannot tell from ``v`` (:class:`vsplan.servo.loop.ServoSettings`).

    Parameters
    ----------
    model_points : ndarray, shape (N, 3)
        ``oP`` (m).
    K : ndarray, shape (3, 3)
        True intrinsics (px).
    vMo : ndarray, shape (4, 4)
        The target's pose in the view camera.
    step : float
        Finite-difference step (m, rad).
    """
    from vsplan.geometry import make_pose, rotvec_to_matrix, transform_points

    K = np.asarray(K, dtype=float)

    def image(e: Array) -> Array:
        cP = transform_points(inv_pose(make_pose(rotvec_to_matrix(e[3:]), e[:3])) @ vMo, model_points)
        return (cP[:, :2] / cP[:, 2:3] * np.diag(K)[:2] + K[:2, 2]).reshape(-1)

    J = np.empty((2 * len(model_points), 6))
    for i in range(6):
        d = np.zeros(6)
        d[i] = step
        J[:, i] = (image(d) - image(-d)) / (2.0 * step)
    return J.T @ J


__all__ = ["TaughtView", "measure_at_rest", "teach_view", "view_information", "view_pose"]
