"""vsplan's MCAP logging layer: schemas, a crash-safe writer, a reader, and a doctor.

Every pipeline stage writes one MCAP file viewable in Foxglove: JSON messages with JSON-schema
schemas (Foxglove well-known ones for images, calibration, annotations, transforms and poses, and
flat ``vsplan.*`` records), zstd chunks flushed at least every second of simulated time, and a
``vsplan.run`` metadata record (stage, config, seed, version, git commit).

This package imports neither PyBullet nor anything of planning or control.
"""

from vsplan.logging.doctor import DoctorReport, Issue, RecoverResult, doctor, recover
from vsplan.logging.errors import LogError, LogExistsError
from vsplan.logging.reader import (
    McapLog,
    flatten_messages,
    read_mcap,
    read_metadata,
    require_stage,
    stage_of,
    topic_frame,
)
from vsplan.logging.schemas import (
    CALIBRATION,
    CAMERA_CALIBRATION,
    COMPRESSED_IMAGE,
    FRAME_TRANSFORMS,
    IMAGE_ANNOTATIONS,
    PLAN_FEATURES,
    PLAN_STATE,
    POSES_IN_FRAME,
    SERVO_OUTCOME,
    SERVO_STATE,
    SchemaError,
    camera_calibration_msg,
    compressed_image_msg,
    decode_compressed_image,
    define_record_schema,
    frame_transforms_msg,
    get_schema,
    image_annotations_msg,
    poses_in_frame_msg,
    record_fields_from_example,
    record_msg,
    time_msg,
    time_ns,
)
from vsplan.logging.writer import (
    ABORT_METADATA,
    RUN_METADATA,
    McapLogWriter,
    git_commit,
    partial_path,
    run_metadata,
)

__all__ = [
    "ABORT_METADATA",
    "CALIBRATION",
    "CAMERA_CALIBRATION",
    "COMPRESSED_IMAGE",
    "FRAME_TRANSFORMS",
    "IMAGE_ANNOTATIONS",
    "PLAN_FEATURES",
    "PLAN_STATE",
    "POSES_IN_FRAME",
    "RUN_METADATA",
    "SERVO_OUTCOME",
    "SERVO_STATE",
    "DoctorReport",
    "Issue",
    "LogError",
    "LogExistsError",
    "McapLog",
    "McapLogWriter",
    "RecoverResult",
    "SchemaError",
    "camera_calibration_msg",
    "compressed_image_msg",
    "decode_compressed_image",
    "define_record_schema",
    "doctor",
    "flatten_messages",
    "frame_transforms_msg",
    "get_schema",
    "git_commit",
    "image_annotations_msg",
    "partial_path",
    "poses_in_frame_msg",
    "read_mcap",
    "read_metadata",
    "record_fields_from_example",
    "record_msg",
    "recover",
    "require_stage",
    "run_metadata",
    "stage_of",
    "time_msg",
    "time_ns",
    "topic_frame",
]
