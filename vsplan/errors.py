"""The named errors of vsplan, in one hierarchy (and nothing else: this module imports nothing of vsplan).

::

    VsplanError
      InvalidInputError (ValueError)        input data vsplan refuses; the message names the argument
        PointBehindCameraError              a point that must be seen has Z <= 0
        PointOutsideImageError              a point that must be seen is outside the image
        NotRigidError                       a matrix that should be a rigid transform is not one
        PlanningError                       a planner cannot start from its inputs
          DegenerateGeometryError           collinear points, no pose / homography, ...
            CameraBehindPlaneError          the initial camera behind the target plane (det H <= 0)
        CalibrationError                    the calibration procedure cannot estimate K or eMc
        InvalidTargetError                  marks that cannot make a target (collinear, overlapping)
        UnreachablePoseError                a camera pose outside the robot's workspace
        URDFError                           a URDF that cannot be read as a serial chain
        TargetNotVisibleError               a captured image does not show every mark
          FiducialNotFoundError             a fiducial marker not found in an image (the cause named)
        StageInputError                     a stage's input (previous log, scene, config) is unusable
          OutputExistsError                 a stage would overwrite its output without --force
          SceneConfigError                  the config's scene cannot be built or seen
      ConfigError (ValueError)              a configuration file or value; names the file and the field
        ScenarioDrawError                   a sweep's distributions never keep the target in view
        ScenarioFileError                   a sweep's scenario file cannot be used (file, column, row)
      LogError                              an MCAP log that cannot be used; names the file
        SchemaError (ValueError)            unknown / conflicting schema, message that does not fit it
      RecordError (ValueError)              an MCAP record that cannot be parsed or checked
      LogExistsError (FileExistsError)      refusing to replace an existing file without --force
      LiveViewError (RuntimeError)          the live Foxglove server cannot start
      SweepTrialError (RuntimeError)        a sweep trial that cannot start (recorded as its outcome)
        ViewError                           the initial or desired image cannot be measured
        UnreachableScenarioError            the rendered robot cannot reach the goal or initial pose

Every module raises them from here; import them from :mod:`vsplan.errors`.
"""

from __future__ import annotations

from pathlib import Path


class VsplanError(Exception):
    """Base of every error vsplan raises on purpose."""


class InvalidInputError(VsplanError, ValueError):
    """Input data that vsplan refuses: the message says which argument and what is wrong."""


class PointBehindCameraError(InvalidInputError):
    """A point that must be seen has a non-positive depth in the camera frame."""


class PointOutsideImageError(InvalidInputError):
    """A point that must be seen lies outside the image (or on its border)."""


class NotRigidError(InvalidInputError):
    """A matrix that should be a rigid transform (rotation + translation) is not one."""


class PlanningError(InvalidInputError):
    """A planner cannot start from its inputs (a plan that runs and fails has a status instead)."""


class DegenerateGeometryError(PlanningError):
    """Geometry from which no estimate can be made (collinear points, camera behind the target plane, ...)."""


class CameraBehindPlaneError(DegenerateGeometryError):
    """The current (initial) camera is behind the target plane: ``det H <= 0`` (Eq. 7).

    ``det H = 1 - n*^T gtc / d*`` is positive exactly when the camera is on the goal camera's side of the
    plane. ``cv2.decomposeHomographyMat`` assumes ``det H > 0``; given ``det H < 0`` it silently decomposes
    ``-H`` and no candidate is the true motion. A one-sided target cannot be seen from behind.
    """


class CalibrationError(InvalidInputError):
    """The calibration procedure cannot estimate the intrinsics or the hand-eye transform."""


class InvalidTargetError(InvalidInputError):
    """Marks that cannot make a target (fewer than 4, collinear, overlapping)."""


class UnreachablePoseError(InvalidInputError):
    """A camera pose outside the robot's workspace (inverse kinematics does not reach it)."""


