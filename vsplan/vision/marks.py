"""Per-mark detection of bright disk marks: local thresholds in windows, sub-pixel centroids, named failures.

A mark is a compact region brighter than everything around it (a white disk on a dark plate, whatever lies
behind the plate). Its threshold is therefore chosen in a window around it, as ViSP's ``vpDot2`` does, not
once over the frame: one Otsu threshold over a frame where the dark plate covers a small part of a grey
background puts the background on the bright side, and one threshold cannot serve marks under uneven light.

- :func:`detect_mark_at`: the mark nearest a point, in a window around it. The window's border pixels give
  the local background ``b`` (median), the brightest pixel ``p`` the mark's level, and the mark is the
  connected region above ``b + f (p - b)`` (``f = threshold_fraction``) nearest the point. The region must
  be isolated (not reach the window's edge inside the image: the window grows, then the candidate is
  refused) and its contrast ``p - b`` at least ``min_contrast`` grey levels. The centroid is the
  background-subtracted, grey-level-weighted one of :mod:`vsplan.vision.blobs`, over the region dilated by
  one pixel (sub-pixel, threshold-independent to first order).
- :func:`detect_marks_startup`: every mark in a frame, for the start of tracking. Candidates are the
  connected regions (of the 2 x 2 max-pooled frame) above grey levels every ``level_step`` over the frame's
  range whose peak is at least
  ``min_contrast / 2`` above the level (every mark is such a region at some level, on any background, under
  uneven light); each candidate is then measured by :func:`detect_mark_at` with a window around it, and
  duplicates are merged.
- :func:`detect_marks_tracked`: the marks of a tracked frame, one window per mark around its prediction
  (:meth:`vsplan.vision.mark_tracking.MarkTracker.windows`); a mark not found gets the reason.

Pixel convention of :mod:`vsplan.camera`: pixel ``(row v, column u)`` has its centre at ``(u, v)``.
This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from vsplan._types import Array
from vsplan.errors import InvalidInputError
from vsplan.vision.blobs import Blob, _weighted_centroid, to_gray

#: A window grows by this factor (at most ``_GROW_STEPS`` times) while the mark's region reaches its edge.
_GROW = 2.0
_GROW_STEPS = 3


@dataclass(frozen=True)
class MarkDetectorConfig:
    """Settings of the per-mark detector.

    Attributes
    ----------
    min_contrast : float
        Smallest accepted difference between a mark's brightest pixel and its local background (grey
        levels, 0-255). The default sensor's noise is at most 2.2 grey levels (std, at the white marks'
        level, :mod:`vsplan.sim.sensor`): 20 levels is ~10 std of the brightest pixel's noise, and a
        disk 2 px across on the paper target reaches ~100 levels.
    threshold_fraction : float
        ``f`` of the local threshold ``b + f (p - b)``, in (0, 1).
    min_area : int
        Fewest pixels above the local threshold (px).
    max_area_fraction : float
        Largest region kept, as a fraction of the image area.
    margin_px : int
        Pixels of background kept around a mark's expected extent in its window (>= 3: the centroid's
        background ring reaches 3 px out).
    level_step : float
        Spacing of the grey levels scanned by :func:`detect_marks_startup` (grey levels, at most
        ``min_contrast / 4``: a mark of contrast ``min_contrast`` is then an isolated region, with its peak
        ``min_contrast / 2`` above the level, at one level at least).
    """

    min_contrast: float = 20.0
    threshold_fraction: float = 0.5
    min_area: int = 1
    max_area_fraction: float = 0.05
    margin_px: int = 4
    level_step: float = 5.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.min_contrast) and 0 < self.min_contrast < 255):
            raise InvalidInputError(f"min_contrast must be in (0, 255) grey levels, got {self.min_contrast}")
        if not (0 < self.threshold_fraction < 1):
            raise InvalidInputError(f"threshold_fraction must be in (0, 1), got {self.threshold_fraction}")
        if self.min_area < 1:
            raise InvalidInputError(f"min_area must be >= 1 px, got {self.min_area}")
        if not (0 < self.max_area_fraction <= 1):
            raise InvalidInputError(f"max_area_fraction must be in (0, 1], got {self.max_area_fraction}")
        if self.margin_px < 3:
            raise InvalidInputError(f"margin_px must be >= 3 px, got {self.margin_px}")
        if not (0 < self.level_step <= self.min_contrast / 4):
            raise InvalidInputError(
                f"level_step must be in (0, min_contrast / 4 = {self.min_contrast / 4:g}], got {self.level_step}"
            )


@dataclass(frozen=True)
class MarkSearch:
    """Result of :func:`detect_mark_at`: the blob found, or why none was.

    Attributes
    ----------
    blob : Blob or None
    reason : str
        Empty when ``blob`` is set; else what failed (no contrast, too small, not isolated).
    """

    blob: Blob | None
    reason: str = ""


def _window(center: Array, half: tuple[float, float], shape: tuple[int, int]) -> tuple[int, int, int, int]:
    """Half-open pixel window ``(x0, y0, x1, y1)`` of half-size ``half`` (px) around ``center``, clipped."""
    H, W = shape
    x0 = max(int(np.floor(center[0] - half[0])), 0)
    y0 = max(int(np.floor(center[1] - half[1])), 0)
    x1 = min(int(np.ceil(center[0] + half[0])) + 1, W)
    y1 = min(int(np.ceil(center[1] + half[1])) + 1, H)
    return x0, y0, x1, y1


def _border_pixels(win: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """The pixels on the four edges of a window, shape (M,)."""
    if win.shape[0] < 3 or win.shape[1] < 3:
        return win.reshape(-1)
    return np.concatenate((win[0], win[-1], win[1:-1, 0], win[1:-1, -1]))


def _pick(labels: NDArray[np.int32], stats: NDArray[np.int32], cents: Array, c_local: Array) -> int:
    """The label containing the pixel nearest ``c_local`` (window px), else the nearest centroid's; 0 if none."""
    n = len(stats)
    if n <= 1:
        return 0
    iu, iv = int(round(c_local[0])), int(round(c_local[1]))
    if 0 <= iv < labels.shape[0] and 0 <= iu < labels.shape[1] and labels[iv, iu] > 0:
        return int(labels[iv, iu])
    d = np.linalg.norm(cents[1:] - c_local[None, :], axis=1)
    return int(np.argmin(d)) + 1


