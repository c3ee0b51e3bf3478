"""Pinhole camera rendering with PyBullet's TinyRenderer.

The OpenGL projection matrix is built from the intrinsics (``fx, fy, u0, v0``, off-centre principal
point included) so that a rendered point lands where :func:`vsplan.camera.project_points` puts it, with
the convention of :mod:`vsplan.camera`: pixel centres at integer coordinates, ``u`` right, ``v`` down.

The conversion between the camera *optical* frame (z forward, x right, y down) and the OpenGL camera
frame (looking down -z, y up) lives in :func:`optical_to_opengl` and nowhere else.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import pybullet
from numpy.typing import ArrayLike, NDArray
from pybullet_utils.bullet_client import BulletClient

from vsplan._types import Array
from vsplan.camera import Intrinsics
from vsplan.errors import InvalidInputError
from vsplan.geometry import check_rigid, inv_pose

#: Default anti-aliasing factor of the rendered pipeline (:class:`vsplan.sim.bullet_plant.BulletPlant`, the sweeps'
#: ``[rendered] supersample``): each pixel of a mark is the mean of 2 x 2 samples (centroid error
#: ~0.03 px instead of ~0.10 px for one sample per pixel, ``tests/test_sim_supersampling.py``).
DEFAULT_SUPERSAMPLE = 2

#: A half-open pixel box ``(x0, y0, x1, y1)`` (px).
PixelBox = tuple[int, int, int, int]

#: Rotation taking OpenGL camera coordinates to optical ones, ``cR_gl``: x kept, y and z flipped.
_C_R_GL = np.diag([1.0, -1.0, -1.0])


def optical_to_opengl(wMc: ArrayLike) -> Array:
    """Pose of the OpenGL camera frame in the world, ``wM_gl``, from the optical camera pose ``wMc``.

    The one place where the optical (z forward, x right, y down) and OpenGL (-z forward, x right, y up)
    camera frames meet: ``wM_gl = wMc @ [diag(1, -1, -1) | 0]``.

    Parameters
    ----------
    wMc : array_like, shape (4, 4)
        Pose of the camera optical frame in the world (m).

    Returns
    -------
    ndarray, shape (4, 4)
    """
    wMc = check_rigid(wMc, "wMc")
    cM_gl = np.eye(4)
    cM_gl[:3, :3] = _C_R_GL
    return wMc @ cM_gl


def opengl_view_matrix(wMc: ArrayLike) -> Array:
    """OpenGL view matrix ``glM_w`` (world -> OpenGL eye coordinates), shape (4, 4), row-major."""
    return inv_pose(optical_to_opengl(wMc))


def opengl_projection_matrix(intrinsics: Intrinsics, near: float, far: float) -> Array:
    """OpenGL projection matrix (row-major, shape (4, 4)) reproducing the pinhole model of ``intrinsics``.

    With OpenGL eye coordinates ``(X, -Y, -Z)`` of an optical-frame point ``(X, Y, Z)`` and window
    coordinates ``x_w = (x_ndc + 1) W / 2``, ``y_w = (y_ndc + 1) H / 2`` (y up), TinyRenderer as
    returned by ``getCameraImage`` samples image column ``i`` at ``x_w = i`` and image row ``r``
    (counted from the top) at ``y_w = H - 1 - r`` (measured: with the textbook half-pixel centres the
    rendered disks came out shifted by (+0.5, -0.5) px). The pixel ``(u, v) = (i, r)`` then equals
    ``(fx X / Z + u0, fy Y / Z + v0)`` (pixel centres at integers, as in :mod:`vsplan.camera`) when::

        P = [[2 fx / W, 0,        1 - 2 u0 / W,          0],
             [0,        2 fy / H, 2 (v0 + 1) / H - 1,    0],
             [0,        0,        -(f + n) / (f - n),    -2 f n / (f - n)],
             [0,        0,        -1,                    0]]

    The signs of the principal-point terms and the sub-pixel offsets are checked by rendering disks
    with off-centre principal points (``tests/test_sim_rendering.py``: mean error < 0.04 px).

    Parameters
    ----------
    intrinsics : Intrinsics
        ``fx, fy, u0, v0`` (px) and the image size (px).
    near, far : float
        Clipping distances along the optical axis (m), ``0 < near < far``.

    Returns
    -------
    ndarray, shape (4, 4)
    """
    if not (np.isfinite(near) and np.isfinite(far) and 0.0 < near < far):
        raise InvalidInputError(f"clipping planes must satisfy 0 < near < far, got near={near}, far={far}")
    W, H = intrinsics.image_size
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * intrinsics.fx / W
    P[0, 2] = 1.0 - 2.0 * intrinsics.u0 / W
    P[1, 1] = 2.0 * intrinsics.fy / H
    P[1, 2] = 2.0 * (intrinsics.v0 + 1.0) / H - 1.0
    P[2, 2] = -(far + near) / (far - near)
    P[2, 3] = -2.0 * far * near / (far - near)
    P[3, 2] = -1.0
    return P


def supersampled_intrinsics(intrinsics: Intrinsics, factor: int) -> Intrinsics:
    """Intrinsics of an image ``factor`` times larger whose ``factor x factor`` blocks average to ``intrinsics``.

    Low-resolution pixel ``u`` is the centre of high-resolution pixels ``factor u .. factor u + factor - 1``,
    so ``u_hi = factor u + (factor - 1) / 2``: ``fx_hi = factor fx``, ``u0_hi = factor u0 + (factor - 1) / 2``.
    """
    s = int(factor)
    if s == 1:
        return intrinsics
    off = 0.5 * (s - 1)
    return Intrinsics(
        intrinsics.fx * s,
        intrinsics.fy * s,
        intrinsics.u0 * s + off,
        intrinsics.v0 * s + off,
        intrinsics.width * s,
        intrinsics.height * s,
    )


def crop_intrinsics(intrinsics: Intrinsics, x0: int, y0: int, x1: int, y1: int) -> Intrinsics:
    """Intrinsics of the crop ``[x0, x1) x [y0, y1)`` (px) of an image: same focal lengths, shifted principal point.

    Pixel ``(u, v)`` of the full image is pixel ``(u - x0, v - y0)`` of the crop, so
    ``u0_crop = u0 - x0``, ``v0_crop = v0 - y0`` and the size is ``(x1 - x0, y1 - y0)``; rendered through
    :func:`opengl_projection_matrix`, this is an off-axis (asymmetric) frustum.
    """
    return Intrinsics(intrinsics.fx, intrinsics.fy, intrinsics.u0 - x0, intrinsics.v0 - y0, x1 - x0, y1 - y0)


def _column_major(M: Array) -> list[float]:
    """Flatten a row-major 4x4 matrix in the column-major order PyBullet (OpenGL) expects."""
    return [float(x) for x in np.asarray(M, dtype=float).T.reshape(16)]


@dataclass(frozen=True)
class Lighting:
    """TinyRenderer lighting (directional light, no shadows).

    Attributes
    ----------
    direction : tuple of float
        Direction *towards* the light in the world frame (unit-free, normalised by PyBullet).
    ambient, diffuse, specular : float
        Phong coefficients. The defaults make a white face that is fronto-parallel to the light
        render at full intensity and keep the intensity of flat faces uniform (no specular spot).
    """

    direction: tuple[float, float, float] = (0.0, 0.0, 1.0)
    ambient: float = 0.7
    diffuse: float = 0.5
    specular: float = 0.0


class Renderer:
    """RGB renderer of a :class:`~vsplan.sim.world.SimWorld` through a pinhole camera.

    Parameters
    ----------
    client : BulletClient
        The simulation's client (``SimWorld.client``).
    intrinsics : Intrinsics
        True camera intrinsics (px) and image size.
    near, far : float
        Clipping distances (m).
    lighting : Lighting, optional
    supersample : int
        Render at ``supersample`` times the resolution and average ``supersample x supersample``
        blocks (anti-aliased edges): the whole frame (``supersample^2`` times the render cost) or only
        the boxes passed to :meth:`render`. 1 = off.
    background : tuple of int or None
        RGB (0-255) given to pixels no geometry covers (depth buffer at the far value), instead of
        TinyRenderer's white. A uniform dark background stands for an infinite table at a fraction of
        the cost: TinyRenderer's cost grows with the covered screen area (measured at 320x240: ~4 ms
        per frame for the paper target alone, ~18 ms with a table quad filling the view).
        ``None`` keeps the renderer's white.
    """

    def __init__(
        self,
        client: BulletClient,
        intrinsics: Intrinsics,
        near: float = 0.02,
        far: float = 50.0,
        lighting: Lighting | None = None,
        supersample: int = 1,
        background: tuple[int, int, int] | None = (64, 64, 64),
    ) -> None:
        if int(supersample) < 1:
            raise InvalidInputError(f"supersample must be >= 1, got {supersample}")
        self.client = client
        self.intrinsics = intrinsics
        self.near = float(near)
        self.far = float(far)
        self.lighting = lighting if lighting is not None else Lighting()
        self.supersample = int(supersample)
        if background is not None:
            bg = np.asarray(background)
            if bg.shape != (3,) or np.any(bg < 0) or np.any(bg > 255):
                raise InvalidInputError(f"background must be an RGB triple in 0-255, got {background!r}")
            self.background: NDArray[np.uint8] | None = bg.astype(np.uint8)
        else:
            self.background = None
        self._render_intrinsics = supersampled_intrinsics(intrinsics, self.supersample)
        self._proj = _column_major(opengl_projection_matrix(self._render_intrinsics, self.near, self.far))
        self._proj_base = _column_major(opengl_projection_matrix(intrinsics, self.near, self.far))
        self._background_frame: NDArray[np.uint8] | None = None

    def render(self, wMc: ArrayLike, regions: Sequence[PixelBox] | None = None) -> NDArray[np.uint8]:
        """Render the RGB image seen from the optical camera pose ``wMc``.

        With ``supersample = s > 1`` each output pixel is the mean of the ``s x s`` samples of its area
        (a box filter, the integral of the light over the pixel to ``O(1/s)``):

        .. math:: I(u, v) = \\frac{1}{s^2} \\sum_{a, b = 0}^{s - 1} I_s(s u + a, s v + b)

        over the whole frame (``regions=None``), or only inside ``regions`` (the rest sampled once per
        pixel): each box is rendered alone at ``s`` times the density through the off-axis projection of
        the crop (:func:`crop_intrinsics`), so its pixels equal those of the full supersampled frame, at a
        cost that grows with the boxes' area instead of the frame's.

        Parameters
        ----------
        wMc : array_like, shape (4, 4)
            Pose of the camera optical frame in the world (m).
        regions : sequence of (x0, y0, x1, y1), optional
            Half-open pixel boxes inside the image (px) to supersample
            (:func:`vsplan.sim.mark_regions.disk_pixel_boxes`); ignored when ``supersample = 1``.

        Returns
        -------
        ndarray, shape (H, W, 3), uint8
            Row 0 is the top of the image (``v = 0``).
        """
        view = self.view_matrix(wMc)
        s = self.supersample
        if s == 1 or regions is None:
            return self._render_view(view, self._render_intrinsics, self._proj, s)
        rgb = self._render_view(view, self.intrinsics, self._proj_base, 1)
        W, H = self.intrinsics.image_size
        for x0, y0, x1, y1 in regions:
            if not (0 <= x0 < x1 <= W and 0 <= y0 < y1 <= H):
                raise InvalidInputError(f"region {(x0, y0, x1, y1)} is not inside the {W}x{H} image")
            rgb[y0:y1, x0:x1] = self.render_crop(view, (x0, y0, x1, y1), s)
        return rgb

    def background_frame(self) -> NDArray[np.uint8]:
        """A new (H, W, 3) uint8 frame of the background colour (a copy of a cached one: filling a frame by
        broadcasting the RGB triple costs ~7.5 ms at 640x480, the copy ~0.02 ms).

        Raises
        ------
        InvalidInputError
            If the renderer has no background colour.
        """
        if self.background is None:
            raise InvalidInputError("the renderer has no background colour (background=None)")
        if self._background_frame is None:
            W, H = self.intrinsics.image_size
            self._background_frame = np.empty((H, W, 3), dtype=np.uint8)
            self._background_frame[:] = self.background
        return self._background_frame.copy()

    def view_matrix(self, wMc: ArrayLike) -> list[float]:
        """The OpenGL view matrix of the optical pose ``wMc`` (4, 4) in PyBullet's column-major list."""
        return _column_major(opengl_view_matrix(wMc))

    def render_crop(self, view: list[float], box: PixelBox, s: int) -> NDArray[np.uint8]:
        """The pixels ``box = (x0, y0, x1, y1)`` of the frame, ``s x s`` samples each, shape (y1-y0, x1-x0, 3).

        One TinyRenderer call through the off-axis projection of the crop (:func:`crop_intrinsics`, then
        :func:`supersampled_intrinsics`): the samples are those of the full frame at that density.
        """
        x0, y0, x1, y1 = box
        crop = supersampled_intrinsics(crop_intrinsics(self.intrinsics, x0, y0, x1, y1), s)
        proj = _column_major(opengl_projection_matrix(crop, self.near, self.far))
        return self._render_view(view, crop, proj, s)

    def _render_view(self, view: list[float], intrinsics: Intrinsics, proj: list[float], s: int) -> NDArray[np.uint8]:
        """One TinyRenderer call at ``intrinsics``' size, background filled, ``s x s`` blocks averaged."""
        W, H = intrinsics.image_size
        light = self.lighting
        out = self.client.getCameraImage(
            W,
            H,
            viewMatrix=view,
            projectionMatrix=proj,
            lightDirection=list(light.direction),
            lightColor=[1.0, 1.0, 1.0],
            lightAmbientCoeff=light.ambient,
            lightDiffuseCoeff=light.diffuse,
            lightSpecularCoeff=light.specular,
            shadow=0,
            renderer=pybullet.ER_TINY_RENDERER,
            flags=pybullet.ER_NO_SEGMENTATION_MASK,
        )
        rgb = np.array(np.asarray(out[2], dtype=np.uint8).reshape(H, W, 4)[:, :, :3])
        if self.background is not None:
            empty = np.asarray(out[3], dtype=np.float32).reshape(H, W) >= 1.0
            np.copyto(rgb, self.background, where=empty[:, :, None])
        if s > 1:
            # OpenCV's area average: for an integer factor, the block mean rounded half up (equal to
            # (sum + s^2 / 2) // s^2 for s <= 3; within one grey level at s = 4, measured)
            rgb = cv2.resize(rgb, (W // s, H // s), interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(rgb)
