"""``BulletPlant``: the PyBullet eye-in-hand robot as a :class:`vsplan.plant.Plant`.

``observe()`` renders the image at the camera pose ``wMc = wMe @ eMc`` and detects/tracks the marks;
``apply_camera_twist(T)`` maps the camera screw to the flange through ``eMc_control`` (the hand-eye
*estimate* the controller believes in; default the true ``eMc``), to joint velocities by
damped least squares on the flange Jacobian, scales them to the joint velocity limits and integrates
the joints kinematically for ``dt`` in ``substeps`` sub-steps (the Jacobian is re-evaluated at each
sub-step, so the camera moves at the constant screw ``T`` expressed in the moving camera frame, like
:func:`vsplan.geometry.integrate_twist`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vsplan._types import Array
from vsplan.camera import Intrinsics, project_points
from vsplan.errors import FiducialNotFoundError, InvalidInputError
from vsplan.geometry import (
    check_rigid,
    inv_pose,
    make_pose,
    matrix_to_rotvec,
    rotvec_to_matrix,
    transform_points,
    twist_transform,
)
from vsplan.plant import ActuationResult, Observation
from vsplan.sim.fiducial_target import FiducialTarget
from vsplan.sim.mark_regions import DEFAULT_MARGIN_PX
from vsplan.sim.rendering import DEFAULT_SUPERSAMPLE, Lighting, PixelBox, Renderer
from vsplan.sim.robots import Robot
from vsplan.sim.roi_render import DEFAULT_MAX_FRACTION, DEFAULT_ROI, mark_windows, render_windows
from vsplan.sim.sensor import SensorModel
from vsplan.sim.target import PlanarTarget
from vsplan.sim.world import SimWorld
from vsplan.vision.blobs import to_gray
from vsplan.vision.fiducials import MarkerDetector
from vsplan.vision.mark_tracking import MarkTracker, TrackResult
from vsplan.vision.marks import MarkDetectorConfig, detect_mark_at, detect_marks_startup, detect_marks_tracked


@dataclass(frozen=True)
class NoiseSettings:
    """Measurement noise of :class:`BulletPlant` (all off by default).

    Attributes
    ----------
    image_std : float
        Standard deviation of additive Gaussian noise on the grey levels (0-255) before detection.
    feature_std_px : float
        Standard deviation of additive Gaussian noise on the measured centroids (px).
    """

    image_std: float = 0.0
    feature_std_px: float = 0.0

    def __post_init__(self) -> None:
        for name in ("image_std", "feature_std_px"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise InvalidInputError(f"noise.{name} must be >= 0, got {v}")

    @property
    def enabled(self) -> bool:
        """Whether any noise is added."""
        return self.image_std > 0 or self.feature_std_px > 0


class BulletPlant:
    """Eye-in-hand camera on a PyBullet robot, looking at a :class:`PlanarTarget` or a :class:`FiducialTarget`.

    Disks are found by per-mark local thresholds (:mod:`vsplan.vision.marks`) and tracked from frame to frame
    (:class:`~vsplan.vision.mark_tracking.MarkTracker`);
    a fiducial marker's corners are found in each frame by its id (:class:`~vsplan.vision.fiducials.MarkerDetector`).

    Parameters
    ----------
    world : SimWorld
    robot : Robot
    target : PlanarTarget or FiducialTarget
    intrinsics : Intrinsics
        True intrinsics of the simulated camera (px).
    eMc : array_like, shape (4, 4)
        True hand-eye transform: pose of the camera optical frame in the flange frame (m). It mounts the
        camera (rendering, :meth:`camera_pose`).
    dt : float
        Control period (s).
    substeps : int
        Kinematic integration sub-steps per period (>= 1).
    noise : NoiseSettings, optional
    rng : numpy.random.Generator, optional
        Required when ``noise`` is enabled.
    detector : MarkDetectorConfig, optional
        The per-mark detector (:mod:`vsplan.vision.marks`): a start-up scan when tracking (re)starts, then
        one window per tracked mark.
    gate, damping : float
        Tracking gate (px); damped-least-squares ``lambda`` (unitless; Jacobian singular values O(0.1-1)).
    keep_images : bool
        Attach the rendered image to each :class:`Observation`.
    sensor : SensorModel, optional
        The camera's sensor (:mod:`vsplan.sim.sensor`), whatever the target: the detectors see its grey image.
        None: the renderer's noise-free RGB image.
    sensor_rng : numpy.random.Generator, optional
        The sensor's noise; required with ``sensor``.
    lighting, near, far, supersample
        Forwarded to :class:`~vsplan.sim.rendering.Renderer` (``supersample`` at least the target's
        ``min_supersample``: 4 for a :class:`FiducialTarget`).
    supersample_marks_only : bool
        Supersample only the target's ``pixel_boxes`` at the true pose (the rest one sample per pixel): the
        marks' pixels are those of the full supersampled frame at a fraction of the cost. ``False``: all of it.
    reference : array_like, shape (N, 2), optional
        Where to look for the marks when tracking (re)starts (px). ``None``: the pinhole projection of
        the disk centres at the true camera pose (the simulator's ground truth stands in for an
        operator clicking the marks).
    eMc_control : array_like, shape (4, 4), optional
        Hand-eye transform used to convert the camera screw into the flange screw in
        :meth:`apply_camera_twist`, ``eT = twist_transform(eMc_control) T``: the robot controller's
        *estimate* ``eMc-hat`` (e.g. from hand-eye calibration). Default: the true ``eMc``.
    roi : bool
        While the marks are tracked and no image is kept, render only the windows around them
        (:mod:`vsplan.sim.roi_render`; the pixels there are the full frame's, the rest background): the
        same features at a fraction of the render cost. The full frame at start-up and with ``keep_images``.
    roi_max_fraction : float
        Render the full frame when the windows would cover more than this share of it.

    Raises
    ------
    NotRigidError
        If ``eMc`` or ``eMc_control`` is not a rigid transform.
    """

    def __init__(
        self,
        world: SimWorld,
        robot: Robot,
        target: PlanarTarget | FiducialTarget,
        intrinsics: Intrinsics,
        eMc: ArrayLike,
        dt: float = 1.0 / 25.0,
        substeps: int = 4,
        noise: NoiseSettings | None = None,
        rng: np.random.Generator | None = None,
        detector: MarkDetectorConfig | None = None,
        gate: float = 15.0,
        damping: float = 1e-3,
        keep_images: bool = True,
        reference: ArrayLike | None = None,
        lighting: Lighting | None = None,
        near: float = 0.02,
        far: float = 50.0,
        supersample: int = DEFAULT_SUPERSAMPLE,
        eMc_control: ArrayLike | None = None,
        supersample_marks_only: bool = True,
        roi: bool = DEFAULT_ROI,
        roi_max_fraction: float = DEFAULT_MAX_FRACTION,
        sensor: SensorModel | None = None,
        sensor_rng: np.random.Generator | None = None,
    ) -> None:
        self.eMc = check_rigid(eMc, "eMc").copy()
        self.eMc_control = self.eMc.copy() if eMc_control is None else check_rigid(eMc_control, "eMc_control").copy()
        if not (np.isfinite(dt) and dt > 0):
            raise InvalidInputError(f"dt must be > 0 s, got {dt}")
        if int(substeps) < 1:
            raise InvalidInputError(f"substeps must be >= 1, got {substeps}")
        self.noise = noise if noise is not None else NoiseSettings()
        if self.noise.enabled and rng is None:
            raise InvalidInputError("noise is enabled: pass a numpy.random.Generator as rng")
        self.world = world
        self.robot = robot
        self.target = target
        self.intrinsics = intrinsics
        self.K = intrinsics.K
        self.image_size = intrinsics.image_size
        self.dt = float(dt)
        self.substeps = int(substeps)
        self.rng = rng
        self.detector = detector if detector is not None else MarkDetectorConfig()
        if sensor is not None and sensor_rng is None:
            raise InvalidInputError("a sensor model is given: pass a numpy.random.Generator as sensor_rng")
        self.sensor = sensor
        self.sensor_rng = sensor_rng
        self.frames = 0  # observations made: the sensor's time is frames * dt
        self._prev_wMc: Array | None = None
        self.damping = float(damping)
        self.keep_images = keep_images
        self.renderer = Renderer(  # a marker's straight edges need finer sampling than disks (min_supersample)
            world.client,
            intrinsics,
            near=near,
            far=far,
            lighting=lighting,
            supersample=max(int(supersample), target.min_supersample),
        )
        self.supersample_marks_only = bool(supersample_marks_only)
        self.roi = bool(roi)
        self.roi_max_fraction = float(roi_max_fraction)
        self.tracker = MarkTracker(target.n_marks, gate=gate)
        self.marker_detector = MarkerDetector(target.spec) if isinstance(target, FiducialTarget) else None
        self._eVc = twist_transform(self.eMc_control)
        self._reference = None if reference is None else self._check_reference(reference)
        self._frame = -1  # frames since the last reset (the fiducial's lost messages; the tracker counts its own)
        self.last_track: TrackResult | None = None

    # ---------------------------------------------------------- ground truth
    def camera_pose(self) -> Array:
        """Ground-truth ``wMc = wMe @ eMc``, shape (4, 4)."""
        return self.robot.flange_pose() @ self.eMc

    def target_pose(self) -> Array:
        """Ground-truth ``wMo``, shape (4, 4)."""
        return self.target.wMo.copy()

    def projected_marks(self, wMc: ArrayLike | None = None) -> tuple[Array, Array]:
        """Pinhole projection of the disk centres at ``wMc`` (default: current), (N, 2) px and depths (N,) m."""
        wMc = self.camera_pose() if wMc is None else check_rigid(wMc, "wMc")
        cP = transform_points(inv_pose(wMc) @ self.target.wMo, self.target.oP)
        return project_points(cP, self.K)

    # ------------------------------------------------------------ measuring
    def true_depths(self) -> Array:
        """True depths ``Z`` (m) of the mark centres at the current pose, shape (N,) (a perfect depth sensor)."""
        return self.projected_marks()[1]

    def _check_reference(self, reference: ArrayLike) -> Array:
        ref = np.atleast_2d(np.asarray(reference, dtype=float))
        if ref.shape != (self.target.n_marks, 2) or not np.all(np.isfinite(ref)):
            raise InvalidInputError(f"reference must be ({self.target.n_marks}, 2) finite px, got {ref.shape}")
        return ref

    def reset_tracking(self, reference: ArrayLike | None = None) -> None:
        """Restart the correspondence at the next :meth:`observe` (against ``reference`` if given)."""
        self.tracker.reset()
        self._frame = -1
        self._reference = None if reference is None else self._check_reference(reference)
        self._prev_wMc = None  # the robot may have been placed: no motion blur across the jump

    def render(self, wMc: ArrayLike | None = None, windows: list[PixelBox] | None = None) -> NDArray[np.uint8]:
        """Rendered RGB image (H, W, 3) uint8 at ``wMc`` (default: the current camera pose), no noise.

        With ``windows`` (:meth:`detection_windows`) only their pixels are rendered
        (:func:`~vsplan.sim.roi_render.render_windows`), the rest is the background.
        """
        wMc = self.camera_pose() if wMc is None else check_rigid(wMc, "wMc")
        regions = self._supersample_regions(wMc)
        if windows is None:
            return self.renderer.render(wMc, regions)
        return render_windows(self.renderer, wMc, windows, regions)

    def _disk_boxes(self, wMc: Array) -> list[PixelBox]:
        """The target's mark boxes at ``wMc`` (the target's ``pixel_boxes``: disks, or the marker), px."""
        if not self.target.body_ids:  # target removed (e.g. the calibration's chessboard views)
            return []
        return self.target.pixel_boxes(inv_pose(wMc) @ self.target.wMo, self.K, self.image_size)

    def _supersample_regions(self, wMc: Array) -> list[PixelBox] | None:
        """The boxes around the target's disks to supersample at ``wMc``, or None for the whole frame."""
        if self.renderer.supersample == 1 or not self.supersample_marks_only:
            return None
        return self._disk_boxes(wMc)

    def detection_windows(self, wMc: Array) -> list[PixelBox] | None:
        """The windows the detector needs at ``wMc`` while the marks are tracked, or None for the full frame.

        None unless ``roi``, the tracks are initialised, no image is kept, the renderer has a background and
        supersamples the disk boxes only; else :func:`~vsplan.sim.roi_render.mark_windows` of the disk boxes
        at ``wMc`` and boxes around the tracker's predictions of half-size ``gate + e / 2 + m`` (``e`` the
        largest disk box's side, ``m`` the detector's ring :data:`~vsplan.sim.mark_regions.DEFAULT_MARGIN_PX`).
        The disks' pixels are then those of the full frame's own crops; with one sample per pixel the
        window's crop rasterizes the disks' outlines differently (11 pixels, 0.013 px of centroid on the
        paper case's goal view at 640x480).
        """
        if not (self.roi and self.tracker.initialized and not self.keep_images and self.target.body_ids):
            return None
        if self.renderer.background is None or self._supersample_regions(wMc) is None:
            return None
        disks = self._disk_boxes(wMc)
        track = self.last_track
        pred = None if track is None else (track.predicted if track.predicted is not None else track.features)
        extent = max((max(b[2] - b[0], b[3] - b[1]) for b in disks), default=0)
        half = self.tracker.gate + 0.5 * extent + DEFAULT_MARGIN_PX
        return mark_windows(disks, pred, half, self.image_size, self.roi_max_fraction)

    def exposure_poses(self, wMc: Array) -> list[Array]:
        """Camera poses sampled over the exposure that ends at ``wMc`` (motion blur), oldest first.

        The camera's motion over the last period ``D = prev^-1 wMc`` is taken as uniform: the ``n`` samples
        are ``wMc D(s)^-1`` at ``s = tau (j + 1/2) / n`` of the exposure ``tau`` before the frame, with
        ``D(s)`` the rotation vector and translation of ``D`` scaled by ``s / dt``. One pose (``wMc``) without
        motion blur or before the first motion.
        """
        sensor = self.sensor
        if sensor is None or sensor.motion_blur_samples == 0 or self._prev_wMc is None:
            return [wMc]
        D = inv_pose(self._prev_wMc) @ wMc
        rv, t = matrix_to_rotvec(D[:3, :3]), D[:3, 3]
        n = sensor.motion_blur_samples
        poses = []
        for j in reversed(range(n)):
            a = sensor.exposure_time_s * (j + 0.5) / n / self.dt
            poses.append(wMc @ inv_pose(make_pose(rotvec_to_matrix(a * rv), a * t)))
        return poses

    def capture(self, noise_free: bool = False) -> NDArray[np.uint8]:
        """The image the detector sees at the current pose: the sensor's grey (H, W, 3) image, else the render.

        Only the :meth:`detection_windows` are rendered while they apply. With a sensor model the rendered grey
        levels (averaged over :meth:`exposure_poses`) go through
        :meth:`SensorModel.expose <vsplan.sim.sensor.SensorModel.expose>` at time ``frames * dt``;
        otherwise the rendered RGB image, plus ``noise.image_std`` Gaussian grey-level noise when set.
        ``noise_free``: the sensor's mean exposure
        (:meth:`SensorModel.expose_mean <vsplan.sim.sensor.SensorModel.expose_mean>`) and no grey-level noise;
        no generator is drawn from.
        """
        wMc = self.camera_pose()
        windows = self.detection_windows(wMc)
        if self.sensor is not None:
            assert self.sensor_rng is not None
            poses = self.exposure_poses(wMc)
            gray = np.mean([to_gray(self.render(M, windows)).astype(np.float32) for M in poses], axis=0)
            t = self.frames * self.dt
            out = self.sensor.expose_mean(gray, t) if noise_free else self.sensor.expose(gray, t, self.sensor_rng)
            self._prev_wMc = wMc
            return np.repeat(out[:, :, None], 3, axis=2)
        image = self.render(wMc, windows)
        if self.noise.image_std > 0 and not noise_free:
            assert self.rng is not None
            noisy = image.astype(float) + self.rng.normal(0.0, self.noise.image_std, image.shape)
            image = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
        return image

    def _track(self, image: NDArray[np.uint8]) -> TrackResult:
        """Detect and track the marks in ``image``: windows around the tracks, or a start-up scan."""
        gray = to_gray(image)
        if self.tracker.initialized:
            centers, halves = self.tracker.windows(self.detector.margin_px)
            blobs, notes = detect_marks_tracked(gray, centers, halves, self.detector)
            return self.tracker.update(blobs, notes)
        if self._reference is not None:
            ref = self._reference
        else:
            ref, Z = self.projected_marks()
            if np.any(Z <= 0):
                ref = np.where(Z[:, None] > 0, ref, -1e6)
        blobs = detect_marks_startup(gray, self.detector)
        res = self.tracker.initialize(blobs, ref)
        if res.lost is not None:  # say why each missing mark was not found near its reference
            half = self.tracker.init_gate
            notes = {i: detect_mark_at(gray, ref[i], half, self.detector).reason
                     for i, st in enumerate(res.status) if st == "missing"}  # fmt: skip
            self.tracker.reset()
            res = self.tracker.initialize(blobs, ref, {i: r for i, r in notes.items() if r})
        return res

    def observe(self, noise_free: bool = False) -> Observation:
        """Render at the current camera pose (through the sensor model) and measure the features (disks
        tracked, or the marker's corners).

        Parameters
        ----------
        noise_free : bool
            Measure through the same camera without its noise: the sensor's mean exposure, no grey-level or
            feature noise (:meth:`capture`); no generator is drawn from.

        Returns
        -------
        Observation
            ``features`` (N, 2) px in the target's mark order (NaN for marks not measured), ``lost``
            with the reasons and frame index, ``image`` when ``keep_images``.
        """
        image = self.capture(noise_free)
        self.frames += 1
        if self.marker_detector is None:
            res = self._track(image)
            self.last_track = res
            feats, lost = res.features.copy(), res.lost
        else:
            feats, lost = self._find_marker(image)
        if self.noise.feature_std_px > 0 and not noise_free:
            assert self.rng is not None
            feats = feats + self.rng.normal(0.0, self.noise.feature_std_px, feats.shape)
        return Observation(features=feats, lost=lost, image=image if self.keep_images else None)

    def _find_marker(self, image: NDArray[np.uint8]) -> tuple[Array, str | None]:
        """The marker's corners (4, 2) px (NaN if not found) and the detector's reason, if any."""
        assert self.marker_detector is not None
        self._frame += 1
        try:
            return self.marker_detector.detect(image), None
        except FiducialNotFoundError as exc:
            return np.full((4, 2), np.nan), f"{exc} [frame {self._frame}]"

    def measure_centroid_noise(self, n_frames: int, rng: np.random.Generator) -> Array:
        """Centroid noise at rest: the standard deviation of each mark's measured centroid over ``n_frames``.

        The camera does not move; tracking starts afresh, the sensor draws from ``rng`` (the plant's own
        generator, frame count and tracks are restored afterwards, so a run's draws do not depend on whether
        the noise was measured).

        Parameters
        ----------
        n_frames : int
            Frames observed (>= 2).
        rng : numpy.random.Generator

        Returns
        -------
        ndarray, shape (N, 2)
            ``(std u, std v)`` per mark (px, ``ddof = 1``); NaN for a mark not measured in every frame.
        """
        if n_frames < 2:
            raise InvalidInputError(f"n_frames must be >= 2, got {n_frames}")
        saved = (self.sensor_rng, self.rng, self.frames, self._prev_wMc, self.keep_images)
        self.sensor_rng = rng
        self.rng = rng if self.rng is not None else None
        self.keep_images = False
        self.reset_tracking(self._reference)
        try:
            feats = np.array([self.observe().features for _ in range(int(n_frames))])
        finally:
            self.sensor_rng, self.rng, self.frames, self._prev_wMc, self.keep_images = saved
            self.reset_tracking(self._reference)
        std = np.std(feats, axis=0, ddof=1)
        return np.where(np.all(np.isfinite(feats), axis=0), std, np.nan)

    # ------------------------------------------------------------- actuation
    def apply_camera_twist(self, T: ArrayLike) -> ActuationResult:
        """Move for ``dt`` at the camera screw ``T = (v, w)`` (m/s, rad/s, camera frame).

        Returns
        -------
        ActuationResult
            Joint state after the period; ``saturated`` if a velocity limit scaled a sub-step's
            command down; ``joint_limit`` names the first joint stopped at a position limit.
        """
        T = np.asarray(T, dtype=float).reshape(-1)
        if T.shape != (6,) or not np.all(np.isfinite(T)):
            raise InvalidInputError(f"camera screw T must be 6 finite values (m/s, rad/s), got {T!r}")
        eT = self._eVc @ T
        h = self.dt / self.substeps
        saturated = False
        joint_limit: str | None = None
        q = qdot_eff = np.zeros(self.robot.n_dof)
        for _ in range(self.substeps):
            qdot = self.robot.joint_velocities_for(eT, self.damping)
            qdot, sat = self.robot.scale_to_velocity_limits(qdot)
            saturated = saturated or sat
            q, qdot_eff, hit = self.robot.step_joint_velocities(qdot, h)
            joint_limit = joint_limit or hit
        return ActuationResult(
            joint_positions=q, joint_velocities=qdot_eff, joint_limit=joint_limit, saturated=saturated
        )

    # ------------------------------------------------------------ placement
    def flange_pose_for(self, wMc: ArrayLike) -> Array:
        """Flange pose ``wMe = wMc @ inv(eMc)`` that puts the camera at ``wMc``."""
        return check_rigid(wMc, "wMc") @ inv_pose(self.eMc)

    def move_camera_to(self, wMc: ArrayLike, q0: ArrayLike | None = None) -> Array:
        """Place the robot (IK, joints reset) so that the camera is at ``wMc``; restarts tracking.

        Returns
        -------
        ndarray, shape (n,)
            The joint positions.

        Raises
        ------
        UnreachablePoseError
        """
        q = self.robot.solve_ik(self.flange_pose_for(wMc), q0=q0)
        self.robot.set_joint_positions(q)
        self.reset_tracking()
        return q

    def capture_at(self, wMc: ArrayLike, q0: ArrayLike | None = None) -> Observation:
        """Move the camera to ``wMc`` and observe there with fresh correspondence (e.g. the desired image).

        The robot stays at ``wMc`` and the tracker continues from this frame.
        """
        self.move_camera_to(wMc, q0=q0)
        return self.observe()
