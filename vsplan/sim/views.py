"""The initial and desired images of a scene, measured in the simulator (what the planner is given).

:func:`capture_views` puts the robot at ``q_goal`` and at ``q_init``, renders and measures the marks;
:func:`check_views` refuses a scene whose cameras do not see every mark, before anything is rendered;
:func:`make_plant` builds the :class:`~vsplan.sim.bullet_plant.BulletPlant` of an experiment from its
:class:`~vsplan.config.ServoConfig`. The pipeline's plan stage, the servo runner and the rendered sweep
backend all capture their views here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vsplan._types import Array
from vsplan.camera import image_margin, project_points
from vsplan.config import ServoConfig
from vsplan.errors import PointBehindCameraError, PointOutsideImageError, TargetNotVisibleError
from vsplan.geometry import inv_pose, transform_points
from vsplan.plant import Observation
from vsplan.sim.bullet_plant import BulletPlant, NoiseSettings
from vsplan.sim.rendering import DEFAULT_SUPERSAMPLE
from vsplan.sim.roi_render import DEFAULT_ROI
from vsplan.sim.scene import PaperScene
from vsplan.sim.sensor import SensorModel
from vsplan.teach import measure_at_rest, teach_view


@dataclass(frozen=True)
class CapturedViews:
    """The desired and initial images as measured in the simulator.

    Attributes
    ----------
    s_goal, s_init : ndarray, shape (N, 2)
        Measured mark centroids (px), target model order, with the robot at ``q_goal`` / ``q_init`` (the means
        of ``teach_frames`` / ``initial_frames`` frames there, :func:`measure_views`).
    image_goal, image_init : ndarray, shape (H, W, 3), uint8
        The images they were measured in (with the plant's noise, if any; the first frame at the goal).
    goal_noise_px : float
        The centroid noise measured at the goal (px, per coordinate; :class:`vsplan.teach.TaughtView`), 0 when
        the frames there were identical or only one was taken.
    teach_frames : int
        Frames ``s_goal`` is the mean of (teach by showing, :func:`vsplan.teach.teach_view`).
    s_goal_ideal : ndarray, shape (N, 2), optional
        The desired image measured once at the goal through the same camera without its noise: the detector's
        systematic offsets from the pinhole projection of the mark centres (a disk's centroid is not its
        centre's image), which every measurement near the goal shares. None when the plant has no noise.
    """

    s_goal: Array
    s_init: Array
    image_goal: NDArray[np.uint8] | None
    image_init: NDArray[np.uint8] | None
    goal_noise_px: float = 0.0
    teach_frames: int = 1
    s_goal_ideal: Array | None = None

    @property
    def n_marks(self) -> int:
        """Number of marks ``N``."""
        return int(self.s_goal.shape[0])


def check_views(scene: PaperScene) -> None:
    """Refuse a scene whose initial or desired camera does not see every mark (before rendering).

    With the true intrinsics and poses: every mark centre must be in front of the camera and inside the
    image with at least the target's clearance (``clearance_m``: a disk's radius, a marker's quiet zone;
    approximated by ``f r / Z``, px) of margin (:func:`vsplan.camera.image_margin`).

    Raises
    ------
    PointBehindCameraError
        A mark is behind (or in the plane of) the initial or desired camera.
    PointOutsideImageError
        A mark (its disk) is not entirely inside the initial or desired image.
    """
    K = scene.intrinsics.K
    w, h = scene.intrinsics.image_size
    f = max(scene.intrinsics.fx, scene.intrinsics.fy)
    for which, wMc in (("initial", scene.wMc_init), ("desired", scene.wMc_goal)):
        cP = transform_points(inv_pose(wMc) @ scene.wMo, scene.oP)
        Z = cP[:, 2]
        if np.any(Z <= 0):
            j = int(np.argmin(Z))
            raise PointBehindCameraError(
                f"{which} camera: target mark {j} is behind the camera (Z = {Z[j]:.3f} m); "
                f"the target must be in front of both the initial and the desired camera"
            )
        p, _ = project_points(cP, K)
        r = f * scene.target.clearance_m / Z
        margin = image_margin(p, (w, h)) - r
        if np.any(margin <= 0):
            j = int(np.argmin(margin))
            raise PointOutsideImageError(
                f"{which} image: target mark {j} at ({p[j, 0]:.1f}, {p[j, 1]:.1f}) px ({scene.target.clearance_name} "
                f"{r[j]:.1f} px) "
                f"is not inside the {w}x{h} image"
            )


def make_plant(
    scene: PaperScene,
    eMc_hat: ArrayLike | None = None,
    servo: ServoConfig | None = None,
    noise: NoiseSettings | None = None,
    rng: np.random.Generator | None = None,
    *,
    keep_images: bool = False,
    supersample: int = DEFAULT_SUPERSAMPLE,
    roi: bool = DEFAULT_ROI,
    sensor: SensorModel | None = None,
    sensor_rng: np.random.Generator | None = None,
) -> BulletPlant:
    """The :class:`BulletPlant` of an experiment: true ``K`` and ``eMc`` render, ``eMc_hat`` controls.

    Parameters
    ----------
    scene : PaperScene
    eMc_hat : array_like, shape (4, 4), optional
        Hand-eye estimate used for the camera -> flange screw conversion (default: the true ``eMc``).
    servo : ServoConfig, optional
        ``rate_hz``, ``substeps``, ``dls_damping``, ``gate_px`` (defaults: :class:`ServoConfig`'s).
    noise : NoiseSettings, optional
    rng : numpy.random.Generator, optional
        Required when ``noise`` is enabled.
    keep_images : bool
        Attach the rendered image to every observation.
    supersample : int
        Anti-aliasing factor of the renderer (1 = off).
    roi : bool
        Render only the windows around the tracked marks (:mod:`vsplan.sim.roi_render`) when no image is kept.
    sensor : SensorModel, optional
        The camera's sensor model (:mod:`vsplan.sim.sensor`; None: the noise-free render).
    sensor_rng : numpy.random.Generator, optional
        Required with ``sensor``.
    """
    sv = servo if servo is not None else ServoConfig()
    return scene.make_plant(
        dt=sv.dt, substeps=sv.substeps, noise=noise, rng=rng, gate=sv.gate(scene.intrinsics.width),
        damping=sv.dls_damping, keep_images=keep_images, eMc_control=eMc_hat, supersample=supersample,
        roi=roi, sensor=sensor, sensor_rng=sensor_rng,
    )  # fmt: skip


def measure_views(
    plant: BulletPlant, scene: PaperScene, keep_images: bool = True, teach_frames: int = 1, initial_frames: int = 1
) -> CapturedViews:
    """Measure the desired (robot at ``q_goal``) then the initial image (robot at ``q_init``) with ``plant``.

    The desired image is taught by showing (:func:`vsplan.teach.teach_view`): the mean of ``teach_frames``
    frames rendered and measured at rest at the goal, through the servo's camera, detector and tracker; the
    initial image is the mean of ``initial_frames`` frames at rest there (:func:`vsplan.teach.measure_at_rest`).

    Raises
    ------
    TargetNotVisibleError
        A mark is not detected in one of the rendered images (touching the border, merged, ...).
    """
    out = {}
    keep = plant.keep_images
    plant.keep_images = keep_images

    def measured(which: str) -> Observation:
        obs = plant.observe()
        if obs.lost is not None:
            raise TargetNotVisibleError(f"{which} image: not every mark is measured: {obs.lost}")
        out.setdefault(which, obs)
        return obs

    try:
        scene.robot.set_joint_positions(scene.q_goal)
        plant.reset_tracking()
        taught = teach_view(lambda: measured("desired").features, teach_frames)
        ideal = _noise_free_observation(plant) if taught.frames > 1 else None
        scene.robot.set_joint_positions(scene.q_init)
        plant.reset_tracking()
        s_init = measure_at_rest(lambda: measured("initial").features, initial_frames)
    finally:
        plant.keep_images = keep
    return CapturedViews(
        s_goal=np.array(taught.s_goal, dtype=float),
        s_init=np.array(s_init, dtype=float),
        image_goal=out["desired"].image if keep_images else None,
        image_init=out["initial"].image if keep_images else None,
        goal_noise_px=taught.noise_px,
        teach_frames=taught.frames,
        s_goal_ideal=ideal,
    )


def _noise_free_observation(plant: BulletPlant) -> Array | None:
    """The features (N, 2) px measured once at the current pose through the same camera without its noise
    (the sensor's noise-free exposure, no pixel noise), or None when the plant has none (or a mark is not
    measured). The plant's state (sensor time, tracks, random streams) is as before: no generator is drawn
    from."""
    if plant.sensor is None and not plant.noise.enabled:
        return None
    saved = plant.frames, plant._prev_wMc
    try:
        plant.reset_tracking()
        obs = plant.observe(noise_free=True)
    finally:
        plant.frames, plant._prev_wMc = saved
        plant.reset_tracking()
    return None if obs.lost is not None else np.array(obs.features, dtype=float)


def capture_views(
    scene: PaperScene,
    noise: NoiseSettings | None = None,
    rng: np.random.Generator | None = None,
    servo: ServoConfig | None = None,
    keep_images: bool = True,
    supersample: int = DEFAULT_SUPERSAMPLE,
    teach_frames: int = 1,
    sensor: SensorModel | None = None,
    sensor_rng: np.random.Generator | None = None,
    initial_frames: int = 1,
) -> CapturedViews:
    """Measure the desired image (robot at ``q_goal``) and the initial image (robot at ``q_init``).

    The correspondence is started against the pinhole projection of the model at the true pose (the
    simulator standing in for an operator clicking the marks); the centroids themselves are measured in
    the rendered images. The robot is left at ``q_init``.

    Parameters
    ----------
    scene : PaperScene
    noise : NoiseSettings, optional
        Image / centroid noise of the capture.
    rng : numpy.random.Generator, optional
        Required with ``noise``.
    servo : ServoConfig, optional
        Plant settings (``gate_px``, ``rate_hz``, ...).
    keep_images : bool
        Return the two images too.
    supersample : int
        Renderer anti-aliasing factor.
    teach_frames : int
        Frames averaged into the desired image (:func:`measure_views`; ``servo.teach_frames`` in the sweeps).
    sensor, sensor_rng
        The camera's sensor model and its generator (:func:`make_plant`).
    initial_frames : int
        Frames averaged into the initial image (:func:`measure_views`; ``servo.initial_frames`` in the sweeps).

    Returns
    -------
    CapturedViews

    Raises
    ------
    PointBehindCameraError, PointOutsideImageError
        See :func:`check_views`.
    TargetNotVisibleError
        A mark is not detected in one of the rendered images (touching the border, merged, ...).
    """
    check_views(scene)
    plant = make_plant(scene, servo=servo, noise=noise, rng=rng, supersample=supersample, sensor=sensor,
                       sensor_rng=sensor_rng)  # fmt: skip
    return measure_views(plant, scene, keep_images, teach_frames, initial_frames)


def centroid_noise(
    scene: PaperScene,
    sensor: SensorModel,
    rng: np.random.Generator,
    n_frames: int = 20,
    q: ArrayLike | None = None,
    servo: ServoConfig | None = None,
    supersample: int = DEFAULT_SUPERSAMPLE,
) -> Array:
    """The centroid noise the sensor model gives at rest: per mark, the std of its centroid over ``n_frames``.

    The robot is put at ``q`` (default ``q_init``, where a run starts) and left there; a plant of its own
    (:func:`make_plant`) observes ``n_frames`` frames without moving
    (:meth:`BulletPlant.measure_centroid_noise <vsplan.sim.bullet_plant.BulletPlant.measure_centroid_noise>`).

    Returns
    -------
    ndarray, shape (N, 2)
        ``(std u, std v)`` per mark (px); NaN for a mark not measured in every frame.
    """
    scene.robot.set_joint_positions(scene.q_init if q is None else np.asarray(q, dtype=float))
    plant = make_plant(scene, servo=servo, supersample=supersample, sensor=sensor, sensor_rng=rng)
    return plant.measure_centroid_noise(n_frames, rng)


__all__ = ["CapturedViews", "capture_views", "centroid_noise", "check_views", "make_plant", "measure_views"]
