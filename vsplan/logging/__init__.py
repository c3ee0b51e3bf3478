"""vsplan's MCAP logging layer: schemas, a crash-safe writer, a reader, and a doctor.

Every pipeline stage writes one MCAP file viewable in Foxglove: Foxglove-typed messages (images,
calibration, annotations, transforms, poses, the 3D scene, joint states) built with the Foxglove SDK's own
message types, schemas and protobuf encoding (:mod:`vsplan.logging.foxglove`), vsplan's flat ``vsplan.*``
records as JSON with JSON schemas (:mod:`vsplan.logging.schemas`), zstd chunks flushed at least every
second of simulated time, and a ``vsplan.run`` metadata record (stage, config, seed, version, git commit).
The same messages can be streamed live to Foxglove (:mod:`vsplan.logging.live`).

This package imports neither PyBullet nor anything of planning or control.
"""

from vsplan.errors import LiveViewError, LogError, LogExistsError, SchemaError
from vsplan.logging.doctor import DoctorReport, Issue, RecoverResult, doctor, recover
from vsplan.logging.foxglove import (
    CAMERA_CALIBRATION,
    COMPRESSED_IMAGE,
    FRAME_TRANSFORMS,
    IMAGE_ANNOTATIONS,
    JOINT_STATES,
    POSES_IN_FRAME,
    SCENE_UPDATE,
    camera_calibration_msg,
    compressed_image_msg,
    decode_compressed_image,
    frame_transforms_msg,
    image_annotations_msg,
    joint_states_msg,
    poses_in_frame_msg,
)
from vsplan.logging.live import DEFAULT_PORT, LiveServer, live_view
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
    PLAN_FEATURES,
    PLAN_STATE,
    SERVO_OUTCOME,
    SERVO_STATE,
    define_record_schema,
    get_schema,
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
    "DEFAULT_PORT",
    "FRAME_TRANSFORMS",
    "IMAGE_ANNOTATIONS",
    "JOINT_STATES",
    "PLAN_FEATURES",
    "PLAN_STATE",
    "POSES_IN_FRAME",
    "RUN_METADATA",
    "SCENE_UPDATE",
    "SERVO_OUTCOME",
    "SERVO_STATE",
    "DoctorReport",
    "Issue",
    "LogError",
    "LiveServer",
    "LiveViewError",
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
    "joint_states_msg",
    "live_view",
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