class URDFError(InvalidInputError):
    """A URDF file that cannot be read as a serial chain (the message names the file and the element)."""


class TargetNotVisibleError(InvalidInputError):
    """A captured initial or desired image does not show every mark (the tracker's reason is given)."""


class FiducialNotFoundError(TargetNotVisibleError):
    """A fiducial marker not found in an image: no candidate square, other ids only, or its id twice."""


class StageInputError(InvalidInputError):
    """A stage's input (a previous stage's log, the scene, the config) is unusable; names what and why."""


class OutputExistsError(StageInputError):
    """A stage would overwrite an existing output without ``force``."""


class SceneConfigError(StageInputError):
    """The config's scene cannot be built or seen (bad marks, unreachable pose, target not in an image).

    The message starts with the config fields to change (``scene.marks_m: ...``); the CLI prefixes the
    config file.
    """


class ConfigError(VsplanError, ValueError):
    """A configuration file or value that vsplan refuses; the message names the file and the field."""


class ScenarioDrawError(ConfigError):
    """No acceptable scenario within ``acceptance.max_draws`` draws: the distributions keep the target out
    of view (or the marks cannot be spaced); widen them or lower ``acceptance.margin_px``."""


class ScenarioFileError(ConfigError):
    """A sweep's scenario file (``[scenarios] file``) that cannot be used: missing, unreadable, a missing
    column, a non-finite value, a side <= 0, fewer rows than ``trials``; names the file, column and row."""


class LogError(VsplanError):
    """An MCAP log that cannot be used: missing, not MCAP, truncated, corrupt, or of the wrong stage.

    The message always starts with the file's path, then says what is wrong with it.

    Attributes
    ----------
    path : pathlib.Path
        The offending file.
    problem : str
        What is wrong, without the path.
    """

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class LogExistsError(VsplanError, FileExistsError):
    """Refusing to replace an existing file (the CLI's ``--force``, ``overwrite=True`` in Python, allows it).

    Attributes
    ----------
    path : pathlib.Path
        The existing file.
    """

    def __init__(self, path: str | Path, detail: str = "") -> None:
        self.path = Path(path)
        msg = f"{self.path}: already exists; use --force to replace it (overwrite=True from Python)"
        super().__init__(msg + (f" ({detail})" if detail else ""))


class SchemaError(VsplanError, ValueError):
    """A schema that is unknown, conflicting or malformed, or a message that does not fit its schema."""


class RecordError(VsplanError, ValueError):
    """A record that cannot be parsed or checked; ``kind`` says which check failed."""

    def __init__(self, kind: str, detail: str) -> None:
        self.kind = kind
        self.detail = detail
        super().__init__(detail)


class LiveViewError(VsplanError, RuntimeError):
    """The live server cannot start (e.g. its port is in use)."""


class SweepTrialError(VsplanError, RuntimeError):
    """A sweep trial that cannot start; recorded as the trial's outcome, the sweep goes on."""


class ViewError(SweepTrialError):
    """The initial or desired image could not be measured (a mark not detected): no method can start."""


class UnreachableScenarioError(SweepTrialError):
    """The rendered robot cannot put the camera at the goal or the initial pose."""


__all__ = [
    "CalibrationError",
    "ConfigError",
    "DegenerateGeometryError",
    "FiducialNotFoundError",
    "InvalidInputError",
    "InvalidTargetError",
    "LiveViewError",
    "LogError",
    "LogExistsError",
    "NotRigidError",
    "OutputExistsError",
    "PlanningError",
    "PointBehindCameraError",
    "PointOutsideImageError",
    "RecordError",
    "ScenarioDrawError",
    "ScenarioFileError",
    "SceneConfigError",
    "SchemaError",
    "StageInputError",
    "SweepTrialError",
    "TargetNotVisibleError",
    "UnreachablePoseError",
    "UnreachableScenarioError",
    "URDFError",
    "VsplanError",
    "ViewError",
]
