"""Milliseconds per render and per render + detection, full frame and region of interest, paper scene.

Part 1, per size (640x480, 320x240) and pose (goal, initial): the full frame's render, detection and
``observe`` (render + detection + tracking), as before. Part 2, on the paper case at 640x480: the frame the
plant renders while it tracks the marks (:mod:`vsplan.sim.roi_render`: the windows around them) against the
full frame, each with the blob detection, in interleaved rounds of the same run (the ratio is the median of
the rounds' ratios: the machine's speed drifts); the features of both images are compared bit for bit.

Usage: ``python experiments/benchmarks/render_speed.py [--repeats N] [--rounds R] [--supersample S] [--json]``
(``--json``: the table on stderr, one JSON object on stdout: ``render_ms_640x480_goal``, ...,
``roi_speedup_640x480_goal`` (full render + detection over windows render + detection),
``roi_render_speedup_640x480_goal`` (the renders alone),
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


def _interleaved(plant, wMc: np.ndarray, rounds: int, repeats: int) -> dict[str, float]:
    """Medians over interleaved rounds: ms of the full-frame and windowed render (+ detection), their ratios."""
    t: dict[str, list[float]] = {k: [] for k in ("full", "roi", "full_render", "roi_render")}
    for _ in range(rounds):
        t["full"].append(_ms(lambda: detect_blobs(plant.render(wMc)), repeats))
        t["roi"].append(_ms(lambda: detect_blobs(plant.render(wMc, plant.detection_windows(wMc))), repeats))
        t["full_render"].append(_ms(lambda: plant.render(wMc), repeats))
        t["roi_render"].append(_ms(lambda: plant.render(wMc, plant.detection_windows(wMc)), repeats))
    out = {k: float(np.median(v)) for k, v in t.items()}
    out["ratio"] = float(np.median(np.divide(t["full"], t["roi"])))
    out["render_ratio"] = float(np.median(np.divide(t["full_render"], t["roi_render"])))
    return out


def run_roi(args: argparse.Namespace, figures: dict) -> None:
    """Part 2: windows vs full frame (render + detection) on the paper case at 640x480, interleaved rounds."""
    print(f"\nregion of interest, paper case 640x480, {args.rounds} interleaved rounds of {args.repeats} frames")
    print(
        f"{'pose':>5} {'area':>6} {'full ms':>8} {'roi ms':>8} {'ratio':>6} {'render ms':>9} {'roi ms':>8} "
        f"{'ratio':>6} {'features':>9}   (ms: render + blob detection, then render alone)"
    )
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
            m = _interleaved(plant, wMc, args.rounds, args.repeats)
            print(f"{name:>5} {area:6.3f} {m['full']:8.1f} {m['roi']:8.1f} {m['ratio']:6.2f} "
                  f"{m['full_render']:9.1f} {m['roi_render']:8.1f} {m['render_ratio']:6.2f} "
                  f"{'equal' if equal else 'DIFFER':>9}")  # fmt: skip
            tag = f"640x480_{name}"
            figures.update(
                {
                    f"roi_{k}_{tag}": v
                    for k, v in (
                        ("full_ms", m["full"]),
                        ("ms", m["roi"]),
                        ("speedup", m["ratio"]),
                        ("render_full_ms", m["full_render"]),
                        ("render_ms", m["roi_render"]),
                        ("render_speedup", m["render_ratio"]),
                        ("features_equal", equal),
                        ("area_fraction", area),
                    )
                }
            )


if __name__ == "__main__":
    main()
