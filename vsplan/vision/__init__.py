"""Feature extraction: blob detection with subpixel centroids, correspondence and tracking.

Imports neither PyBullet nor MCAP.
"""

from vsplan.vision.blobs import Blob, BlobDetectorConfig, detect_blobs
from vsplan.vision.mark_tracking import MarkTracker, TrackResult, match_to_reference

__all__ = ["Blob", "BlobDetectorConfig", "MarkTracker", "TrackResult", "detect_blobs", "match_to_reference"]
