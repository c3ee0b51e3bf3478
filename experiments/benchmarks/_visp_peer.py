"""ViSP 3.5 as a peer of the loop benchmark: build and run ``visp_peer/ibvs_peer.cpp``.

Optional: nothing in vsplan depends on it. The harness is built with ``g++`` and ``pkg-config visp`` (Debian's
``libvisp-dev``) into ``visp_peer/build/`` the first time it is needed, and rebuilt when its source is newer.
:func:`build_peer` returns ``None`` with the reason when ViSP or the compiler is missing, so that a benchmark can
say so and skip the ratios.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent / "visp_peer"
SOURCE = HERE / "ibvs_peer.cpp"
BINARY = HERE / "build" / "ibvs_peer"
MODES = ("current", "desired", "mean")


def build_peer() -> tuple[Path | None, str]:
    """Compile the harness if needed.

    Returns
    -------
    binary : Path or None
        The executable, or None when it cannot be built.
    reason : str
        What was done ("built", "up to date") or why it cannot be built.
    """
    if shutil.which("pkg-config") is None or shutil.which("g++") is None:
        return None, "g++ or pkg-config not found"
    probe = subprocess.run(["pkg-config", "--modversion", "visp"], capture_output=True, text=True)
    if probe.returncode != 0:
        return None, "ViSP not found by pkg-config (apt-get install libvisp-dev)"
    if BINARY.exists() and BINARY.stat().st_mtime >= SOURCE.stat().st_mtime:
        return BINARY, f"ViSP {probe.stdout.strip()}, up to date"
    flags = subprocess.run(["pkg-config", "--cflags", "--libs", "visp"], capture_output=True, text=True)
    BINARY.parent.mkdir(exist_ok=True)
    cmd = ["g++", "-O2", "-std=c++17", str(SOURCE), "-o", str(BINARY), *flags.stdout.split()]
    built = subprocess.run(cmd, capture_output=True, text=True)
    if built.returncode != 0:
        return None, f"the harness did not compile: {built.stderr.strip().splitlines()[-1:]}"
    return BINARY, f"ViSP {probe.stdout.strip()}, built"


def run_peer(
    binary: Path,
    mode: str,
    gMo: np.ndarray,
    gMi: np.ndarray,
    oP: np.ndarray,
    *,
    iterations: int,
    batches: int,
    gain: float,
    dt: float,
) -> dict:
    """One run of the harness: ViSP's IBVS with the interaction matrix ``mode`` from ``gMi`` to the goal.

    Parameters
    ----------
    binary : Path
        From :func:`build_peer`.
    mode : {"current", "desired", "mean"}
        vpServo's interaction matrix type.
    gMo, gMi : ndarray, shape (4, 4)
        The target and the initial camera in the goal camera frame.
    oP : ndarray, shape (4, 3)
        The points in the target frame (m).
    iterations, batches : int
        Iterations per batch (each from ``gMi``), and batches (one timing sample each).
    gain : float
        ``lambda`` of ``v = -lambda L^+ (s - s*)`` (1/s).
    dt : float
        The simulated camera's sampling time (s).

    Returns
    -------
    dict
        The harness's JSON: ``iteration_us`` and ``control_law_us`` (medians over the batches), ...
    """
    numbers = np.concatenate([np.ravel(gMo), np.ravel(gMi), np.ravel(oP)])
    cmd = [str(binary), mode, str(iterations), str(batches), repr(gain), repr(dt), *map(repr, numbers.tolist())]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    # ViSP prints its own warnings ("Z = ...") on stdout; the result is the last line
    return json.loads(out.strip().splitlines()[-1])
