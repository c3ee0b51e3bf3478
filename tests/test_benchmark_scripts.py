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
