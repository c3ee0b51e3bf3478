"""Bright-blob detection: threshold, connected components, subpixel intensity-weighted centroids.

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


@dataclass(frozen=True)
class Blob:
    """One connected bright region.

    Attributes
    ----------
    centroid : ndarray, shape (2,)
        Intensity-weighted centroid ``(u, v)`` (px).
    area : int
        Number of pixels above the threshold.
    bbox : tuple of int
        ``(x, y, w, h)`` bounding box of the thresholded pixels (px).
    touches_border : bool
        Whether the region reaches the first/last row or column: the mark may be cut by the image
        border and its centroid biased.
    coverage : float
        Sub-pixel area (px): the grey-level mass of the blob over its contrast (:func:`coverage_area`),
        NaN when not measured (unweighted detection). Unlike ``area`` it does not jump by a row of pixels
        when an edge crosses the threshold.
    """

    centroid: Array
    area: int
    bbox: tuple[int, int, int, int]
    touches_border: bool
    coverage: float = float("nan")

    @property
    def size(self) -> float:
        """The blob's area for comparisons between frames (px): ``coverage`` when measured, else ``area``."""
        return self.coverage if np.isfinite(self.coverage) else float(self.area)


@dataclass(frozen=True)
class BlobDetectorConfig:
    """Settings of :func:`detect_blobs`.

    Attributes
    ----------
    threshold : float or "otsu"
        Grey level (0-255) above which a pixel is bright, or Otsu's threshold of the image.
    min_area : int
        Smallest blob kept (px).
    max_area_fraction : float
        Largest blob kept, as a fraction of the image area (rejects the sky / large bright regions).
    weighted : bool
        Intensity-weighted centroid (weights = grey level minus the local background, over the blob
        dilated by one pixel, so partially covered edge pixels count in proportion); ``False`` gives
        the plain centroid of the thresholded pixels.
    """

    threshold: float | str = "otsu"
    min_area: int = 6
    max_area_fraction: float = 0.05
    weighted: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.threshold, str):
            if self.threshold != "otsu":
                raise InvalidInputError(f"threshold must be a number or 'otsu', got {self.threshold!r}")
        elif not (0.0 <= float(self.threshold) < 255.0):
            raise InvalidInputError(f"threshold must be in [0, 255), got {self.threshold}")
        if self.min_area < 1:
            raise InvalidInputError(f"min_area must be >= 1 px, got {self.min_area}")
        if not (0.0 < self.max_area_fraction <= 1.0):
            raise InvalidInputError(f"max_area_fraction must be in (0, 1], got {self.max_area_fraction}")


def to_gray(image: ArrayLike) -> NDArray[np.uint8]:
    """Grey-level image, shape (H, W), uint8, from an RGB (H, W, 3) or grey (H, W) uint8 image."""
    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise InvalidInputError(f"image must be uint8, got {img.dtype}")
    if img.ndim == 2:
        return img
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    raise InvalidInputError(f"image must be (H, W) or (H, W, 3), got shape {img.shape}")


def coverage_area(weights: Array, contrast: float) -> float:
    """Sub-pixel area (px) of a bright region from its background-subtracted grey levels.

    A pixel a fraction ``c`` covered by a region of contrast ``g`` (grey levels above the background) reads
    ``c g`` in a box-filtered image, so the region's area is

    .. math:: A = \\frac{1}{g} \\sum_i w_i, \\qquad w_i = I_i - I_{background}

    with ``g`` estimated by the brightest pixel (a fully covered one, for a region at least a pixel thick).

    Parameters
    ----------
    weights : ndarray, shape (M,)
        ``w_i >= 0`` over the region and its edge pixels (grey levels).
    contrast : float
        ``g`` (grey levels), > 0.

    Returns
    -------
    float
        ``A`` (px).
    """
    return float(np.sum(weights)) / float(contrast)


def _weighted_centroid(
    gray: NDArray[np.uint8], labels: NDArray[np.int32], k: int, bbox: tuple[int, int, int, int]
) -> tuple[Array, float]:
    """Centroid weighted by (grey - local background) over blob ``k`` dilated by one pixel, and its coverage.

    Returns the centroid ``(u, v)`` (px), shape (2,), and the :func:`coverage_area` (px; NaN if the blob is
    not brighter than its surroundings).
    """
    H, W = gray.shape
    x, y, w, h = bbox
    x0, y0 = max(x - 3, 0), max(y - 3, 0)
    x1, y1 = min(x + w + 3, W), min(y + h + 3, H)
    roi = gray[y0:y1, x0:x1].astype(float)
    mask = (labels[y0:y1, x0:x1] == k).astype(np.uint8)
    kernel = np.ones((3, 3), np.uint8)
    inner = cv2.dilate(mask, kernel) > 0
    ring = (cv2.dilate(mask, kernel, iterations=3) > 0) & ~inner
    background = float(np.median(roi[ring])) if np.any(ring) else 0.0
    wgt = np.where(inner, np.clip(roi - background, 0.0, None), 0.0)
    total = wgt.sum()
    if total <= 0:
        ys, xs = np.nonzero(mask)
        return np.array([xs.mean() + x0, ys.mean() + y0]), float("nan")
    vs, us = np.mgrid[y0:y1, x0:x1]
    centroid = np.array([(wgt * us).sum() / total, (wgt * vs).sum() / total])
    return centroid, coverage_area(wgt, float(wgt.max()))


def detect_blobs(image: ArrayLike, config: BlobDetectorConfig | None = None) -> list[Blob]:
    """Detect bright blobs.

    Parameters
    ----------
    image : array_like, shape (H, W, 3) or (H, W), uint8
    config : BlobDetectorConfig, optional

    Returns
    -------
    list of Blob
        Sorted by decreasing area. Blobs touching the border are kept, flagged.
    """
    cfg = config if config is not None else BlobDetectorConfig()
    gray = to_gray(image)
    H, W = gray.shape
    if cfg.threshold == "otsu":
        _, binary = cv2.threshold(gray, 0, 1, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    else:
        binary = (gray > float(cfg.threshold)).astype(np.uint8)
    n, labels, stats, centroids = cv2.connectedComponentsWithStats(binary, connectivity=8)
    max_area = cfg.max_area_fraction * H * W
    blobs: list[Blob] = []
    for k in range(1, n):
        x, y, w, h, area = (int(v) for v in stats[k])
        if area < cfg.min_area or area > max_area:
            continue
        bbox = (x, y, w, h)
        touches = x == 0 or y == 0 or x + w == W or y + h == H
        coverage = float("nan")
        if cfg.weighted:
            c, coverage = _weighted_centroid(gray, labels, k, bbox)
        else:
            c = np.asarray(centroids[k], dtype=float)
        blobs.append(Blob(centroid=c, area=area, bbox=bbox, touches_border=touches, coverage=coverage))
    blobs.sort(key=lambda b: -b.area)
    return blobs


def blob_centroids(blobs: list[Blob]) -> Array:
    """Stack blob centroids, shape (M, 2) (px)."""
    return np.array([b.centroid for b in blobs], dtype=float).reshape(-1, 2)
