"""Milliseconds per render and per render + detection + tracking, paper scene, 640x480 and 320x240.

Usage: ``python experiments/benchmarks/render_speed.py [--repeats N] [--supersample S] [--json]``
(``--json``: the table on stderr, one JSON object on stdout: ``render_ms_640x480_goal``, ``observe_ms_...``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _report import report

from vsplan.sim.scene import build_paper_scene
from vsplan.vision.blobs import detect_blobs


def _ms(fn, repeats: int) -> float:
    fn()  # warm-up
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return 1e3 * (time.perf_counter() - t0) / repeats


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--supersample", type=int, default=1)
    ap.add_argument("--robot", default="gantry")
    ap.add_argument("--json", action="store_true", help="print one JSON object of the figures (table on stderr)")
    args = ap.parse_args()
    with report(args.json) as figures:
        run(args, figures)


def run(args: argparse.Namespace, figures: dict) -> None:
    """Measure and print; the figures go into ``figures``."""
    print(f"robot={args.robot} supersample={args.supersample} repeats={args.repeats}")
    print(f"{'size':>9} {'pose':>5} {'render ms':>10} {'detect ms':>10} {'observe ms':>11}")
    for width, height in ((640, 480), (320, 240)):
        with build_paper_scene(width, height, robot=args.robot) as scene:
            plant = scene.make_plant(supersample=args.supersample, keep_images=False)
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
    np.set_printoptions()


if __name__ == "__main__":
    main()
