"""Photograph-like test images made independently of the planner: a marker warped by a homography."""

from __future__ import annotations

import cv2
import numpy as np

from vsplan.vision.fiducials import MarkerSpec, marker_image


def photo_like(spec: MarkerSpec, H: np.ndarray, size: tuple[int, int], seed: int = 0, px: int = 40) -> np.ndarray:
    """A marker warped by the homography ``H`` (marker-image px of ``px`` per module -> image px) onto a
    gradient and textured background, with Gaussian blur (sigma 0.8 px) and noise (sigma 3 grey levels)."""
    rng = np.random.default_rng(seed)
    W, Hh = size
    yy, xx = np.mgrid[0:Hh, 0:W]
    bg = 60.0 + 80.0 * xx / W + 30.0 * np.sin(yy / 17.0) + rng.normal(0.0, 12.0, (Hh, W))
    bg = cv2.GaussianBlur(bg, (0, 0), 2.0)
    mk = marker_image(spec, px).astype(np.float32)
    warped = cv2.warpPerspective(mk, H, (W, Hh), flags=cv2.INTER_AREA, borderValue=-1.0)
    mask = cv2.warpPerspective(np.ones_like(mk), H, (W, Hh), flags=cv2.INTER_LINEAR, borderValue=0.0)
    img = mask * (30.0 + 0.8 * np.clip(warped, 0, 255)) + (1.0 - mask) * bg
    img = cv2.GaussianBlur(img, (0, 0), 0.8) + rng.normal(0.0, 3.0, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def exact_marker(
    spec: MarkerSpec, corners_px: np.ndarray, size: tuple[int, int], S: int = 16, px: int = 40
) -> np.ndarray:
    """The marker with its black border's corners at ``corners_px`` (4, 2) on a grey (60) background, each pixel
    the mean of ``S x S`` samples of the sharp warped marker (the box filter of a pixel's area, as the
    renderer's supersampling, without blur or noise)."""
    up = np.array([[S, 0.0, 0.5 * (S - 1)], [0.0, S, 0.5 * (S - 1)], [0.0, 0.0, 1.0]])  # image px -> sample px
    H = up @ marker_to_image_homography(spec, corners_px, px)
    W, Hh = size
    big = cv2.warpPerspective(marker_image(spec, px).astype(np.float32), H, (W * S, Hh * S),
                              flags=cv2.INTER_LINEAR, borderValue=60.0)  # fmt: skip
    return np.clip(np.rint(cv2.resize(big, size, interpolation=cv2.INTER_AREA)), 0, 255).astype(np.uint8)


def marker_to_image_homography(spec: MarkerSpec, corners_px: np.ndarray, px: int = 40) -> np.ndarray:
    """The homography taking :func:`marker_image` pixels (``px`` per module) to put its black border's
    corners at ``corners_px`` (4, 2) (pixel centres at integers: the border's corners are at ``q - 0.5``)."""
    q = round(spec.quiet_zone_modules * px)
    a, b = q - 0.5, q + spec.modules * px - 0.5
    src = np.array([[a, a], [b, a], [b, b], [a, b]], dtype=np.float32)
    return cv2.getPerspectiveTransform(src, np.asarray(corners_px, dtype=np.float32))