def _search_once(
    gray: NDArray[np.uint8], center: Array, box: tuple[int, int, int, int], cfg: MarkDetectorConfig
) -> tuple[Blob | None, str, bool]:
    """One window: ``(blob, reason, grow)``; ``grow`` asks for a larger window (region reaches its edge)."""
    H, W = gray.shape
    x0, y0, x1, y1 = box
    win = gray[y0:y1, x0:x1]
    background = float(np.median(_border_pixels(win)))
    peak = float(win.max())
    contrast = peak - background
    if contrast < cfg.min_contrast:
        return None, f"no bright region (contrast {contrast:.0f} < {cfg.min_contrast:g} grey levels)", False
    thr = background + cfg.threshold_fraction * contrast
    binary = (win > thr).astype(np.uint8)
    n, labels, stats, cents = cv2.connectedComponentsWithStats(binary, connectivity=8)
    k = _pick(labels, stats, np.asarray(cents, dtype=float), np.asarray(center, dtype=float) - (x0, y0))
    if k == 0:
        return None, "no region above the local threshold", False
    bx, by, bw, bh, area = (int(v) for v in stats[k])
    at_left, at_top = bx == 0 and x0 > 0, by == 0 and y0 > 0
    at_right, at_bottom = bx + bw == x1 - x0 and x1 < W, by + bh == y1 - y0 and y1 < H
    if at_left or at_top or at_right or at_bottom:
        return None, "the bright region is not isolated (it reaches the window's edge)", True
    if area < cfg.min_area:
        return None, f"region of {area} px < min_area {cfg.min_area} px", False
    if area > cfg.max_area_fraction * H * W:
        return None, f"region of {area} px larger than {cfg.max_area_fraction:g} of the image", False
    c, coverage = _weighted_centroid(win, labels, k, (bx, by, bw, bh))
    bbox = (bx + x0, by + y0, bw, bh)
    touches = bbox[0] == 0 or bbox[1] == 0 or bbox[0] + bw == W or bbox[1] + bh == H
    blob = Blob(
        centroid=c + np.array([x0, y0], dtype=float), area=area, bbox=bbox, touches_border=touches, coverage=coverage
    )
    return blob, "", False


