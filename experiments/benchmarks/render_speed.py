"""Milliseconds per render and per render + detection, full frame and region of interest, paper scene.

Part 1, per size (640x480, 320x240) and pose (goal, initial): the full frame's render, detection and
``observe`` (render + detection + tracking), as before. Part 2, on the paper case at 640x480: the frame the
plant renders while it tracks the marks (:mod:`vsplan.sim.roi_render`: the windows around them) against the
full frame, each with the blob detection, in interleaved rounds of the same run (the ratio is the median of
the rounds' ratios: the machine's speed drifts); the features of both images are compared bit for bit.

Usage: ``python experiments/benchmarks/render_speed.py [--repeats N] [--rounds R] [--supersample S] [--json]``
(``--json``: the table on stderr, one JSON object on stdout: ``render_ms_640x480_goal``, ...,
``roi_speedup_640x480_goal`` (full render + detection over windows render + detection),
``roi_features_equal_640x480_goal`` (bool), ``roi_area_fraction_640x480_goal``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _report import report

from vsplan.sim.rendering import DEFAULT_SUPERSAMPLE
from vsplan.sim.scene import build_paper_scene
from vsplan.vision.blobs import blob_centroids, detect_blobs


def _ms(fn, repeats: int) -> float:
    fn()  # warm-up
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return 1e3 * (time.perf_counter() - t0) / repeats


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=10, help="frames timed per measurement")
    ap.add_argument("--rounds", type=int, default=7, help="interleaved full / ROI rounds (part 2)")
    ap.add_argument("--supersample", type=int, default=DEFAULT_SUPERSAMPLE)
    ap.add_argument("--robot", default="gantry")
    ap.add_argument("--skip-full", action="store_true", help="part 2 only")
    ap.add_argument("--json", action="store_true", help="print one JSON object of the figures (table on stderr)")
    args = ap.parse_args()
    with report(args.json) as figures:
        if not args.skip_full:
            run(args, figures)
        run_roi(args, figures)


def run(args: argparse.Namespace, figures: dict) -> None:
    """Part 1: the full frame per size and pose; the figures go into ``figures``."""
    print(f"robot={args.robot} supersample={args.supersample} repeats={args.repeats}")
    print(f"{'size':>9} {'pose':>5} {'render ms':>10} {'detect ms':>10} {'observe ms':>11}")
    for width, height in ((640, 480), (320, 240)):
        with build_paper_scene(width, height, robot=args.robot) as scene:
            plant = scene.make_plant(supersample=args.supersample, keep_images=False, roi=False)
            for name, wMc, q0 in (("goal", scene.wMc_goal, scene.q_goal), ("init", scene.wMc_init, scene.q_init)):
                plant.move_camera_to(wMc, q0=q0)
                img = plant.render()
                render_ms = _ms(plant.render, args.repeats)
                detect_ms = _ms(lambda img=img: detect_blobs(img), args.repeats)
                plant.observe()
                observe_ms = _ms(plant.observe, args.repeats)
                assert plant.last_track is not None and plant.last_track.lost is None
                print(f"{width}x{height:<4} {name:>5} {render_ms:10.1f} {detect_ms:10.2f} {observe_ms:11.1f}")
                tag = f"{width}x{height}_{name}"
                figures.update({f"render_ms_{tag}": render_ms, f"detect_ms_{tag}": detect_ms,
                                f"observe_ms_{tag}": observe_ms})  # fmt: skip


def _features(img: np.ndarray) -> np.ndarray:
    """The blob centroids of an image in a fixed order (sorted by u, then v), shape (M, 2) px."""
    c = blob_centroids(detect_blobs(img))
    return c[np.lexsort((c[:, 1], c[:, 0]))]


def _interleaved(plant, wMc: np.ndarray, rounds: int, repeats: int) -> tuple[float, float, float]:
    """Median ms of full-frame and windowed render + detection over interleaved rounds, and the median ratio."""
    full_ms, roi_ms, ratios = [], [], []
    for _ in range(rounds):
        full_ms.append(_ms(lambda: detect_blobs(plant.render(wMc)), repeats))
        roi_ms.append(_ms(lambda: detect_blobs(plant.render(wMc, plant.detection_windows(wMc))), repeats))
        ratios.append(full_ms[-1] / roi_ms[-1])
    return float(np.median(full_ms)), float(np.median(roi_ms)), float(np.median(ratios))


def run_roi(args: argparse.Namespace, figures: dict) -> None:
    """Part 2: windows vs full frame (render + detection) on the paper case at 640x480, interleaved rounds."""
    print(f"\nregion of interest, paper case 640x480, {args.rounds} interleaved rounds of {args.repeats} frames")
    print(f"{'pose':>5} {'area':>6} {'full ms':>8} {'roi ms':>8} {'ratio':>6} {'features':>9}")
    with build_paper_scene(640, 480, robot=args.robot) as scene:
        plant = scene.make_plant(supersample=args.supersample, keep_images=False, roi=True)
        for name, wMc, q0 in (("goal", scene.wMc_goal, scene.q_goal), ("init", scene.wMc_init, scene.q_init)):
            plant.move_camera_to(wMc, q0=q0)
            plant.observe()  # start the tracks: the windows come from them
            wMc = plant.camera_pose()
            windows = plant.detection_windows(wMc)
            assert windows is not None, "the plant renders the full frame here (supersample 1, or most of it)"
            area = sum((b[2] - b[0]) * (b[3] - b[1]) for b in windows) / (640 * 480)
            equal = bool(np.array_equal(_features(plant.render(wMc)), _features(plant.render(wMc, windows))))
            f, r, q = _interleaved(plant, wMc, args.rounds, args.repeats)
            print(f"{name:>5} {area:6.3f} {f:8.1f} {r:8.1f} {q:6.2f} {'equal' if equal else 'DIFFER':>9}")
            tag = f"640x480_{name}"
            figures.update({f"roi_full_ms_{tag}": f, f"roi_ms_{tag}": r, f"roi_speedup_{tag}": q,
                            f"roi_features_equal_{tag}": equal, f"roi_area_fraction_{tag}": area})  # fmt: skip


if __name__ == "__main__":
    main()
