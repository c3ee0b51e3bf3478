"""Microseconds per control step of the trajectory-tracking IBVS on the paper-sized problem, and the
cost of the rendered PyBullet loop.

What is timed first: ``controller.twist`` plus the loop's per-frame bookkeeping (errors, margins, pose
errors, convergence/divergence checks, recording), i.e. :attr:`ServoResult.compute_time_s`, which excludes
the plant (``observe`` / ``apply_camera_twist``). Target: <= 10 us per step (median; issue 9). The common frames
of this loop run compiled (:mod:`vsplan.servo.compiled`): there a frame's compute time is its share of the compiled
call, the plant's projection and integration included, and "plant" (the frame less the control steps) is the
loop's Python around it; ``frame_readable{suffix}_us`` is the same run through the readable loop
(``run_servo(..., compiled=False)``). Also printed:
``twist`` alone, the plant's cost, and the pseudo-inverse options. Twice: with the default settings
(``servo.tracking_depth = "observer"``: the known planar target's depths measured in every image,
:mod:`vsplan.control.model_depths`; ``control_step_median_us``) and with the paper's law (``"plan"``: ``L-hat``
at the plan's depths, Eq. 14; ``control_step_paper_law_median_us``).

Then, on the PyBullet paper scene (gantry): milliseconds per render + detection + tracking
(``BulletPlant.observe``) at 640x480 and 320x240, at the desired and the initial pose; and the real-time
factor of the whole rendered loop (:func:`vsplan.experiment.run_experiment`, planned method, known
target, 25 Hz) on the paper case at 640x480: simulated seconds / wall seconds. Target: >= 1.0.

With ``--peer visp``: ViSP 3.5's IBVS iteration (``visp_peer/ibvs_peer.cpp``, built when ``pkg-config`` finds ViSP;
skipped with the reason otherwise) and vsplan's loop, interleaved over ``--rounds`` rounds:
``frame_vs_visp_ratio`` (target <= 1.0) and ``control_step_vs_visp_ratio`` (target <= 0.5), see :func:`peer_visp`.

Run: ``.venv/bin/python experiments/benchmarks/servo_speed.py [--repeats 5] [--skip-rendered] [--peer visp] [--json]``
(``--json``: the table on stderr, one JSON object on stdout: ``control_step_median_us``,
``control_step_p90_us``, ``twist_us``, ``plant_us_per_frame``, the same with ``_paper_law``,
``rendered_rtf_640x480``, ...).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _report import report
from _visp_peer import MODES, build_peer, run_peer

from vsplan import methods
from vsplan.camera import interaction_matrix
from vsplan.cases import paper_case
from vsplan.config import PlannerConfig, ServoConfig
from vsplan.control import pinv_full_rank
from vsplan.servo.loop import ServoSettings, run_servo
from vsplan.servo.projection import ProjectionPlant

DT = ServoConfig().dt
#: Runs per round on each side of the peer comparison: ViSP's batches (each a run from the initial pose, its mean
#: time per iteration one sample, the median reported) and as many closed-loop runs of vsplan, the same statistic.
PEER_BATCHES = 20


def per_call_us(fn, n: int) -> float:
    """Median over 5 batches of the mean time per call (us)."""
    batches = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        batches.append((time.perf_counter() - t0) / n * 1e6)
    return float(np.median(batches))


def closed_loop(controller, case, settings: ServoSettings, repeats: int, compiled: bool = True):
    """The closed loop on the paper case ``repeats`` times with fresh ``controller()`` s.

    Returns
    -------
    control_us : ndarray
        Every frame's control step (twist + loop bookkeeping, :attr:`ServoResult.compute_time_s`), pooled (us).
    frame_us : list of float
        Per run: the whole projection-mode frame (plant + control + record), wall time over frames (us).
    plant_us : list of float
        Per run: the frame less the control steps (plant observe + apply + call overhead, us).
    result : ServoResult
        The last run.
    """
    times, frame_us, plant_us, r = [], [], [], None
    for _ in range(repeats):
        ctl = controller()
        plant = ProjectionPlant.from_case(case, dt=DT)
        t0 = time.perf_counter()
        r = run_servo(plant, ctl, settings, compiled=compiled)
        wall = time.perf_counter() - t0
        times.append(r.compute_time_s)
        frame_us.append(wall / (r.frame + 1) * 1e6)
        plant_us.append((wall - r.compute_time_s.sum()) / (r.frame + 1) * 1e6)
    return np.concatenate(times) * 1e6, frame_us, plant_us, r


def control_step(controller, case, settings: ServoSettings, repeats: int, suffix: str, figures: dict) -> None:
    """The closed loop on the paper case ``repeats`` times with fresh ``controller()`` s: the control step's
    median over the pooled frames (``control_step{suffix}_median_us``), the plant's cost, the whole frame, and
    ``twist`` alone."""
    t, frame_us, plant_us, r = closed_loop(controller, case, settings, repeats)
    frames, outcome = r.frame + 1, r.outcome
    print(f"  closed loop: {outcome.value} after {frames} frames, {repeats} runs pooled")
    print(
        f"  control step (twist + loop bookkeeping): median {np.median(t):.1f} us, "
        f"p90 {np.percentile(t, 90):.1f} us, max {t.max():.1f} us   [target <= 10 us]"
    )
    print(f"  whole frame (plant + control + record): {np.median(frame_us):.1f} us")
    print(f"  plant (ProjectionPlant observe + apply + call overhead): ~{np.median(plant_us):.1f} us per frame")
    _, readable_us, _, _ = closed_loop(controller, case, settings, repeats, compiled=False)
    print(f"  whole frame through the readable loop (compiled=False): {np.median(readable_us):.1f} us")
    figures[f"frame_readable{suffix}_us"] = float(np.median(readable_us))
    figures.update(
        {
            f"control_step{suffix}_median_us": float(np.median(t)),
            f"control_step{suffix}_p90_us": float(np.percentile(t, 90)),
            f"frame{suffix}_us": float(np.median(frame_us)),
            f"plant{suffix}_us_per_frame": float(np.median(plant_us)),
            f"control{suffix}_frames": int(frames),
        }
    )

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
    parser.add_argument("--peer", choices=["visp"], help="also time ViSP 3.5's IBVS iteration, interleaved (ratios)")
    parser.add_argument("--rounds", type=int, default=8, help="interleaved rounds with --peer (default 8)")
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
    if args.peer == "visp":
        inputs = methods.ControllerInputs(knowledge, case.s_goal, plan, servo)
        peer_visp(lambda: methods.make_controller("planned_known", inputs)[0], case, settings, args.rounds, figures)
    if not args.skip_rendered:
        rendered(figures)


def peer_visp(controller, case, settings: ServoSettings, rounds: int, figures: dict) -> None:
    """vsplan's loop against ViSP 3.5's IBVS iteration, interleaved round by round in this run.

    Each round times ViSP's whole iteration (projection of the four points, features, interaction matrix,
    ``vpServo::computeControlLaw``, ``vpSimulatorCamera``) for the current, desired and mean interaction
    matrix (``visp_peer/ibvs_peer.cpp``), then vsplan's closed loop on the same paper case (the planned law,
    default settings). The ratios are taken within each round (vsplan's median over ViSP's with the current
    interaction matrix, the tutorials' default) and their median over the rounds is reported, so that the
    machine's drift between rounds cancels.
    """
    binary, reason = build_peer()
    print(f"\npeer: ViSP ({reason})")
    figures["visp_available"] = binary is not None
    if binary is None:
        print("  skipped: no ratios")
        return
    gain = 0.5
    per_round: dict[str, list[float]] = {}
    for _ in range(rounds):
        for mode in MODES:
            out = run_peer(binary, mode, case.gMo, case.gMi, case.model_points, iterations=150,
                           batches=PEER_BATCHES, gain=gain, dt=DT)  # fmt: skip
            per_round.setdefault(f"visp_{mode}_iteration_us", []).append(out["iteration_us"])
            per_round.setdefault(f"visp_{mode}_control_law_us", []).append(out["control_law_us"])
        t, frame_us, _, _ = closed_loop(controller, case, settings, PEER_BATCHES)
        per_round.setdefault("vsplan_control_step_us", []).append(float(np.median(t)))
        per_round.setdefault("vsplan_frame_us", []).append(float(np.median(frame_us)))
    visp = np.asarray(per_round["visp_current_iteration_us"])
    frame_ratio = np.asarray(per_round["vsplan_frame_us"]) / visp
    control_ratio = np.asarray(per_round["vsplan_control_step_us"]) / visp
    print(f"  {rounds} interleaved rounds (medians over the rounds):")
    for name, values in per_round.items():
        print(f"    {name:32s} {np.median(values):8.2f} us   (rounds: {min(values):.2f}-{max(values):.2f})")
        figures[f"{name}_median"] = float(np.median(values))
    figures["frame_vs_visp_ratio"] = float(np.median(frame_ratio))
    figures["control_step_vs_visp_ratio"] = float(np.median(control_ratio))
    for mode in ("desired", "mean"):
        other = np.asarray(per_round[f"visp_{mode}_iteration_us"])
        figures[f"frame_vs_visp_{mode}_ratio"] = float(np.median(np.asarray(per_round["vsplan_frame_us"]) / other))
    print(
        f"  vsplan's whole frame / ViSP's whole iteration (current L): {figures['frame_vs_visp_ratio']:.2f}"
        f"   [target <= 1.0]\n"
        f"  vsplan's control step / ViSP's whole iteration (current L): {figures['control_step_vs_visp_ratio']:.2f}"
        f"   [target <= 0.5]"
    )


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
