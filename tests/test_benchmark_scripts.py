"""Every benchmark script takes ``--json`` and prints one JSON object of named figures (table on stderr)."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "experiments" / "benchmarks"


def test_every_benchmark_script_has_a_json_flag():
    scripts = sorted(p for p in BENCH.glob("*.py") if not p.name.startswith("_"))
    assert {p.name for p in scripts} >= {"plan_speed.py", "render_speed.py", "servo_speed.py", "sweep_scaling.py"}
    for p in scripts:
        flags = {
            a.value
            for n in ast.walk(ast.parse(p.read_text()))
            if isinstance(n, ast.Call) and getattr(n.func, "attr", "") == "add_argument"
            for a in n.args
            if isinstance(a, ast.Constant)
        }
        assert "--json" in flags, p.name


def test_json_output_is_one_object_of_named_figures(tmp_path):
    out = subprocess.run([sys.executable, str(BENCH / "servo_speed.py"), "--skip-rendered", "--repeats", "1",
                          "--json"], capture_output=True, text=True, timeout=300, check=True)  # fmt: skip
    figures = json.loads(out.stdout)  # stdout holds only the JSON object; the table went to stderr
    assert figures["control_step_median_us"] > 0 and figures["twist_us"] > 0
    assert figures["control_step_paper_law_median_us"] > 0 and figures["twist_paper_law_us"] > 0
    assert "control step" in out.stderr


def test_the_visp_peer_runs_ibvs_as_the_law_says():
    """The peer harness (ViSP 3.5, optional) runs the classical law ``v = -lambda L^+ e``: from a small
    displacement with the current interaction matrix the error decays as ``exp(-lambda k dt)`` (exp(-2) = 0.1353
    at lambda = 0.5 /s, dt = 0.04 s, k = 100; measured 0.13533, the simulated camera integrating the twist
    exactly; 1 % allows for the second-order terms of the displacement). Skipped where ViSP is not installed."""
    import numpy as np
    import pytest

    sys.path.insert(0, str(BENCH))
    from _visp_peer import build_peer, run_peer

    from vsplan.cases import paper_case
    from vsplan.geometry import make_pose, rotvec_to_matrix

    binary, reason = build_peer()
    if binary is None:
        pytest.skip(reason)
    case = paper_case()
    gMi = make_pose(rotvec_to_matrix([0.0, 0.0, np.deg2rad(2.0)]), [0.01, 0.005, 0.0])
    oP = case.model_points
    gP = oP + case.gMo[:3, 3]
    iP = (gP - gMi[:3, 3]) @ gMi[:3, :3]  # iMg applied to the goal-frame points
    e0 = np.linalg.norm(iP[:, :2] / iP[:, 2:] - gP[:, :2] / gP[:, 2:])
    out = run_peer(binary, "current", case.gMo, gMi, oP, iterations=100, batches=1, gain=0.5, dt=0.04)
    assert out["min_iterations_run"] == 100
    assert out["final_error_normalized"] / e0 == pytest.approx(np.exp(-0.5 * 100 * 0.04), rel=0.01)
