"""Microseconds per control step of the trajectory-tracking IBVS on the paper-sized problem, and the
cost of the rendered PyBullet loop.

What is timed first: ``controller.twist`` plus the loop's per-frame bookkeeping (errors, margins, pose
errors, convergence/divergence checks, recording), i.e. :attr:`ServoResult.compute_time_s`, which excludes
the plant (``observe`` / ``apply_camera_twist``). Target: <= 10 us per step (median; issue 9). Also printed:
``twist`` alone, the plant's cost, and the pseudo-inverse options. Twice: with the default settings
(``servo.tracking_depth = "observer"``: the known planar target's depths measured in every image,
:mod:`vsplan.control.model_depths`; ``control_step_median_us``) and with the paper's law (``"plan"``: ``L-hat``
at the plan's depths, Eq. 14; ``control_step_paper_law_median_us``).

Then, on the PyBullet paper scene (gantry): milliseconds per render + detection + tracking
(``BulletPlant.observe``) at 640x480 and 320x240, at the desired and the initial pose; and the real-time
factor of the whole rendered loop (:func:`vsplan.experiment.run_experiment`, planned method, known
target, 25 Hz) on the paper case at 640x480: simulated seconds / wall seconds. Target: >= 1.0.

Run: ``.venv/bin/python experiments/benchmarks/servo_speed.py [--repeats 5] [--skip-rendered] [--json]``
(``--json``: the table on stderr, one JSON object on stdout: ``control_step_median_us``,
``control_step_p90_us``, ``twist_us``, ``plant_us_per_frame``, the same with ``_paper_law``,
``rendered_rtf_640x480``, ...).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _report import report

from vsplan import methods
from vsplan.camera import interaction_matrix
from vsplan.config import PlannerConfig, ServoConfig
from vsplan.control import pinv_full_rank
from vsplan.scenarios import paper_case
from vsplan.servo.loop import ServoSettings, run_servo
from vsplan.servo.projection import ProjectionPlant

DT = ServoConfig().dt


def per_call_us(fn, n: int) -> float:
    """Median over 5 batches of the mean time per call (us)."""
    batches = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        batches.append((time.perf_counter() - t0) / n * 1e6)
    return float(np.median(batches))


def control_step(controller, case, settings: ServoSettings, repeats: int, suffix: str, figures: dict) -> None:
    """The closed loop on the paper case ``repeats`` times with fresh ``controller()`` s: the control step's
    median over the pooled frames (``control_step{suffix}_median_us``), the plant's cost, and ``twist`` alone."""
    times, frames, outcome = [], 0, None
    plant_us = []
    for _ in range(repeats):
        ctl = controller()
        plant = ProjectionPlant.from_case(case, dt=DT)
        t0 = time.perf_counter()
        r = run_servo(plant, ctl, settings)
        wall = time.perf_counter() - t0
        times.append(r.compute_time_s)
        frames, outcome = r.frame + 1, r.outcome
        plant_us.append((wall - r.compute_time_s.sum()) / frames * 1e6)
    t = np.concatenate(times) * 1e6
    print(f"  closed loop: {outcome.value} after {frames} frames, {repeats} runs pooled")
    print(
        f"  control step (twist + loop bookkeeping): median {np.median(t):.1f} us, "
        f"p90 {np.percentile(t, 90):.1f} us, max {t.max():.1f} us   [target <= 10 us]"
    )
    print(f"  plant (ProjectionPlant observe + apply + call overhead): ~{np.median(plant_us):.1f} us per frame")
    figures.update({f"control_step{suffix}_median_us": float(np.median(t)),
                    f"control_step{suffix}_p90_us": float(np.percentile(t, 90)),
                    f"plant{suffix}_us_per_frame": float(np.median(plant_us)), f"control{suffix}_frames": int(frames)})

    # twist alone, cycling through the tracking and final phases with the recorded measurements
    s_rec = r.record["s"]
    ctl = controller()
    idx = iter(range(10**9))

    def one_twist() -> None:
        k = next(idx) % frames
        ctl.twist(s_rec[k], k)

    figures[f"twist{suffix}_us"] = per_call_us(one_twist, 5000)
    print(f"  controller.twist alone: {figures[f'twist{suffix}_us']:.1f} us")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="closed-loop runs to pool (default 5)")
    parser.add_argument("--skip-rendered", action="store_true", help="skip the PyBullet measurements")
    parser.add_argument("--json", action="store_true", help="print one JSON object of the figures (table on stderr)")
    args = parser.parse_args()
    with report(args.json) as figures:
        run(args, figures)


