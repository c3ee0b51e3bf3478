"""The rendered camera's sensor model (vsplan.sim.sensor): noise statistics, quantization, blur, illumination.

Tolerances from the sampling error of the statistic measured (stated per test) and the measured values.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from pydantic import ValidationError

from vsplan.config import ExperimentConfig, SensorConfig
from vsplan.errors import InvalidInputError
from vsplan.sim.scene import build_paper_scene
from vsplan.sim.sensor import SensorModel
from vsplan.vision.blobs import to_gray


def test_pixel_mean_and_variance_follow_photon_plus_read_noise():
    """Uniform fields at three grey levels: the DN mean and variance equal ``g mu`` and
    ``g^2 (mu + sigma_r^2) + 1/12``. 250 x 250 px: the sample variance's relative std is sqrt(2 / 62500) = 0.6 %,
    the mean's std below 0.01 DN; measured within 0.4 % / 0.006 DN (variances 0.66, 2.52, 3.91 DN^2)."""
    model = SensorModel()
    rng = np.random.default_rng(4)
    for grey in (30.0, 128.0, 200.0):
        out = model.expose(np.full((250, 250), grey, np.float32), 0.0, rng).astype(float)
        assert out.mean() == pytest.approx(float(model.mean_dn(grey)), abs=0.03)
        assert out.var() == pytest.approx(float(model.noise_variance_dn(grey)), rel=0.02)  # 3 std


def test_read_noise_alone_in_the_dark_and_saturation_clips():
    """A dark field keeps only read noise (and rounding); a white field exposed at twice the full well
    saturates at full scale with no noise left."""
    model = SensorModel(read_noise_e=40.0)  # 40 e- = 0.95 DN: visible above the rounding
    rng = np.random.default_rng(5)
    dark = model.expose(np.zeros((200, 200), np.float32), 0.0, rng).astype(float)
    # clipped at 0 DN: the mean of max(n, 0) for n ~ N(0, sigma) is sigma / sqrt(2 pi) = 0.38 DN; measured
    # 0.36 DN (the rounding to integer DN near 0 takes a little)
    assert dark.mean() == pytest.approx(model.gain * 40.0 * np.sqrt(2.0 / np.pi) / 2.0, rel=0.1)
    hot = SensorModel(exposure=2.0).expose(np.full((100, 100), 255.0, np.float32), 0.0, rng)
    assert np.all(hot == 255)


@pytest.mark.parametrize("bits", [2, 4, 6])
def test_quantization_gives_two_to_the_bit_depth_levels(bits):
    """A ramp over the whole range: exactly 2^b distinct values, at round(255 k / (2^b - 1))."""
    model = SensorModel(bit_depth=bits, exposure=1.0)
    ramp = np.tile(np.linspace(0.0, 255.0, 2048, dtype=np.float32), (8, 1))
    out = model.expose(ramp, 0.0, np.random.default_rng(6))
    levels = np.unique(out)
    expected = np.rint(np.arange(2**bits) * 255.0 / (2**bits - 1)).astype(np.uint8)
    assert np.array_equal(levels, expected)


def test_defocus_blur_adds_sigma_squared_to_a_disks_second_moment():
    """Gaussian defocus of sigma: the intensity-weighted second moment of a disk grows by sigma^2 per axis
    (convolution adds variances). A disk of 6 px radius (variance r^2/4 = 9 px^2), sigma = 1.5 px: measured
    11.25 - 9.0 = 2.25 px^2 within 0.01 px^2 (the kernel is cut at 3 sigma: 0.3 % of its variance)."""
    img = np.zeros((64, 64), np.float32)
    cv2.circle(img, (32 * 256, 32 * 256), 6 * 256, 200.0, -1, cv2.LINE_AA, 8)

    def moment(a):
        v, u = np.mgrid[: a.shape[0], : a.shape[1]]
        c = (a * u).sum() / a.sum()
        return (a * (u - c) ** 2).sum() / a.sum()

    sigma = 1.5
    blurred = SensorModel(defocus_sigma_px=sigma).blur(img)
    assert moment(blurred) - moment(img) == pytest.approx(sigma**2, abs=0.01)
    assert SensorModel().blur(img) is img  # in focus by default


def test_illumination_change_scales_the_signal():
    """``e(t) = 1 + a sin(2 pi t / T)``: a quarter period in, the mean DN is (1 + a) times that at t = 0."""
    model = SensorModel(illumination_amplitude=0.3, illumination_period_s=8.0)
    rng = np.random.default_rng(7)
    field = np.full((200, 200), 150.0, np.float32)
    m0 = model.expose(field, 0.0, rng).astype(float).mean()
    m1 = model.expose(field, 2.0, rng).astype(float).mean()
    assert m1 / m0 == pytest.approx(1.3, rel=2e-3)  # means of 40000 px: std 0.01 DN of 94 DN


def test_same_generator_state_same_image():
    model = SensorModel()
    field = np.full((50, 60), 100.0, np.float32)
    a = model.expose(field, 0.0, np.random.default_rng(9))
    b = model.expose(field, 0.0, np.random.default_rng(9))
    c = model.expose(field, 0.0, np.random.default_rng(10))
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_config_defaults_are_the_models_and_bad_values_are_named():
    cfg = SensorConfig()
    model = SensorModel.from_config(cfg)
    assert model == SensorModel()  # one set of defaults (the config's and the model's agree)
    assert SensorModel.from_config(SensorConfig(enabled=False)) is None
    assert ExperimentConfig().sensor.enabled  # on by default in the rendered pipeline
    with pytest.raises(ValidationError, match="bit_depth"):
        ExperimentConfig.model_validate({"sensor": {"bit_depth": 9}})
    with pytest.raises(InvalidInputError, match="sensor.full_well_e"):
        SensorModel(full_well_e=0.0)
    with pytest.raises(InvalidInputError, match="grey image"):
        SensorModel().expose(np.zeros((4, 4, 3), np.float32), 0.0, np.random.default_rng(0))


