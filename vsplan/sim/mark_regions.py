"""Where a target's disks are in the image: the pixel boxes the renderer supersamples.

A real camera's pixel integrates the light over its area; TinyRenderer samples one point per pixel. The
box-filtered (supersampled) image is the faithful sensor model, but rendering the whole frame at ``s``
times the density costs ``s^2`` times the render. Only the pixels a disk covers (and the few around them
that the blob detector reads for the local background) change the measured centroids, so
:class:`~vsplan.sim.rendering.Renderer` supersamples only these boxes. The simulator knows its own scene:
the boxes come from the true disk geometry, like a graphics engine deciding where to anti-alias; the
detector still sees only pixels, which inside the boxes are those of the full supersampled frame.

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from vsplan._types import Array
from vsplan.geometry import transform_points
from vsplan.vision.disk_projection import disk_boundary

#: Pixels added around each disk's image: the blob detector weights the blob dilated by 1 px and takes
#: the local background from a ring out to 3 px (:func:`vsplan.vision.blobs.detect_blobs`), plus 1 px for
#: the disk's polygonal outline and rounding.
DEFAULT_MARGIN_PX = 4

#: Boundary points per disk: the 32-gon inscribed in the ellipse is inside it by at most
#: ``a (1 - cos(pi / 32)) = 0.005 a`` (0.2 px for a 40 px semi-axis), well inside the margin.
_BOUNDARY_POINTS = 32


def disk_pixel_boxes(
    cMo: ArrayLike,
    oP: ArrayLike,
    radius: float,
    K: ArrayLike,
    image_size: tuple[int, int],
    margin: int = DEFAULT_MARGIN_PX,
) -> list[tuple[int, int, int, int]]:
    """Pixel boxes ``(x0, y0, x1, y1)`` (half-open, clipped to the image) around each disk's image.

    Each box holds every pixel whose centre is within ``margin`` px of the bounding box of the disk's
    projected outline: for boundary points ``p_k = pi(K, cMo oP_k)``,

    .. math:: x_0 = \\lfloor \\min_k u_k \\rfloor - m, \\qquad x_1 = \\lceil \\max_k u_k \\rceil + m + 1

    (and likewise in ``v``). Disks not entirely in front of the camera, or whose box misses the image, get
    no box (they are rendered at the base density).

    Parameters
    ----------
    cMo : array_like, shape (4, 4)
        Object pose in the camera optical frame (m).
    oP : array_like, shape (N, 3)
        Disk centres in the object frame (m), ``z = 0``.
    radius : float
        Disk radius (m).
    K : array_like, shape (3, 3)
        True intrinsics (px).
    image_size : tuple of int
        ``(W, H)`` (px).
    margin : int
        Pixels added on each side (>= 0).

    Returns
    -------
    list of tuple of int
        At most N boxes, ``0 <= x0 < x1 <= W``, ``0 <= y0 < y1 <= H`` (px).
    """
    cMo = np.asarray(cMo, dtype=float)
    K = np.asarray(K, dtype=float)
    W, H = int(image_size[0]), int(image_size[1])
    m = int(margin)
    boxes: list[tuple[int, int, int, int]] = []
    for centre in np.atleast_2d(np.asarray(oP, dtype=float)):
        cP = transform_points(cMo, disk_boundary(centre, radius, _BOUNDARY_POINTS))
        if np.any(cP[:, 2] <= 0):
            continue
        p: Array = (cP @ K.T)[:, :2] / cP[:, 2:3]
        x0 = max(int(np.floor(p[:, 0].min())) - m, 0)
        y0 = max(int(np.floor(p[:, 1].min())) - m, 0)
        x1 = min(int(np.ceil(p[:, 0].max())) + m + 1, W)
        y1 = min(int(np.ceil(p[:, 1].max())) + m + 1, H)
        if x0 < x1 and y0 < y1:
            boxes.append((x0, y0, x1, y1))
    return boxes