def run(args: argparse.Namespace, figures: dict) -> None:
    """Measure and print; the named figures go into ``figures``.

    The planned method (known target) of the registry with the default settings (:mod:`vsplan.methods`,
    :class:`~vsplan.config.PlannerConfig`, :class:`~vsplan.config.ServoConfig`: 160 px/s at 640 px).
    """
    case = paper_case()
    K = case.intrinsics.K
    knowledge = methods.Knowledge(K, case.d_star, case.model_points, case.intrinsics.image_size)
    plan = methods.plan("planned_known", knowledge, case.s_init, case.s_goal, PlannerConfig())
    if not plan.converged:
        raise SystemExit(f"planner did not converge on the paper case: {plan.message}")
    servo = ServoConfig()
    settings = ServoSettings.from_config(servo, case.s_goal, np.eye(4))
    print(f"paper case: N = {case.model_points.shape[0]} points, plan of {plan.steps} steps, dt = {DT} s")

    # the default law (servo.tracking_depth = "observer": a known planar target's depths measured in every
    # image, vsplan.control.model_depths), then the paper's (L-hat = L(s*_k, Z*_k), Eq. 14, the plan's depths)
    for depth, suffix in (("observer", ""), ("plan", "_paper_law")):
        sv = servo.model_copy(update={"tracking_depth": depth})
        inputs = methods.ControllerInputs(knowledge, case.s_goal, plan, sv)
        print(f"servo.tracking_depth = {depth!r}:")
        control_step(lambda inputs=inputs: methods.make_controller("planned_known", inputs)[0], case, settings,
                     args.repeats, suffix, figures)  # fmt: skip

    # the pseudo-inverse choice (L-hat^+ is precomputed per frame in the tracking controller, but the
    # classical IBVS with L at the current features needs it on every frame)
    L = interaction_matrix(np.array([[0.1, 0.2], [-0.2, 0.1], [0.15, -0.1], [-0.1, -0.2]]), np.full(4, 0.6))
    print(
        f"8x6 pseudo-inverse: np.linalg.pinv {per_call_us(lambda: np.linalg.pinv(L), 5000):.1f} us, "
        f"normal equations {per_call_us(lambda: pinv_full_rank(L), 5000):.1f} us "
        f"(max difference {np.abs(np.linalg.pinv(L) - pinv_full_rank(L)).max():.1e})"
    )
    t0 = time.perf_counter()
    methods.make_controller("planned_known", methods.ControllerInputs(knowledge, case.s_goal, plan, servo))
    print(f"construction (resampling + {plan.steps} precomputed L-hat^+): {(time.perf_counter() - t0) * 1e3:.2f} ms")
    if not args.skip_rendered:
        rendered(figures)


def rendered(figures: dict, observe_repeats: int = 20) -> None:
    """Render + detection cost per frame, and the real-time factor of the rendered loop at 640x480."""
    from vsplan.config import PlannerConfig, ServoConfig
    from vsplan.experiment import plan_from_views, run_experiment
    from vsplan.sim.scene import build_paper_scene
    from vsplan.sim.views import capture_views, make_plant

    print("\nPyBullet gantry, paper scene: BulletPlant.observe() = render + blob detection + tracking")
    for width, height in ((640, 480), (320, 240)):
        with build_paper_scene(width, height, robot="gantry") as scene:
            plant = make_plant(scene)
            plant.keep_images = False
            for name, q in (("desired", scene.q_goal), ("initial", scene.q_init)):
                scene.robot.set_joint_positions(q)
                plant.reset_tracking()
                plant.observe()
                t0 = time.perf_counter()
                for _ in range(observe_repeats):
                    obs = plant.observe()
                ms = (time.perf_counter() - t0) / observe_repeats * 1e3
                assert obs.lost is None, obs.lost
                print(f"  {width}x{height} at the {name:7s} pose: {ms:6.1f} ms per render + detection")
                figures[f"observe_ms_{width}x{height}_{name}"] = ms

    with build_paper_scene(640, 480, robot="gantry") as scene:
        views = capture_views(scene, keep_images=False)
        K = scene.intrinsics.K
        plan = plan_from_views(scene, views, "planned_known", K, 0.4, PlannerConfig(alpha_px=45.0))
        settings = ServoConfig(rate_hz=25.0)
        t0 = time.perf_counter()
        r = run_experiment(scene, "planned_known", plan, K, 0.4, scene.eMc, settings, views=views)
        wall = time.perf_counter() - t0
    m = r.metrics
    frames = r.frame + 1
    figures["rendered_rtf_640x480"] = m.sim_time_s / wall
    print(
        f"rendered loop, paper case 640x480, planned method (known target), 25 Hz: {r.outcome.value} after "
        f"{m.sim_time_s:.2f} s simulated ({frames} frames) in {wall:.2f} s wall: real-time factor "
        f"{m.sim_time_s / wall:.2f}   [target >= 1.0]"
    )
    print(
        f"  per frame: {wall / frames * 1e3:.1f} ms wall, of which control + bookkeeping "
        f"{np.median(r.compute_time_s) * 1e3:.3f} ms (median); the rest is render + detection + robot"
    )


if __name__ == "__main__":
    main()
