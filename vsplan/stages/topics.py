"""Every topic the stages write, in one place: each carries its stage (``/calibrate/...``, ``/plan/...``,
``/servo/...``, ``/analyze/...``), so the logs of one run opened together in Foxglove never share a topic.

One run is one timeline: each stage's messages are stamped ``start + t``, ``start`` being where the previous
stage's log ended (:mod:`vsplan.stages.timeline`).
"""

from __future__ import annotations


def stage_topics(stage: str) -> dict[str, str]:
    """The camera, transform and scene topics of ``stage``: ``{"image": "/servo/camera/image", ...}``."""
    return {
        "image": f"/{stage}/camera/image",
        "calibration": f"/{stage}/camera/calibration",
        "features": f"/{stage}/camera/features",
        "tf": f"/{stage}/tf",
        "scene": f"/{stage}/scene",
    }


CALIBRATE = stage_topics("calibrate")
PLAN = stage_topics("plan")
SERVO = stage_topics("servo")

CALIBRATION_RESULT = "/calibrate/result"

PLAN_INITIAL_IMAGE = "/plan/camera/image"
PLAN_DESIRED_IMAGE = "/plan/camera/desired_image"
PLAN_RESULT = "/plan/result"
PLAN_FEATURES = "/plan/features"
PLAN_STATE = "/plan/state"
PLAN_PATH = "/plan/path"

SERVO_STATE = "/servo/state"
SERVO_OUTCOME = "/servo/outcome"
SERVO_JOINTS = "/servo/joint_states"

ANALYZE_METRICS = "/analyze/metrics"
