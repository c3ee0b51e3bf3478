"""Correspondence between detected blobs and the target's marks, and frame-to-frame tracking.

- :func:`match_to_reference`: initial matching of blobs to a reference set (projected model points, or
  any estimate of where the marks are) by a minimum-cost assignment
  (``scipy.optimize.linear_sum_assignment``).
- :class:`MarkTracker`: nearest-neighbour tracking from the previous frame with a gating distance,
  and lost-feature detection, each with a reason:

  * a blob touching the image border (the mark is leaving the image; a truncated blob biases the
    centroid, so it is not used);
  * a mark with no blob within the gate while fewer blobs than marks are seen (occluded or left);
  * two marks claiming the same blob, or a blob whose area jumps (marks merged): a mark's blob that fuses
    with another bright region (another mark the tracks do not both claim, clutter, a reflection) gains
    that region's area and its centroid is pulled towards it. The area compared is the blob's sub-pixel
    coverage (:attr:`~vsplan.vision.blobs.Blob.size`), not its count of thresholded pixels: a thin disk's
    count jumps by a row of pixels when an edge crosses the threshold (measured 12 -> 20 px between two
    frames for a 2.2 px thick disk whose coverage stayed 21.3-23.1 px), a fusion adds a whole blob;
  * the nearest blob farther than the gate while enough blobs are seen (a jump).

  A mark that is not measured keeps a predicted position: while at least three marks are measured, the
  affine map that takes their previous positions to their current ones (least squares, exact for three) is
  applied to the missing mark's previous position (between two frames the projective part of the image
  motion is negligible), so a mark hidden for a while is re-acquired when its blob reappears within the
  gate of the prediction (``TrackResult.predicted``).

This module imports neither PyBullet nor MCAP.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment

from vsplan._types import Array
from vsplan.errors import InvalidInputError
from vsplan.vision.blobs import Blob, blob_centroids

#: Per-mark status values of :class:`TrackResult`.
STATUSES = ("ok", "border", "missing", "merged", "jump")


@dataclass
class TrackResult:
    """Features of one frame in the target model's order.

    Attributes
    ----------
    features : ndarray, shape (N, 2)
        Pixel coordinates; NaN for marks not measured this frame.
    lost : str or None
        ``None`` if every mark was measured, else the reasons (``"; "``-joined) and the frame index.
    status : list of str
        Per mark, one of :data:`STATUSES`.
    areas : ndarray, shape (N,)
        Blob areas (px), NaN where not measured.
    frame : int
        Frame index (0 for the initialising frame).
    predicted : ndarray, shape (N, 2) or None
        Where the tracker expects every mark (px): the measurement where there is one, the prediction of
        :class:`MarkTracker` for the others.
    """

    features: Array
    lost: str | None
    status: list[str]
    areas: Array
    frame: int
    predicted: Array | None = None


def match_to_reference(
    blobs: list[Blob], reference: ArrayLike, max_distance: float = np.inf
) -> tuple[NDArray[np.int64], Array]:
    """Assign one blob to each reference point, minimising the sum of squared distances.

    Parameters
    ----------
    blobs : list of Blob
    reference : array_like, shape (N, 2)
        Expected mark positions (px).
    max_distance : float
        Assignments farther than this (px) are refused (``-1``).

    Returns
    -------
    index : ndarray of int, shape (N,)
        Blob index for each mark, ``-1`` if none (fewer blobs than marks, or too far).
    distance : ndarray, shape (N,)
        Distance (px) to the assigned blob, ``inf`` where none.
    """
    ref = np.atleast_2d(np.asarray(reference, dtype=float))
    n = len(ref)
    index = np.full(n, -1, dtype=np.int64)
    dist = np.full(n, np.inf)
    if not blobs:
        return index, dist
    C = blob_centroids(blobs)
    D = np.linalg.norm(ref[:, None, :] - C[None, :, :], axis=2)
    rows, cols = linear_sum_assignment(D**2)
    for r, c in zip(rows, cols, strict=True):
        if D[r, c] <= max_distance:
            index[r] = c
            dist[r] = D[r, c]
    return index, dist


def propagate_affine(src: ArrayLike, dst: ArrayLike, points: ArrayLike) -> Array | None:
    """Apply to ``points`` the affine map that best takes ``src`` to ``dst`` (least squares).

    Parameters
    ----------
    src, dst : array_like, shape (M, 2)
        Corresponding positions (px) in two frames, ``M >= 3``.
    points : array_like, shape (P, 2)
        Positions (px) in the first frame.

    Returns
    -------
    ndarray, shape (P, 2) or None
        ``A [p; 1]`` for each point, or None if the ``src`` points are (nearly) collinear.
    """
    src = np.asarray(src, dtype=float)
    dst = np.asarray(dst, dtype=float)
    pts = np.asarray(points, dtype=float)
    X = np.column_stack((src, np.ones(len(src))))
    if len(src) < 3 or np.linalg.matrix_rank(X, tol=1e-6 * max(1.0, float(np.abs(src).max()))) < 3:
        return None
    A, *_ = np.linalg.lstsq(X, dst, rcond=None)  # (3, 2)
    return np.column_stack((pts, np.ones(len(pts)))) @ A


@dataclass
class MarkTracker:
    """Tracks N marks from frame to frame.

    Parameters
    ----------
    n_marks : int
        N (>= 1).
    gate : float
        Gating distance (px): a mark's blob must lie within ``gate`` of its predicted position.
    init_gate : float
        Largest accepted distance (px) between a reference point and its blob at initialisation.
    area_jump : float
        A blob whose size (:attr:`~vsplan.vision.blobs.Blob.size`: its sub-pixel coverage when measured)
        exceeds ``area_jump`` times the mark's previous size is declared a merge.
    constant_velocity : bool
        Predict with the last image velocity (else: the previous position).
    """

    n_marks: int
    gate: float = 15.0
    init_gate: float = 60.0
    area_jump: float = 1.6
    constant_velocity: bool = True
    _pos: Array | None = field(default=None, init=False, repr=False)
    _vel: Array | None = field(default=None, init=False, repr=False)
    _area: Array | None = field(default=None, init=False, repr=False)
    _extent: Array | None = field(default=None, init=False, repr=False)
    frame: int = field(default=-1, init=False)

    def __post_init__(self) -> None:
        if self.n_marks < 1:
            raise InvalidInputError(f"n_marks must be >= 1, got {self.n_marks}")
        if not (self.gate > 0 and self.init_gate > 0 and self.area_jump > 1):
            raise InvalidInputError("gate, init_gate must be > 0 px and area_jump > 1")

    @property
    def initialized(self) -> bool:
        """Whether :meth:`initialize` succeeded once."""
        return self._pos is not None

    @property
    def positions(self) -> Array | None:
        """Last measured position of each mark, shape (N, 2) (px), or None before initialisation."""
        return None if self._pos is None else self._pos.copy()

    def reset(self) -> None:
        """Forget the tracks (the next frame must go through :meth:`initialize`)."""
        self._pos = self._vel = self._area = self._extent = None
        self.frame = -1

    def windows(self, margin: float = 4.0) -> tuple[Array, Array]:
        """Where to look for each mark in the next frame: predicted positions and window half-sizes.

        The prediction is the one :meth:`update` gates against (constant velocity or the previous position);
        the half-size is ``gate`` plus half the mark's last bounding box plus ``margin``
        (px), so a mark that moved by up to the gate is inside its window with ``margin`` px around it.

        Returns
        -------
        centers : ndarray, shape (N, 2)
            px.
        half_sizes : ndarray, shape (N,)
            px, the same in ``u`` and ``v``.

        Raises
        ------
        RuntimeError
            Before a successful :meth:`initialize`.
        """
        if self._pos is None or self._vel is None or self._extent is None:
            raise RuntimeError("MarkTracker.windows called before a successful initialize")
        pred = self._pos + (self._vel if self.constant_velocity else 0.0)
        return pred, self.gate + 0.5 * self._extent + float(margin)

    def initialize(self, blobs: list[Blob], reference: ArrayLike, notes: dict[int, str] | None = None) -> TrackResult:
        """Match ``blobs`` to ``reference`` (N, 2) px and start the tracks (frame 0).

        The tracks start only if every mark is matched to a blob not touching the border within
        ``init_gate``; otherwise the result is lost and the tracker stays uninitialised. ``notes`` maps a
        mark to the detector's account of why it found nothing there (appended to that mark's reason).
        """
        ref = np.atleast_2d(np.asarray(reference, dtype=float))
        if ref.shape != (self.n_marks, 2) or not np.all(np.isfinite(ref)):
            raise InvalidInputError(f"reference must be ({self.n_marks}, 2) finite px, got {ref.shape}")
        self.frame = 0
        index, dist = match_to_reference(blobs, ref, self.init_gate)
        feats = np.full((self.n_marks, 2), np.nan)
        areas = np.full(self.n_marks, np.nan)
        sizes = np.full(self.n_marks, np.nan)
        extents = np.full(self.n_marks, np.nan)
        status = ["ok"] * self.n_marks
        reasons: list[str] = []
        for i, j in enumerate(index):
            if j < 0:
                status[i] = "missing"
                why = f" ({notes[i]})" if notes and i in notes else ""
                reasons.append(
                    f"mark {i} not detected near its reference ({len(blobs)} blobs for {self.n_marks} marks){why}"
                )
                continue
            b = blobs[j]
            if b.touches_border:
                status[i] = "border"
                reasons.append(f"mark {i} touches the image border (left the image)")
                continue
            feats[i] = b.centroid
            areas[i] = b.area
            sizes[i] = b.size
            extents[i] = max(b.bbox[2], b.bbox[3])
        lost = self._compose(reasons)
        if lost is None:
            self._pos = feats.copy()
            self._vel = np.zeros_like(feats)
            self._area = sizes
            self._extent = extents
        return TrackResult(feats, lost, status, areas, self.frame)

    def update(self, blobs: list[Blob], notes: dict[int, str] | None = None) -> TrackResult:
        """Track the marks into a new frame.

        ``notes`` maps a mark to the detector's account of why its window held no mark
        (:func:`vsplan.vision.marks.detect_marks_tracked`); it is appended to that mark's reason when the
        mark is not measured.
        """
        if self._pos is None or self._vel is None or self._area is None or self._extent is None:
            raise RuntimeError("MarkTracker.update called before a successful initialize")
        self.frame += 1
        N = self.n_marks
        pred = self._pos + (self._vel if self.constant_velocity else 0.0)
        feats = np.full((N, 2), np.nan)
        areas = np.full(N, np.nan)
        sizes = np.full(N, np.nan)
        status = ["ok"] * N
        reasons: list[str] = []
        usable = [b for b in blobs if not b.touches_border]
        if not blobs:
            for i in range(N):
                status[i] = "missing"
            reasons.append(f"no blob detected (0 blobs for {N} marks)")
            reasons.extend(notes[i] for i in sorted(notes or {}))
            return TrackResult(feats, self._compose(reasons), status, areas, self.frame)
        C = blob_centroids(blobs)
        D = np.linalg.norm(pred[:, None, :] - C[None, :, :], axis=2)
        nearest = np.argmin(D, axis=1)
        dmin = D[np.arange(N), nearest]
        claims: dict[int, list[int]] = {}
        for i in range(N):
            if dmin[i] <= self.gate:
                claims.setdefault(int(nearest[i]), []).append(i)
        for i in range(N):
            j = int(nearest[i])
            b = blobs[j]
            if dmin[i] > self.gate:
                if len(usable) < N:
                    status[i] = "missing"
                    reasons.append(
                        f"mark {i} not detected (occluded or left the image: {len(usable)} usable blobs for {N} marks)"
                    )
                else:
                    status[i] = "jump"
                    reasons.append(f"mark {i} jumped {dmin[i]:.1f} px > gate {self.gate:g} px")
                continue
            if len(claims[j]) > 1:
                status[i] = "merged"
                if claims[j][0] == i:
                    others = " and ".join(str(k) for k in claims[j])
                    reasons.append(f"marks {others} merged (one blob claimed by {len(claims[j])} tracks)")
                continue
            if b.touches_border:
                status[i] = "border"
                reasons.append(f"mark {i} touches the image border (left the image)")
                continue
            if b.size > self.area_jump * self._area[i]:
                status[i] = "merged"
                reasons.append(
                    f"mark {i} merged with another blob (area jumped {self._area[i]:.0f} -> {b.size:.0f} px)"
                )
                continue
            feats[i] = b.centroid
            areas[i] = b.area
            sizes[i] = b.size
            self._extent[i] = max(b.bbox[2], b.bbox[3])
        ok = ~np.isnan(feats[:, 0])
        if notes:
            reasons.extend(notes[i] for i in sorted(notes) if i < N and not ok[i])
        self._advance(feats, sizes, ok)
        return TrackResult(feats, self._compose(reasons), status, areas, self.frame, predicted=self._pos.copy())

    def _advance(self, feats: Array, sizes: Array, ok: NDArray[np.bool_]) -> None:
        """Move the tracks to this frame: measured marks to their blobs, the others by the affine motion of the
        measured ones (at least three), else kept in place with zero velocity."""
        assert self._pos is not None and self._vel is not None and self._area is not None
        prev = self._pos.copy()
        self._vel[ok] = feats[ok] - self._pos[ok]
        self._pos[ok] = feats[ok]
        self._area[ok] = sizes[ok]
        miss = ~ok
        if miss.any():
            moved = propagate_affine(prev[ok], feats[ok], prev[miss]) if ok.sum() >= 3 else None
            if moved is None:
                self._vel[miss] = 0.0
            else:
                self._vel[miss] = moved - prev[miss]
                self._pos[miss] = moved

    def _compose(self, reasons: list[str]) -> str | None:
        if not reasons:
            return None
        return "; ".join(reasons) + f" [frame {self.frame}]"