def detect_mark_at(
    gray: NDArray[np.uint8],
    center: ArrayLike,
    half_size: float | tuple[float, float],
    config: MarkDetectorConfig | None = None,
) -> MarkSearch:
    """The isolated bright region nearest ``center`` in a window around it, with its sub-pixel centroid.

    The local threshold of the window ``w`` (its border pixels ``\\partial w``) is

    .. math:: t = b + f (p - b), \\qquad b = \\operatorname{median}_{\\partial w} I, \\qquad p = \\max_w I

    and the centroid is the grey-level-weighted one of the region dilated by one pixel, weights ``I`` minus
    the median of a ring around the region (:func:`vsplan.vision.blobs._weighted_centroid`). A region that
    reaches the window's edge inside the image is not isolated: the window is enlarged (x2, up to 3 times)
    before the candidate is refused.

    Parameters
    ----------
    gray : ndarray, shape (H, W), uint8
    center : array_like, shape (2,)
        Where the mark is expected ``(u, v)`` (px).
    half_size : float or (float, float)
        Half-size of the window in ``u`` and ``v`` (px, > 0).
    config : MarkDetectorConfig, optional

    Returns
    -------
    MarkSearch
        The blob, or the reason none was accepted.
    """
    cfg = config if config is not None else MarkDetectorConfig()
    c = np.asarray(center, dtype=float).reshape(2)
    half = (float(half_size), float(half_size)) if np.isscalar(half_size) else tuple(map(float, half_size))
    if not (np.all(np.isfinite(c)) and min(half) > 0):
        raise InvalidInputError(f"center must be finite and half_size > 0 px, got {c}, {half_size}")
    H, W = gray.shape
    if not (-half[0] <= c[0] < W + half[0] and -half[1] <= c[1] < H + half[1]):
        return MarkSearch(None, f"expected at ({c[0]:.1f}, {c[1]:.1f}) px, outside the {W}x{H} image")
    reason = ""
    for _ in range(_GROW_STEPS + 1):
        box = _window(c, half, (H, W))
        if box[2] - box[0] < 2 or box[3] - box[1] < 2:
            return MarkSearch(None, "window outside the image")
        blob, reason, grow = _search_once(gray, c, box, cfg)
        if blob is not None:
            return MarkSearch(blob)
        if not grow:
            break
        half = (half[0] * _GROW, half[1] * _GROW)
    w, h = box[2] - box[0], box[3] - box[1]
    return MarkSearch(None, f"{reason} in the {w}x{h} px window at ({c[0]:.1f}, {c[1]:.1f})")


def _same_region(a: Blob, b: Blob) -> bool:
    """Whether two blobs are one region measured twice (same bounding box or centroids within 1 px)."""
    return a.bbox == b.bbox or bool(np.linalg.norm(a.centroid - b.centroid) < 1.0)


def _inside(p: Array, bbox: tuple[int, int, int, int]) -> bool:
    x, y, w, h = bbox
    return bool(x - 0.5 <= p[0] <= x + w - 0.5 and y - 0.5 <= p[1] <= y + h - 0.5)


def startup_levels(gray: NDArray[np.uint8], cfg: MarkDetectorConfig) -> Array:
    """Grey levels scanned at start-up, brightest first: every ``level_step`` from ``max - c/2`` down to
    ``min + c/4`` (``c = min_contrast``); empty when the frame's range is below ``c``."""
    lo, hi = float(gray.min()) + 0.25 * cfg.min_contrast, float(gray.max()) - 0.5 * cfg.min_contrast
    if float(gray.max()) - float(gray.min()) < cfg.min_contrast:
        return np.zeros(0)
    return hi - cfg.level_step * np.arange(int(np.floor((hi - lo) / cfg.level_step)) + 1)


