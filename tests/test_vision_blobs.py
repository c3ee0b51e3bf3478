"""Blob detection on synthetic images (no simulator): subpixel centroids, filtering, border flag."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vsplan.errors import InvalidInputError
from vsplan.vision.blobs import BlobDetectorConfig, blob_centroids, detect_blobs

SHIFT = 8  # cv2 drawing with 8 fractional bits


def _draw(centres, radii, size=(240, 320), bg=30, fg=230, aa=True):
    img = np.full(size, bg, np.uint8)
    for (u, v), r in zip(centres, radii, strict=True):
        cv2.circle(
            img,
            (round(u * 2**SHIFT), round(v * 2**SHIFT)),
            round(r * 2**SHIFT),
            int(fg),
            -1,
            cv2.LINE_AA if aa else cv2.LINE_8,
            SHIFT,
        )
    return img


def test_weighted_centroids_are_subpixel_on_antialiased_disks():
    rng = np.random.default_rng(0)
    centres = np.column_stack([rng.uniform(30, 290, 12), rng.uniform(30, 210, 12)])
    centres = centres[np.argsort(centres[:, 0])]
    # keep them apart
    centres = np.array([c for i, c in enumerate(centres) if all(np.linalg.norm(c - d) > 25 for d in centres[:i])])
    img = _draw(centres, [6.5] * len(centres))
    blobs = detect_blobs(np.dstack([img] * 3))
    assert len(blobs) == len(centres)
    found = blob_centroids(blobs)
    d = np.linalg.norm(found[:, None] - centres[None], axis=2).min(axis=0)
    # cv2's anti-aliasing is approximate; 0.05 px is far below the 0.5 px a pixel-level method gives
    assert d.max() < 0.05, d
    plain = blob_centroids(detect_blobs(img, BlobDetectorConfig(weighted=False)))
    d_plain = np.linalg.norm(plain[:, None] - centres[None], axis=2).min(axis=0)
    assert d.mean() < d_plain.mean()  # weighting the anti-aliased edge pixels helps


def test_area_filter_and_border_flag():
    img = _draw([(100.3, 100.7), (5.0, 120.0)], [8.0, 10.0], aa=False)
    img[200:202, 200] = 230  # a 2-pixel speck
    img[0:120, 250:320] = 230  # a large bright region (> 5 % of the image) at the border
    blobs = detect_blobs(img, BlobDetectorConfig(threshold=128.0, min_area=6))
    assert len(blobs) == 2
    by_u = sorted(blobs, key=lambda b: b.centroid[0])
    assert by_u[0].touches_border and not by_u[1].touches_border
    assert by_u[1].area == pytest.approx(np.pi * 8.0**2, rel=0.1)


def test_otsu_and_fixed_threshold_agree_on_a_bimodal_image():
    img = _draw([(60.2, 80.9), (200.6, 150.1)], [9.0, 12.0])
    a = blob_centroids(detect_blobs(img))
    b = blob_centroids(detect_blobs(img, BlobDetectorConfig(threshold=130.0)))
    assert np.allclose(a, b, atol=0.02)


def test_bad_detector_inputs():
    with pytest.raises(InvalidInputError):
        BlobDetectorConfig(threshold="triangle")
    with pytest.raises(InvalidInputError):
        BlobDetectorConfig(threshold=300.0)
    with pytest.raises(InvalidInputError):
        BlobDetectorConfig(min_area=0)
    with pytest.raises(InvalidInputError):
        detect_blobs(np.zeros((10, 10), np.float32))
    with pytest.raises(InvalidInputError):
        detect_blobs(np.zeros((10, 10, 4), np.uint8))