@pytest.fixture(scope="module")
def paper_scene():
    scene = build_paper_scene(width=320, height=240)
    yield scene
    scene.close()


def test_plant_needs_a_generator_with_a_sensor(paper_scene):
    with pytest.raises(InvalidInputError, match="sensor_rng"):
        paper_scene.make_plant(sensor=SensorModel())


def test_motion_blur_poses_span_the_exposure_before_the_frame(paper_scene):
    """With the camera moved by D over the last period, the exposure's n samples lie on the path from
    ``wMc D(tau/dt)^-1`` to ``wMc``: their translations step by ``t tau / (n dt)``, oldest first."""
    plant = paper_scene.make_plant(
        sensor=SensorModel(motion_blur_samples=4, exposure_time_s=0.01), sensor_rng=np.random.default_rng(0)
    )
    wMc = plant.camera_pose()
    prev = wMc.copy()
    prev[:3, 3] -= wMc[:3, :3] @ np.array([0.02, 0.0, 0.0])  # moved 20 mm along the camera's x in dt
    plant._prev_wMc = prev
    poses = plant.exposure_poses(wMc)
    assert len(poses) == 4
    x = [float((np.linalg.inv(wMc) @ M)[0, 3]) for M in poses]
    step = 0.02 * 0.01 / (4 * plant.dt)
    assert np.allclose(np.diff(x), step, atol=1e-12)
    assert x[-1] == pytest.approx(-0.5 * step, abs=1e-12)  # the newest sample half a step before the frame
    plant.reset_tracking()
    assert len(plant.exposure_poses(wMc)) == 1  # no blur across a placement


def test_centroid_noise_at_rest_matches_the_propagated_pixel_noise(paper_scene):
    """The measured centroid std of each mark at rest agrees with the std propagated from the model's pixel
    variance through the weighted centroid, ``var(c_u) = sum (u_i - c_u)^2 var(I_i) / (sum w_i)^2`` over the
    blob's pixels (noise-free weights). 60 frames: the std of an std estimate is 1/sqrt(2 x 59) = 9 %;
    measured ratios 0.86-1.23 (std 0.003-0.005 px per axis); bounds 0.7-1.4 are ~3 sampling std plus the
    background ring's own noise, which the propagation leaves out."""
    from vsplan.sim.views import centroid_noise
    from vsplan.vision.blobs import to_gray
    from vsplan.vision.marks import detect_marks_startup

    model = SensorModel()
    std = centroid_noise(paper_scene, model, np.random.default_rng(11), n_frames=60)
    assert std.shape == (4, 2) and np.all(np.isfinite(std)) and np.all(std > 0)
    plant = paper_scene.make_plant()
    gray = to_gray(plant.render()).astype(float)
    ideal = model.mean_dn(gray)
    var = model.noise_variance_dn(gray)
    ref, _ = plant.projected_marks()
    for blob in detect_marks_startup(np.clip(np.rint(ideal), 0, 255).astype(np.uint8)):
        i = int(np.argmin(np.linalg.norm(ref - blob.centroid, axis=1)))
        x, y, w, h = blob.bbox
        sl = np.s_[y - 1 : y + h + 1, x - 1 : x + w + 1]
        bg = np.median(ideal[y - 4 : y + h + 4, x - 4 : x + w + 4][[0, -1]])
        wgt = np.clip(ideal[sl] - bg, 0.0, None)
        vs, us = np.mgrid[sl]
        pred = [
            np.sqrt((((c - blob.centroid[k]) ** 2) * var[sl] * (wgt > 0)).sum()) / wgt.sum()
            for k, c in enumerate((us, vs))
        ]
        ratio = std[i] / np.array(pred)
        assert np.all(ratio > 0.7) and np.all(ratio < 1.4), (std[i], pred)


def test_motion_blur_is_the_image_averaged_over_the_exposure(paper_scene):
    """A camera moving sideways during a full-period exposure (8 samples): each mark's delivered image is
    its image averaged over the exposure, so its centroid lies at the mean of the exposure's positions,
    ``d tau / (2 dt)`` behind the frame's (``d`` its image motion over the period; the half-level edges of a
    disk smeared symmetrically do not move, its centroid does)."""
    from vsplan.vision.mark_tracking import match_to_reference
    from vsplan.vision.marks import detect_marks_startup

    scene = paper_scene
    model = SensorModel(motion_blur_samples=8, exposure_time_s=1.0 / 25.0)
    scene.robot.set_joint_positions(scene.q_init)
    plant = scene.make_plant(sensor=model, sensor_rng=np.random.default_rng(1), keep_images=True)
    p0 = plant.projected_marks()[0]
    plant.observe()  # the pose before the move
    plant.apply_camera_twist([0.15, 0.0, 0.0, 0.0, 0.0, 0.0])
    p1 = plant.projected_marks()[0]
    blurred = detect_marks_startup(plant.observe().image)
    sharp = detect_marks_startup(
        model.expose(to_gray(plant.render()).astype(np.float32), 0.0, np.random.default_rng(1))
    )
    ib, _ = match_to_reference(blurred, p1, 10.0)
    js, _ = match_to_reference(sharp, p1, 10.0)
    assert np.all(ib >= 0) and np.all(js >= 0)
    shift = np.array([blurred[i].centroid - sharp[j].centroid for i, j in zip(ib, js, strict=True)])
    predicted = -(p1 - p0) * model.exposure_time_s / (2.0 * plant.dt)
    assert np.abs(shift - predicted).max() < 0.1, (shift, predicted)  # measured within 0.035 px of 1.35-1.67
