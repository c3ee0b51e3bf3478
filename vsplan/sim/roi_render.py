"""Render only the region of interest: the windows around the marks, the rest filled with the background.

TinyRenderer's cost grows with the frame's area, but while the marks are tracked the detector reads only
the pixels around them. :func:`mark_windows` gives one pixel box per mark: the disk's projected extent at
the true pose (:func:`vsplan.sim.mark_regions.disk_pixel_boxes`, with the detector's ring) united with the
window the tracker will search around its prediction (``gate`` plus half the mark's extent plus a margin:
a mark that moved by up to the gate since the last frame is inside it). Overlapping boxes are merged
(:func:`merge_boxes`); when they cover more than ``max_fraction`` of the frame the full frame is rendered.

:func:`render_windows` renders each window alone through the off-axis projection of its crop
(:func:`vsplan.sim.rendering.crop_intrinsics`), one sample per pixel, then the supersampled boxes inside it
at their density, exactly as :meth:`vsplan.sim.rendering.Renderer.render` composes the full frame: the
pixels inside the windows are the full frame's, bit for bit (``tests/test_sim_roi_render.py``), and every
other pixel holds the renderer's background. Whoever reads the image outside the windows (a logged frame,
the start-up detection of the marks) must ask for the full frame.

This module imports neither MCAP nor the detector; PyBullet only through the renderer it is given.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vsplan.errors import InvalidInputError
from vsplan.sim.rendering import PixelBox, Renderer

#: Whether the rendered plant renders only the windows around tracked marks (the plant, the pipeline's
#: ``[sim] roi`` and a sweep's ``[rendered] roi``): the detector's pixels are the full frame's, bit for bit on
#: the paper case and the rendered sweep (``tests/test_sim_roi_render.py``).
DEFAULT_ROI = True

#: Largest fraction of the frame the windows may cover before the full frame is rendered instead (one
#: TinyRenderer call over the frame costs less than several over most of it).
DEFAULT_MAX_FRACTION = 0.5


def _overlap(a: PixelBox, b: PixelBox) -> bool:
    """Whether two half-open boxes share a pixel."""
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _even_width(box: PixelBox, width: int) -> PixelBox:
    """``box`` widened by one column (right, else left) when its width is odd and the image allows it.

    TinyRenderer shades an odd-width frame differently (the dark plate of the paper case renders 27 grey
    levels instead of 30 in a 97 px wide crop, measured on 60 random crops: every odd-width crop that held
    the plate differed, even-width ones in at most 2 edge pixels).
    """
    x0, y0, x1, y1 = box
    if (x1 - x0) % 2 == 0:
        return box
    if x1 < width:
        return (x0, y0, x1 + 1, y1)
    return (x0 - 1, y0, x1, y1) if x0 > 0 else box


def merge_boxes(boxes: Sequence[PixelBox], width: int | None = None) -> list[PixelBox]:
    """Replace overlapping boxes by their bounding box until no two overlap (and, given ``width``, each
    box is an even number of pixels wide inside an image that wide).

    Parameters
    ----------
    boxes : sequence of (x0, y0, x1, y1)
        Half-open pixel boxes (px).
    width : int, optional
        Image width (px): widen odd-width boxes (:func:`_even_width`).

    Returns
    -------
    list of (x0, y0, x1, y1)
        Pairwise disjoint boxes whose union holds every input box, sorted.
    """
    out: list[PixelBox] = [(int(b[0]), int(b[1]), int(b[2]), int(b[3])) for b in boxes]
    changed = True
    while changed:
        changed = False
        if width is not None:
            even = [_even_width(b, int(width)) for b in out]
            changed = even != out
            out = even
        for i in range(len(out)):
            j = next((j for j in range(i + 1, len(out)) if _overlap(out[i], out[j])), None)
            if j is not None:
                a, b = out[i], out.pop(j)
                out[i] = (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))
                changed = True
                break
    return sorted(out)


def search_box(center: ArrayLike, half_size: float, image_size: tuple[int, int]) -> PixelBox | None:
    """Pixels within ``half_size`` of ``center`` (px), plus one for rounding, clipped; None if off the image.

    .. math:: x_0 = \\lfloor u - h \\rfloor, \\qquad x_1 = \\lceil u + h \\rceil + 1
    """
    c = np.asarray(center, dtype=float).reshape(2)
    if not np.all(np.isfinite(c)):
        return None
    W, H = int(image_size[0]), int(image_size[1])
    h = float(half_size)
    x0, y0 = max(int(np.floor(c[0] - h)), 0), max(int(np.floor(c[1] - h)), 0)
    x1, y1 = min(int(np.ceil(c[0] + h)) + 1, W), min(int(np.ceil(c[1] + h)) + 1, H)
    return (x0, y0, x1, y1) if x0 < x1 and y0 < y1 else None


def mark_windows(
    disk_boxes: Sequence[PixelBox],
    centers: ArrayLike | None,
    half_sizes: ArrayLike | None,
    image_size: tuple[int, int],
    max_fraction: float = DEFAULT_MAX_FRACTION,
    pad_px: int = 0,
) -> list[PixelBox] | None:
    """The windows to render while the marks are tracked, or None for the full frame.

    Each disk's box at the true pose (its projected outline plus the detector's ring) is kept; each
    tracked mark ``i`` adds the box the detector searches, the pixels within ``h_i`` of its prediction
    ``p_i`` (:func:`search_box`; the plant's ``h_i = g + e_i / 2 + m``: the gate, half the mark's extent, a
    margin). Every box grows by ``pad_px`` (the reach of a filter applied to the image before detection),
    then they are merged and made an even number of pixels wide (:func:`merge_boxes`):

    .. math:: \\mathcal{W} = \\operatorname{merge}\\Big(\\bigcup_i B_i \\cup S(p_i, h_i)\\Big)

    Parameters
    ----------
    disk_boxes : sequence of (x0, y0, x1, y1)
        The disks' boxes at the true pose, one per mark in the image (px).
    centers : array_like, shape (N, 2), optional
        Where the detector looks for each mark (px; NaN rows skipped); None: the disk boxes only.
    half_sizes : array_like, shape (N,), optional
        The search boxes' half-sizes (px, >= 0); required with ``centers``.
    image_size : tuple of int
        ``(W, H)`` (px).
    max_fraction : float
        The windows' largest share of the frame, in (0, 1].
    pad_px : int
        Pixels added around every box (>= 0).

    Returns
    -------
    list of (x0, y0, x1, y1) or None
        Disjoint half-open boxes inside the image; None when they would cover more than ``max_fraction``.
    """
    if not (0.0 < max_fraction <= 1.0):
        raise InvalidInputError(f"max_fraction must be in (0, 1], got {max_fraction}")
    W, H = int(image_size[0]), int(image_size[1])
    boxes = [(int(b[0]), int(b[1]), int(b[2]), int(b[3])) for b in disk_boxes]
    if centers is not None:
        P = np.atleast_2d(np.asarray(centers, dtype=float))
        h = np.broadcast_to(np.asarray(half_sizes, dtype=float), (len(P),))
        if np.any(h < 0):
            raise InvalidInputError(f"half_sizes must be >= 0 px, got {h}")
        boxes += [b for b in (search_box(p, hi, image_size) for p, hi in zip(P, h, strict=True)) if b is not None]
    if pad_px < 0:
        raise InvalidInputError(f"pad_px must be >= 0, got {pad_px}")
    d = int(pad_px)
    boxes = [(max(b[0] - d, 0), max(b[1] - d, 0), min(b[2] + d, W), min(b[3] + d, H)) for b in boxes]
    merged = merge_boxes(boxes, W)
    if sum((b[2] - b[0]) * (b[3] - b[1]) for b in merged) > max_fraction * W * H:
        return None
    return merged


def _intersect(a: PixelBox, b: PixelBox) -> PixelBox | None:
    box = (max(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), min(a[3], b[3]))
    return box if box[0] < box[2] and box[1] < box[3] else None


def render_windows(
    renderer: Renderer,
    wMc: ArrayLike,
    windows: Sequence[PixelBox],
    regions: Sequence[PixelBox] | None = None,
) -> NDArray[np.uint8]:
    """The frame :meth:`Renderer.render(wMc, regions) <vsplan.sim.rendering.Renderer.render>` gives, inside
    ``windows`` only; every other pixel is the renderer's background.

    Each window is rendered once at one sample per pixel, then each supersampled region inside a window
    at ``s x s`` samples per pixel (box-filtered), the same crops in the same order as the full frame's:

    .. math:: I_{roi}(u, v) = I(u, v) \\; \\text{inside the windows}, \\qquad b \\; \\text{elsewhere}

    A region that straddles a window's edge (not one of :func:`mark_windows`', which hold the disks'
    boxes) is rendered over its intersections with the windows, whose samples may differ in edge pixels.

    Parameters
    ----------
    renderer : Renderer
        Must have a background colour (``background`` not None).
    wMc : array_like, shape (4, 4)
        Pose of the camera optical frame in the world (m).
    windows : sequence of (x0, y0, x1, y1)
        Disjoint half-open boxes inside the image (px), even widths (:func:`merge_boxes`).
    regions : sequence of (x0, y0, x1, y1), optional
        The boxes supersampled in the full frame (px); None with ``supersample > 1``: the whole frame is.

    Returns
    -------
    ndarray, shape (H, W, 3), uint8
    """
    if renderer.background is None:
        raise InvalidInputError("render_windows needs a renderer with a background colour")
    W, H = renderer.intrinsics.image_size
    rgb = renderer.background_frame()
    view = renderer.view_matrix(wMc)
    s = renderer.supersample
    whole = s > 1 and regions is None  # the full frame is supersampled everywhere
    for win in windows:
        x0, y0, x1, y1 = win
        if not (0 <= x0 < x1 <= W and 0 <= y0 < y1 <= H):
            raise InvalidInputError(f"window {tuple(win)} is not inside the {W}x{H} image")
        rgb[y0:y1, x0:x1] = renderer.render_crop(view, win, s if whole else 1)
    for reg in regions if s > 1 and regions is not None else ():
        inside = [b for b in (_intersect(win, reg) for win in windows) if b is not None]
        for box in [tuple(reg)] if tuple(reg) in inside else inside:
            rgb[box[1] : box[3], box[0] : box[2]] = renderer.render_crop(view, box, s)  # type: ignore[arg-type]
    return rgb


__all__ = ["DEFAULT_MAX_FRACTION", "DEFAULT_ROI", "mark_windows", "merge_boxes", "render_windows", "search_box"]