def max_pool2(gray: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """The maximum of each 2 x 2 block, shape (ceil(H/2), ceil(W/2)) (the last row / column padded by edge)."""
    H, W = gray.shape
    g = np.pad(gray, ((0, H % 2), (0, W % 2)), mode="edge")
    return g.reshape(g.shape[0] // 2, 2, g.shape[1] // 2, 2).max(axis=(1, 3))


def _candidates(
    pooled: NDArray[np.uint8], level: float, cfg: MarkDetectorConfig, found: list[Blob], full_area: int
) -> list[tuple[int, int, int, int]]:
    """Full-resolution bounding boxes of the regions above ``level`` that may be marks not found yet.

    Scanned on the 2 x 2 max-pooled frame ``pooled`` (a quarter of the connected-component labelling's cost;
    a mark keeps its peak, marks closer than 2 px fuse here but are told apart by :func:`detect_mark_at` at
    full resolution). Kept: at most ``max_area_fraction`` of the frame, a peak at least ``min_contrast / 2``
    above the level (a flat region cut by a level inside its noise breaks into specks whose peaks are a few
    noise std above it), the centre not inside a mark already found.
    """
    binary = (pooled > level).astype(np.uint8)
    n, labels, stats, cents = cv2.connectedComponentsWithStats(binary, connectivity=8)
    if n <= 1:
        return []
    keep = 4 * stats[1:, cv2.CC_STAT_AREA] <= cfg.max_area_fraction * full_area
    # a region's peak is >= level + c/2 iff it holds a pixel above that: the labels of those pixels
    keep &= np.bincount(labels[pooled > level + 0.5 * cfg.min_contrast], minlength=n)[1:] > 0
    out = []
    for k in np.nonzero(keep)[0] + 1:
        if any(_inside(2.0 * cents[k] + 0.5, b.bbox) for b in found):
            continue
        x, y, w, h = (int(v) for v in stats[k, :4])
        out.append((2 * x, 2 * y, 2 * w, 2 * h))
    return out


def detect_marks_startup(image: ArrayLike, config: MarkDetectorConfig | None = None) -> list[Blob]:
    """Every isolated bright mark in a frame (start of tracking), each measured in its own window.

    Levels are scanned from the brightest down (:func:`startup_levels`); each region above a level that
    may be a mark (:func:`_candidates`) is measured by :func:`detect_mark_at` in a window of its bounding
    box plus ``margin_px``; duplicates are dropped.

    Parameters
    ----------
    image : array_like, shape (H, W, 3) or (H, W), uint8
    config : MarkDetectorConfig, optional

    Returns
    -------
    list of Blob
        Sorted by decreasing area; blobs touching the image border kept, flagged.
    """
    cfg = config if config is not None else MarkDetectorConfig()
    gray = to_gray(image)
    pooled = max_pool2(gray)
    found: list[Blob] = []
    for level in startup_levels(gray, cfg):
        for x, y, w, h in _candidates(pooled, level, cfg, found, gray.size):
            half = (0.5 * w + cfg.margin_px, 0.5 * h + cfg.margin_px)
            res = detect_mark_at(gray, (x + 0.5 * (w - 1), y + 0.5 * (h - 1)), half, cfg)
            if res.blob is not None and not any(_same_region(res.blob, b) for b in found):
                found.append(res.blob)
    found.sort(key=lambda b: -b.area)
    return found


def detect_marks_tracked(
    image: ArrayLike,
    centers: ArrayLike,
    half_sizes: ArrayLike,
    config: MarkDetectorConfig | None = None,
) -> tuple[list[Blob], dict[int, str]]:
    """The marks of a tracked frame: one :func:`detect_mark_at` per mark around its predicted position.

    Parameters
    ----------
    image : array_like, shape (H, W, 3) or (H, W), uint8
    centers : array_like, shape (N, 2)
        Predicted positions (px).
    half_sizes : array_like, shape (N,) or (N, 2)
        Window half-sizes (px).
    config : MarkDetectorConfig, optional

    Returns
    -------
    blobs : list of Blob
        The distinct regions found (two marks' windows finding one region give it once: a merge).
    reasons : dict of int to str
        For each mark whose window held no accepted region, why (``"mark i: ..."``).
    """
    cfg = config if config is not None else MarkDetectorConfig()
    gray = to_gray(image)
    P = np.atleast_2d(np.asarray(centers, dtype=float))
    S = np.asarray(half_sizes, dtype=float)
    S = np.column_stack((S, S)) if S.ndim == 1 else S
    blobs: list[Blob] = []
    reasons: dict[int, str] = {}
    for i, (p, s) in enumerate(zip(P, S, strict=True)):
        res = detect_mark_at(gray, p, (float(s[0]), float(s[1])), cfg)
        if res.blob is None:
            reasons[i] = f"mark {i}: {res.reason}"
        elif not any(_same_region(res.blob, b) for b in blobs):
            blobs.append(res.blob)
    return blobs, reasons


__all__ = [
    "MarkDetectorConfig",
    "MarkSearch",
    "detect_mark_at",
    "detect_marks_startup",
    "detect_marks_tracked",
    "max_pool2",
    "startup_levels",
]
