"""Square fiducial markers (ArUco and AprilTag families of ``cv2.aruco``): the image, the model, the detector.

A marker of a dictionary with ``b x b`` data bits is a grid of ``b + 2`` modules (bit cells) per side: a
black border one module wide around the bits. :func:`marker_image` draws it
(``cv2.aruco.generateImageMarker``) inside a white quiet zone. Its four features are the corners of the black
border, in ``cv2.aruco``'s order (top-left, top-right, bottom-right, bottom-left of the marker's own image);
:func:`marker_corners` puts them in the object frame so that the marker's image column runs along ``+x_o`` and
its row along ``+y_o`` -- the order and positions of :func:`vsplan.cases.square_target` for a square of the
marker's side. :func:`detect_marker` finds the marker by its id with ``cv2.aruco.ArucoDetector`` (corner
refinement ``CORNER_REFINE_SUBPIX``): the id is the correspondence, no matching step. Every failure names
its cause (:class:`FiducialNotFoundError`).

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from vsplan._types import Array
from vsplan.config import TargetConfig
from vsplan.errors import FiducialNotFoundError, InvalidInputError


@dataclass(frozen=True)
class MarkerSpec:
    """One square fiducial marker.

    Attributes
    ----------
    dictionary : str
        Name of a ``cv2.aruco`` predefined dictionary, e.g. ``"DICT_4X4_50"``, ``"DICT_APRILTAG_36h11"``.
    marker_id : int
        Marker id in the dictionary.
    quiet_zone_modules : float
        Width of the white margin around the black border, in modules.
    """

    dictionary: str = "DICT_4X4_50"
    marker_id: int = 0
    quiet_zone_modules: float = 1.0

    def __post_init__(self) -> None:
        d = aruco_dictionary(self.dictionary)
        n = int(d.bytesList.shape[0])
        if not 0 <= int(self.marker_id) < n:
            raise InvalidInputError(f"marker_id {self.marker_id} is not in {self.dictionary} (ids 0-{n - 1})")
        if not (np.isfinite(self.quiet_zone_modules) and self.quiet_zone_modules > 0):
            raise InvalidInputError(f"quiet_zone_modules must be > 0, got {self.quiet_zone_modules}")

    @classmethod
    def from_config(cls, target: TargetConfig) -> MarkerSpec | None:
        """The marker of a ``[target]`` section (:class:`vsplan.config.TargetConfig`), None for disks."""
        if target.kind != "aruco":
            return None
        return cls(target.dictionary, target.marker_id, target.quiet_zone_modules)

    @property
    def modules(self) -> int:
        """Modules per side of the marker, black border included: ``b + 2``."""
        return int(aruco_dictionary(self.dictionary).markerSize) + 2

    def module_m(self, side_m: float) -> float:
        """Side of one module (m) for a marker of ``side_m`` metres (black border to black border)."""
        return float(side_m) / self.modules

    def quiet_zone_m(self, side_m: float) -> float:
        """Width of the quiet zone (m) for a marker of ``side_m`` metres."""
        return self.quiet_zone_modules * self.module_m(side_m)


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """The ``cv2.aruco`` predefined dictionary called ``name``; :class:`InvalidInputError` names unknown ones."""
    code = getattr(cv2.aruco, str(name), None) if str(name).startswith("DICT_") else None
    if not isinstance(code, int):
        known = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
        raise InvalidInputError(f"unknown cv2.aruco dictionary {name!r}; one of {', '.join(known)}")
    return cv2.aruco.getPredefinedDictionary(code)


def marker_image(spec: MarkerSpec, px_per_module: int = 32) -> NDArray[np.uint8]:
    """The marker with its quiet zone as a grey image, ``px_per_module`` pixels per module.

    The quiet zone is rounded to whole pixels: ``q = round(quiet_zone_modules * px_per_module)`` white
    pixels on each side of ``cv2.aruco.generateImageMarker``'s ``modules * px_per_module`` square.

    Returns
    -------
    ndarray, shape (S, S), uint8
        ``S = modules * px_per_module + 2 q``; 0 black, 255 white.
    """
    p = int(px_per_module)
    if p < 1:
        raise InvalidInputError(f"px_per_module must be >= 1, got {px_per_module}")
    side = spec.modules * p
    marker = cv2.aruco.generateImageMarker(aruco_dictionary(spec.dictionary), int(spec.marker_id), side, borderBits=1)
    q = int(round(spec.quiet_zone_modules * p))
    return cv2.copyMakeBorder(marker, q, q, q, q, cv2.BORDER_CONSTANT, value=255)


def marker_corners(side_m: float) -> Array:
    """The marker's four corners in the object frame (m), shape (4, 3), ``z = 0``, in ``cv2.aruco``'s order.

    ``(-s/2, -s/2), (s/2, -s/2), (s/2, s/2), (-s/2, s/2)``: top-left, top-right, bottom-right, bottom-left of
    the marker's image, whose column runs along ``+x_o`` and row along ``+y_o``.
    """
    s = float(side_m)
    if not (np.isfinite(s) and s > 0):
        raise InvalidInputError(f"marker side must be > 0 m, got {side_m}")
    h = 0.5 * s
    return np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])


def detector_parameters(spec: MarkerSpec | None = None) -> cv2.aruco.DetectorParameters:
    r"""``cv2.aruco`` detector settings: OpenCV's defaults with sub-pixel corner refinement.

    ``cornerRefinementMethod = CORNER_REFINE_SUBPIX`` (``cv2.cornerSubPix`` on each corner, window 5 px,
    stopping at 0.01 px or 50 iterations). The detector groups candidate squares whose corners are on average
    closer than ``minMarkerDistanceRate`` times the smaller perimeter and keeps one; the outline of the white
    plate is such a candidate, its corners ``sqrt(2) q`` modules from the marker's (quiet zone ``q``, perimeter
    ``4 m`` modules), so the rate is set to half that ratio (at OpenCV's 0.125 the plate's outline took the
    marker's place: 4 of 150 rendered views of a 1-module quiet zone not detected, 0 at this rate):

    .. math:: r = \min\left(0.125, \frac{\sqrt{2}\, q}{2 \cdot 4 m}\right)
    """
    p = cv2.aruco.DetectorParameters()
    if spec is not None:
        p.minMarkerDistanceRate = min(0.125, np.sqrt(2.0) * spec.quiet_zone_modules / (8.0 * spec.modules))
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    p.cornerRefinementMinAccuracy = 0.01
    p.cornerRefinementMaxIterations = 50
    return p


class MarkerDetector:
    """Finds one marker by its id: ``cv2.aruco.ArucoDetector`` with :func:`detector_parameters`.

    Parameters
    ----------
    spec : MarkerSpec
    """

    def __init__(self, spec: MarkerSpec) -> None:
        self.spec = spec
        self._detector = cv2.aruco.ArucoDetector(aruco_dictionary(spec.dictionary), detector_parameters(spec))

    def detect(self, image: ArrayLike) -> Array:
        """The marker's four corners in ``image`` (px), shape (4, 2), in the order of :func:`marker_corners`.

        Parameters
        ----------
        image : array_like, shape (H, W) or (H, W, 3), uint8
            Grey or RGB image (pixel centres at integer ``(u, v)``, :mod:`vsplan.camera`).

        Raises
        ------
        FiducialNotFoundError
            No marker of the dictionary (with the number of rejected candidate squares), other ids only,
            or the id more than once.
        InvalidInputError
            Not a 2-D grey or 3-channel uint8 image.
        """
        grey = _grey(image)
        corners, ids, rejected = self._detector.detectMarkers(grey)
        sp = self.spec
        found = [] if ids is None else [int(i) for i in np.asarray(ids).reshape(-1)]
        hits = [k for k, i in enumerate(found) if i == sp.marker_id]
        if not hits:
            if found:
                raise FiducialNotFoundError(
                    f"marker {sp.marker_id} of {sp.dictionary} not detected (ids found: {sorted(found)})"
                )
            raise FiducialNotFoundError(
                f"marker {sp.marker_id} of {sp.dictionary} not detected: no marker of the dictionary "
                f"({len(rejected)} candidate squares rejected)"
            )
        if len(hits) > 1:
            raise FiducialNotFoundError(f"marker {sp.marker_id} of {sp.dictionary} detected {len(hits)} times")
        rough = np.asarray(corners[hits[0]], dtype=float).reshape(4, 2)
        return refine_corners_on_edges(grey, rough, sp.modules)


def _edge_offsets(grey: NDArray[np.uint8], points: Array, normal: Array, h: float, step: float = 0.25) -> Array:
    """Sub-pixel position of a dark-to-bright step along ``normal`` at each of ``points`` (M, 2) px.

    The profile ``f(s)``, ``s in [-h, h]`` (bilinear samples every ``step`` px), goes from the dark level ``lo``
    to the bright ``hi``; for a step at ``s0`` blurred symmetrically the bright fraction of the profile is
    ``(h - s0) / 2h`` whatever the blur (the area method), so ``s0 = h - 2 h mean((f - lo) / (hi - lo))``.
    Returns ``s0`` (M,) px, NaN where the contrast is under 20 grey levels.

    The samples span exactly ``[-h, h]`` (``2 ceil(h / step) + 1`` of them, spacing ``<= step``): a profile
    that stopped short of ``+h`` would count its missing bright end as dark and put every edge outward by the
    shortfall (up to ``step``).
    """
    s = np.linspace(-h, h, 2 * int(np.ceil(h / step - 1e-9)) + 1)
    xy = points[:, None, :] + s[None, :, None] * normal[None, None, :]
    f = cv2.remap(grey.astype(np.float32), xy[..., 0].astype(np.float32), xy[..., 1].astype(np.float32),
                  cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)  # fmt: skip
    k = max(1, len(s) // 6)
    lo, hi = f[:, :k].mean(axis=1), f[:, -k:].mean(axis=1)
    ok = hi - lo >= 20.0
    frac = np.clip((f - lo[:, None]) / np.where(ok, hi - lo, 1.0)[:, None], 0.0, 1.0)
    # trapezoid mean over [-h, h]
    mean = (frac[:, 1:] + frac[:, :-1]).sum(axis=1) * 0.5 * (s[1] - s[0]) / (2.0 * h)
    return np.where(ok, h - 2.0 * h * mean, np.nan)


#: Half-length of an edge's step profile as a fraction of the module's width across that edge, and its cap (px).
PROFILE_MODULE_FRACTION = 0.5
PROFILE_MAX_PX = 3.0
#: Line fits of :func:`refine_corners_on_edges`: the second samples each edge on the first one's line.
REFINE_PASSES = 2


def refine_corners_on_edges(grey: NDArray[np.uint8], corners: Array, modules: int) -> Array:
    """The marker's corners as the intersections of straight lines fitted to its four border edges.

    A corner refined on its own (``cv2.cornerSubPix``) reads a few pixels around it: its error changes with the
    corner's sub-pixel position (0.16 px standard deviation along a slow camera motion of a 113 px marker at
    320x240, measured), so a pose a few mm from the goal could read the goal's image to 0.00 px. Each edge
    instead gives its step position (:func:`_edge_offsets`) at one point per pixel of its middle 80 %, on a
    profile of ``h = min(PROFILE_MAX_PX, PROFILE_MODULE_FRACTION m)`` px either side, ``m`` the width of one
    module *across* the edge (the distance to the opposite edge over ``modules``: on a foreshortened marker the
    border is thinner across its long edges), so that the profile reaches the black border's and the quiet
    zone's plateaus and neither of their far edges; a total least-squares line through the step positions,
    and corner ``k`` is where the lines of edges ``k-1 -> k`` and ``k -> k+1`` cross (a projected straight edge
    stays straight: no lens distortion). :data:`REFINE_PASSES` fits: each after the first samples the
    previous corners' edges, so the profile is centred on the step (the detector's corners can be 0.4 px off).

    Parameters
    ----------
    grey : ndarray, shape (H, W), uint8
    corners : ndarray, shape (4, 2)
        The detector's corners (px), clockwise in the image (``cv2.aruco``'s order).
    modules : int
        Modules per side (black border included).

    Returns
    -------
    ndarray, shape (4, 2)
        Refined corners (px); the detector's where an edge has fewer than 4 usable points.
    """
    out = np.asarray(corners, dtype=float)
    for _ in range(REFINE_PASSES):
        refined = _fit_corners(grey, out, modules)
        if refined is None:
            return out
        out = refined
    return out


def _fit_corners(grey: NDArray[np.uint8], corners: Array, modules: int) -> Array | None:
    """One pass of :func:`refine_corners_on_edges` from ``corners`` (4, 2) px; None where it cannot fit."""
    d = np.roll(corners, -1, axis=0) - corners
    length = np.hypot(d[:, 0], d[:, 1])
    if np.any(length < 8.0):
        return None
    t = d / length[:, None]
    n = np.column_stack([t[:, 1], -t[:, 0]])  # outward for a clockwise quad in image coordinates (y down)
    mid = corners + 0.5 * d
    lines = []
    for k in range(4):
        o = (k + 2) % 4  # the opposite edge: the border's width across edge k is its distance over `modules`
        across = abs(float((mid[k] - corners[o]) @ n[o]))
        h = min(PROFILE_MAX_PX, PROFILE_MODULE_FRACTION * across / modules)
        m = max(4, int(0.8 * length[k]))
        pts = corners[k] + np.outer(np.linspace(0.1, 0.9, m) * length[k], t[k])
        s0 = _edge_offsets(grey, pts, n[k], h)
        ok = np.isfinite(s0)
        if ok.sum() < 4:
            return None
        e = pts[ok] + s0[ok, None] * n[k]
        c = e.mean(axis=0)
        _, _, vt = np.linalg.svd(e - c)
        lines.append((c, vt[0]))
    out = np.empty((4, 2))
    for k in range(4):
        (c1, t1), (c2, t2) = lines[(k - 1) % 4], lines[k]
        A = np.column_stack([t1, -t2])
        if abs(np.linalg.det(A)) < 1e-6:
            return None
        u = np.linalg.solve(A, c2 - c1)
        out[k] = c1 + u[0] * t1
    return out


def detect_marker(image: ArrayLike, spec: MarkerSpec) -> Array:
    """The corners (4, 2) px of ``spec``'s marker in ``image`` (:meth:`MarkerDetector.detect`)."""
    return MarkerDetector(spec).detect(image)


def _grey(image: ArrayLike) -> NDArray[np.uint8]:
    img = np.asarray(image)
    if img.dtype != np.uint8 or not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
        raise InvalidInputError(f"image must be (H, W) or (H, W, 3) uint8, got {img.shape} {img.dtype}")
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


__all__ = [
    "FiducialNotFoundError",
    "MarkerDetector",
    "MarkerSpec",
    "aruco_dictionary",
    "detect_marker",
    "detector_parameters",
    "marker_corners",
    "marker_image",
]
