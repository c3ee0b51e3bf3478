"""The mark detector's cost per 640x480 frame: start-up scan, tracked windows, and the old global-Otsu detector.

Frames of the paper scene (goal and initial pose) rendered at 640x480 and passed through the default sensor
model (:mod:`vsplan.sim.sensor`). Per frame: :func:`vsplan.vision.marks.detect_marks_startup` (the start of
tracking), :func:`vsplan.vision.marks.detect_marks_tracked` (one window per tracked mark, what every frame
after the first costs), :func:`vsplan.vision.blobs.detect_blobs` (one Otsu threshold over the frame, the
detector this replaces) and the sensor model itself; the ratios are of the same run.

Usage: ``python experiments/benchmarks/detect_speed.py [--repeats N] [--json]``
(``--json``: the table on stderr, one JSON object on stdout: ``startup_ms_goal``, ``tracked_ms_goal``,
``otsu_ms_goal``, ``otsu_over_tracked_goal``, ..., ``sensor_ms``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _report import report

from vsplan.sim.scene import build_paper_scene
from vsplan.sim.sensor import SensorModel
from vsplan.vision.blobs import detect_blobs, to_gray
from vsplan.vision.mark_tracking import MarkTracker
from vsplan.vision.marks import detect_marks_startup, detect_marks_tracked


def _ms(fn, repeats: int) -> float:
    fn()  # warm-up
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return 1e3 * (time.perf_counter() - t0) / repeats


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--json", action="store_true", help="print one JSON object of the figures (table on stderr)")
    args = ap.parse_args()
    with report(args.json) as figures:
        run(args, figures)


def run(args: argparse.Namespace, figures: dict) -> None:
    """Measure and print; the figures go into ``figures``."""
    sensor = SensorModel()
    rng = np.random.default_rng(0)
    print(f"640x480, default sensor model, repeats={args.repeats}")
    print(
        f"{'pose':>5} {'start-up ms':>12} {'tracked ms':>11} {'otsu ms':>8} {'otsu/start-up':>14} {'otsu/tracked':>13}"
    )
    with build_paper_scene(640, 480) as scene:
        plant = scene.make_plant(keep_images=False)
        for name, wMc, q0 in (("goal", scene.wMc_goal, scene.q_goal), ("init", scene.wMc_init, scene.q_init)):
            plant.move_camera_to(wMc, q0=q0)
            gray = sensor.expose(to_gray(plant.render()).astype(np.float32), 0.0, rng)
            ref, _ = plant.projected_marks()
            tracker = MarkTracker(4, gate=plant.tracker.gate)
            assert tracker.initialize(detect_marks_startup(gray), ref).lost is None
            centers, halves = tracker.windows()
            startup = _ms(lambda g=gray: detect_marks_startup(g), args.repeats)
            tracked = _ms(lambda g=gray, c=centers, h=halves: detect_marks_tracked(g, c, h), args.repeats)
            otsu = _ms(lambda g=gray: detect_blobs(g), args.repeats)
            print(
                f"{name:>5} {startup:12.2f} {tracked:11.2f} {otsu:8.2f} {otsu / startup:14.2f} {otsu / tracked:13.2f}"
            )
            figures.update({f"startup_ms_{name}": startup, f"tracked_ms_{name}": tracked, f"otsu_ms_{name}": otsu,
                            f"otsu_over_startup_{name}": otsu / startup,
                            f"otsu_over_tracked_{name}": otsu / tracked})  # fmt: skip
        frame = to_gray(plant.render()).astype(np.float32)
        sensor_ms = _ms(lambda: sensor.expose(frame, 0.0, rng), args.repeats)
    print(f"sensor model (expose) {sensor_ms:.2f} ms per frame")
    figures["sensor_ms"] = sensor_ms


if __name__ == "__main__":
    main()
