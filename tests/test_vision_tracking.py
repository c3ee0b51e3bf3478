"""Correspondence and tracking on synthetic blobs: assignment, and each lost-feature reason."""

from __future__ import annotations

import numpy as np
import pytest

from vsplan.errors import InvalidInputError
from vsplan.vision.blobs import Blob
from vsplan.vision.mark_tracking import MarkTracker, match_to_reference

REF = np.array([[100.0, 80.0], [220.0, 80.0], [220.0, 180.0], [100.0, 180.0]])


def _blobs(points, area=150, border=()):
    return [
        Blob(centroid=np.asarray(p, float), area=area, bbox=(0, 0, 1, 1), touches_border=i in border)
        for i, p in enumerate(points)
    ]


def _started(order=(2, 0, 3, 1)):
    tr = MarkTracker(4, gate=10.0)
    res = tr.initialize(_blobs(REF[list(order)] + 3.0), REF)
    assert res.lost is None and res.frame == 0
    return tr


def test_assignment_recovers_a_permutation():
    order = [2, 0, 3, 1, 4]
    pts = np.vstack([REF + np.array([4.0, -3.0]), [[400.0, 400.0]]])[order]  # plus a distractor
    idx, dist = match_to_reference(_blobs(pts), REF)
    assert [order[i] for i in idx] == [0, 1, 2, 3]
    assert np.allclose(dist, 5.0)
    idx2, _ = match_to_reference(_blobs(pts), REF, max_distance=4.0)
    assert np.all(idx2 == -1)


def test_tracking_follows_small_motion_in_model_order():
    tr = _started()
    for k in range(1, 6):
        res = tr.update(_blobs((REF + 3.0 + 4.0 * k)[[1, 3, 0, 2]]))
        assert res.lost is None and res.status == ["ok"] * 4
        assert np.allclose(res.features, REF + 3.0 + 4.0 * k)
    # the constant-velocity prediction keeps a fast steady motion (12.7 px/frame) inside a 10 px gate
    static = MarkTracker(4, gate=10.0, constant_velocity=False)
    static.initialize(_blobs(REF + 23.0), REF + 23.0)
    for k in range(1, 4):
        res = tr.update(_blobs(REF + 23.0 + 9.0 * k))
        assert res.lost is None, res.lost
    assert "jumped 12.7 px" in static.update(_blobs(REF + 32.0)).lost


def test_border_blob_is_lost():
    tr = _started()
    res = tr.update(_blobs(REF + 4.0, border=(1,)))
    assert res.status[1] == "border" and np.all(np.isnan(res.features[1]))
    assert res.lost == "mark 1 touches the image border (left the image) [frame 1]"
    assert np.allclose(res.features[[0, 2, 3]], REF[[0, 2, 3]] + 4.0)


def test_missing_blob_is_lost():
    tr = _started()
    res = tr.update(_blobs((REF + 4.0)[[0, 1, 3]]))
    assert res.status == ["ok", "ok", "missing", "ok"]
    assert "mark 2 not detected" in res.lost
    res = tr.update([])
    assert res.status == ["missing"] * 4 and "no blob" in res.lost


def test_merged_marks_are_lost():
    tr = MarkTracker(4, gate=40.0)
    close = REF.copy()
    close[1] = close[0] + [20.0, 0.0]
    tr.initialize(_blobs(close), close)
    merged = np.vstack([0.5 * (close[0] + close[1]), close[2:]])
    res = tr.update([Blob(merged[0], 300, (0, 0, 1, 1), False)] + _blobs(merged[1:]))
    assert res.status[:2] == ["merged", "merged"]
    assert "marks 0 and 1 merged" in res.lost
    # area jump alone (the other track elsewhere): a blob twice the mark's area
    tr2 = _started()
    res2 = tr2.update([Blob(REF[0] + 3.0, 400, (0, 0, 1, 1), False)] + _blobs(REF[1:] + 3.0))
    assert res2.status[0] == "merged" and "area jumped 150 -> 400 px" in res2.lost


def test_jump_beyond_gate_is_lost():
    tr = _started()
    pts = REF + 3.0
    pts[3] += [25.0, 0.0]
    res = tr.update(_blobs(pts))
    assert res.status[3] == "jump" and "mark 3 jumped" in res.lost and "gate 10 px" in res.lost


def test_failed_initialisation_keeps_the_tracker_uninitialised():
    tr = MarkTracker(4)
    res = tr.initialize(_blobs(REF[:3]), REF)
    assert res.lost is not None and "mark" in res.lost and not tr.initialized
    with pytest.raises(RuntimeError):
        tr.update(_blobs(REF))
    with pytest.raises(InvalidInputError):
        tr.initialize(_blobs(REF), REF[:3])
    with pytest.raises(InvalidInputError):
        MarkTracker(0)
