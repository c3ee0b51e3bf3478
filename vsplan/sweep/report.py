"""Sweep report: ``DIR/summary.md`` and PNG figures from ``DIR/trials.parquet``.

* success rate per method with Wilson 95 % score intervals (:func:`wilson_interval`);
* success rate vs the rotation angle of the displacement (bins), vs the target's tilt and size, and vs each
  calibration error / noise level that varies in the sweep;
* failure causes per method (``feature_lost`` / ``diverged`` / ``joint_limit`` / ``timeout`` /
  ``planning_failed`` / other), the planning failures by class (:func:`vsplan.planning.failure_class`), and
  every failure outcome with the first message of each (its cause).

Scenario-file rows that fail the acceptance (outcome ``invalid_scenario``) are not trials of any method: they
are counted on their own and left out of every rate.

Figures are drawn with matplotlib's Agg canvas (no pyplot, no global backend change).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from vsplan.planning import FAILURE_CLASSES
from vsplan.sweep.run import SWEEP_FILE, TRIALS_FILE
from vsplan.sweep.sweep_config import ALL_METHODS
from vsplan.sweep.trial import INVALID_SCENARIO, OUTCOME_CATEGORIES

#: Target columns the report breaks the success rate down by, with their labels.
TARGET_COLUMNS = {
    "tilt_deg": "target tilt (deg)",
    "side_mm": "target side (mm)",
    "distance_m": "target distance (m)",
}

#: Scenario columns the report breaks the success rate down by, with their labels.
CALIBRATION_COLUMNS = {
    "intrinsics_error": "relative intrinsics error",
    "d_star_error": "relative d* error",
    "hand_eye_translation_mm": "hand-eye translation error (mm)",
    "hand_eye_rotation_deg": "hand-eye rotation error (deg)",
    "noise_px": "pixel noise sigma (px)",
}


def wilson_interval(k: int, n: int, confidence_level: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``k / n``, from scipy.

    ``scipy.stats.binomtest(k, n).proportion_ci(method="wilson")``: ``(p + z^2 / 2n -+ z sqrt(p (1 - p) / n +
    z^2 / 4n^2)) / (1 + z^2 / n)`` with ``p = k / n``; unlike the normal approximation it stays inside [0, 1]
    and is not empty at ``k = 0`` or ``k = n``.

    Returns
    -------
    (float, float)
        Lower and upper bound; ``(nan, nan)`` for ``n = 0``.
    """
    from scipy.stats import binomtest

    if n <= 0:
        return (math.nan, math.nan)
    if not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    ci = binomtest(int(k), int(n)).proportion_ci(confidence_level=confidence_level, method="wilson")
    return (float(ci.low), float(ci.high))


def _methods_in(df: pd.DataFrame) -> list[str]:
    present = set(df["method"])
    return [m for m in ALL_METHODS if m in present] + sorted(present - set(ALL_METHODS))


def valid_rows(df: pd.DataFrame) -> pd.DataFrame:
    """The rows of trials whose scenario is valid (outcome not :data:`INVALID_SCENARIO`)."""
    return df[df["outcome"] != INVALID_SCENARIO]


def summary_table(df: pd.DataFrame) -> pd.DataFrame:
    """One row per method: trials, successes, rate, Wilson 95 % interval, outcome counts, medians.

    Rows of invalid scenario-file rows are left out (:func:`valid_rows`).

    Columns: ``method, trials, converged, success_rate, ci_low, ci_high``, one count per
    :data:`~vsplan.sweep.trial.OUTCOME_CATEGORIES` except ``converged``, then
    ``median_final_error_px``, ``median_sim_time_s`` and ``median_retreat_m`` (max camera-target distance
    minus the initial one) over the converged runs.
    """
    out = []
    df = valid_rows(df)
    for m in _methods_in(df):
        d = df[df["method"] == m]
        n = len(d)
        ok = d["outcome"] == "converged"
        k = int(ok.sum())
        lo, hi = wilson_interval(k, n)
        row: dict[str, Any] = {"method": m, "trials": n, "converged": k, "success_rate": k / n if n else math.nan,
                               "ci_low": lo, "ci_high": hi}  # fmt: skip
        cats = d["category"].value_counts()
        for c in OUTCOME_CATEGORIES[1:]:
            row[c] = int(cats.get(c, 0))
        conv = d[ok]
        row["median_final_error_px"] = float(conv["final_error_px"].median()) if k else math.nan
        row["median_sim_time_s"] = float(conv["sim_time_s"].median()) if k else math.nan
        retreat = conv["max_distance_m"] - conv["initial_distance_m"]
        row["median_retreat_m"] = float(retreat.median()) if k else math.nan
        out.append(row)
    return pd.DataFrame(out)


def _bins(values: pd.Series, max_levels: int = 8, n_bins: int = 6) -> tuple[pd.Series, list[str]] | None:
    """Group labels for a scenario column: its levels if few, else equal-width bins; None if constant."""
    v = values.astype(float)
    levels = np.unique(v.to_numpy())
    if len(levels) <= 1:
        return None
    if len(levels) <= max_levels:
        labels = [f"{x:g}" for x in levels]
        return v.map(lambda x: f"{x:g}"), labels
    edges = np.linspace(levels[0], levels[-1], n_bins + 1)
    idx = np.clip(np.searchsorted(edges, v.to_numpy(), side="right") - 1, 0, n_bins - 1)
    labels = [f"{edges[i]:.3g}-{edges[i + 1]:.3g}" for i in range(n_bins)]
    return pd.Series([labels[i] for i in idx], index=v.index), labels


def binned_success(df: pd.DataFrame, column: str) -> pd.DataFrame | None:
    """Success rate per method and level/bin of ``column``; None if the column is constant.

    Columns: ``method, bin, trials, converged, success_rate, ci_low, ci_high`` (bins in increasing order).
    Invalid scenario-file rows are left out.
    """
    df = valid_rows(df)
    if len(df) == 0:
        return None
    grouped = _bins(df[column])
    if grouped is None:
        return None
    labels, order = grouped
    rows = []
    for m in _methods_in(df):
        sel = df["method"] == m
        for b in order:
            d = df[sel & (labels == b)]
            n = len(d)
            k = int((d["outcome"] == "converged").sum())
            lo, hi = wilson_interval(k, n)
            rows.append({"method": m, "bin": b, "trials": n, "converged": k,
                         "success_rate": k / n if n else math.nan, "ci_low": lo, "ci_high": hi})  # fmt: skip
    return pd.DataFrame(rows)


#: Width (px) of the noise-level bins of :func:`noise_success` when the noise is drawn from a range.
NOISE_BIN_PX = 0.1


def _noise_labels(values: pd.Series, width: float = NOISE_BIN_PX) -> tuple[pd.Series, list[str]] | None:
    """Noise-level labels: the levels if at most 8, else bins ``[i w, (i + 1) w)`` px; None if constant."""
    v = values.astype(float)
    levels = np.unique(v.to_numpy())
    if len(levels) <= 1:
        return None
    if len(levels) <= 8:
        return v.map(lambda x: f"{x:g}"), [f"{x:g}" for x in levels]
    idx = np.floor(v.to_numpy() / width + 1e-9).astype(int)
    idx = np.minimum(idx, int(np.ceil(levels[-1] / width - 1e-9)) - 1)  # the top edge belongs to the last bin
    names = {i: f"{i * width:.2g}-{(i + 1) * width:.2g}" for i in range(int(idx.min()), int(idx.max()) + 1)}
    return pd.Series([names[i] for i in idx], index=v.index), list(names.values())


def noise_success(df: pd.DataFrame) -> pd.DataFrame | None:
    """Success and outcome classes per method and pixel-noise level (``noise_px``); None if the noise is constant.

    Levels when the sweep draws a few (``levels``), else :data:`NOISE_BIN_PX` bins. Columns: ``method, bin,
    trials, converged, success_rate, ci_low, ci_high`` (Wilson 95 %) and one count per
    :data:`~vsplan.sweep.trial.OUTCOME_CATEGORIES` except ``converged``. Invalid scenario-file rows are left out.
    """
    df = valid_rows(df)
    grouped = _noise_labels(df["noise_px"]) if len(df) and "noise_px" in df.columns else None
    if grouped is None:
        return None
    labels, order = grouped
    rows = []
    for m in _methods_in(df):
        for b in order:
            d = df[(df["method"] == m) & (labels == b)]
            n, k = len(d), int((d["outcome"] == "converged").sum())
            lo, hi = wilson_interval(k, n)
            row = {"method": m, "bin": b, "trials": n, "converged": k, "success_rate": k / n if n else math.nan,
                   "ci_low": lo, "ci_high": hi}  # fmt: skip
            cats = d["category"].value_counts()
            row.update({c: int(cats.get(c, 0)) for c in OUTCOME_CATEGORIES[1:]})
            rows.append(row)
    return pd.DataFrame(rows)


def _noise_md(b: pd.DataFrame) -> list[str]:
    """The success-vs-noise table and, per method, the failures per noise level."""
    md = [_binned_md(b, "pixel noise sigma (px)"), "", "Failures per noise level (outcome classes):", ""]
    fails = [c for c in OUTCOME_CATEGORIES[1:] if b[c].sum() > 0]
    if not fails:
        return md + ["No failures at any noise level."]
    md.append(_md_table(["method", "noise (px)", "trials", *fails],
                        [[r.method, r.bin, r.trials, *[getattr(r, c) for c in fails]]
                         for r in b.itertuples() if r.trials > r.converged]))  # fmt: skip
    return md


def _md_table(header: list[str], rows: list[list[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(x) for x in r) + " |" for r in rows]
    return "\n".join(lines)


def _pct(x: float) -> str:
    return "n/a" if not np.isfinite(x) else f"{100 * x:.1f}%"


def _num(x: float | None, fmt: str = ".3g") -> str:
    return "n/a" if x is None or not np.isfinite(x) else format(x, fmt)


def _figure(width: float = 7.0, height: float = 4.0) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=110)
    FigureCanvasAgg(fig)
    return fig


def _plot_success(table: pd.DataFrame, path: Path, title: str) -> None:
    fig = _figure()
    ax = fig.add_subplot()
    x = np.arange(len(table))
    rate = table["success_rate"].to_numpy()
    err = np.clip(np.vstack((rate - table["ci_low"].to_numpy(), table["ci_high"].to_numpy() - rate)), 0.0, None)
    ax.bar(x, 100 * rate, yerr=100 * err, capsize=4, color="tab:blue", alpha=0.8)
    ax.set_xticks(x, table["method"], rotation=30, ha="right")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.set_title(title + " (bars: Wilson 95 % interval)")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)


def _plot_binned(panels: list[tuple[str, pd.DataFrame]], path: Path, title: str) -> None:
    fig = _figure(6.5 * len(panels), 4.2)
    for i, (label, b) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1)
        order = list(dict.fromkeys(b["bin"]))
        x = np.arange(len(order))
        for m in dict.fromkeys(b["method"]):
            d = b[b["method"] == m].set_index("bin").reindex(order)
            ax.plot(x, 100 * d["success_rate"], marker="o", label=m)
            ax.fill_between(x, 100 * d["ci_low"], 100 * d["ci_high"], alpha=0.12)
        ax.set_xticks(x, order, rotation=30, ha="right")
        ax.set_xlabel(label)
        ax.set_ylabel("success rate (%)")
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
    fig.axes[0].legend(fontsize=7, loc="best")
    fig.suptitle(title + " (bands: Wilson 95 %)")
    fig.tight_layout()
    fig.savefig(path)


def failure_classes(df: pd.DataFrame) -> pd.DataFrame:
    """Every non-converged outcome per method, with its count and the first message (its cause).

    Planning failures are named by their class (``planning_failed:<class>``, :func:`vsplan.planning.failure_class`);
    invalid scenario-file rows are left out. Columns: ``method, category, outcome, trials, message``.
    """
    d = valid_rows(df)
    d = d[d["outcome"] != "converged"]
    if len(d) == 0:
        return pd.DataFrame(columns=["method", "category", "outcome", "trials", "message"])
    rows = []
    for m in _methods_in(d):
        dm = d[d["method"] == m]
        for (cat, outcome), g in dm.groupby(["category", "outcome"], sort=True):
            rows.append({"method": m, "category": cat, "outcome": outcome, "trials": len(g),
                         "message": str(g["message"].iloc[0])})  # fmt: skip
    return pd.DataFrame(rows)


def planning_failure_counts(df: pd.DataFrame) -> pd.DataFrame | None:
    """Planning failures per class (rows: every :data:`vsplan.planning.FAILURE_CLASSES` entry) and planned
    method (columns); None if no planned method ran. Invalid scenario-file rows are left out."""
    from vsplan.methods import get_method

    d = valid_rows(df)
    planned = [m for m in _methods_in(d) if _is_planned(m, get_method)]
    if not planned:
        return None
    cls = d["outcome"].where(d["category"] == "planning_failed", "").str.removeprefix("planning_failed:")
    counts = {m: [int(((d["method"] == m) & (cls == c)).sum()) for c in FAILURE_CLASSES] for m in planned}
    return pd.DataFrame(counts, index=list(FAILURE_CLASSES))


def goal_view_timeouts(df: pd.DataFrame) -> pd.DataFrame | None:
    """Per method with a timeout: the timeouts, and those where the measured desired image alone puts the camera
    beyond the pose tolerance (column ``goal_view_beyond_tolerance``). None when no timeout has that column
    (a sweep run before it existed) or no such timeout occurred."""
    d = valid_rows(df)
    if "goal_view_beyond_tolerance" not in d.columns:
        return None
    d = d[d["outcome"] == "timeout"]
    beyond = d["goal_view_beyond_tolerance"].fillna(False).astype(bool)
    if len(d) == 0 or not beyond.any():
        return None
    rows = {m: {"timeouts": int((d["method"] == m).sum()), "beyond": int(((d["method"] == m) & beyond).sum())}
            for m in _methods_in(d)}  # fmt: skip
    return pd.DataFrame.from_dict(rows, orient="index")


def _is_planned(method: str, get_method) -> bool:
    try:
        return bool(get_method(method).planned)
    except Exception:  # a method of another installation's registry: not known here
        return False


def _plot_failures(table: pd.DataFrame, path: Path) -> None:
    fig = _figure()
    ax = fig.add_subplot()
    y = np.arange(len(table))
    left = np.zeros(len(table))
    colors = {"converged": "tab:green", "feature_lost": "tab:orange", "diverged": "tab:red",
              "joint_limit": "tab:purple", "timeout": "tab:gray", "planning_failed": "tab:brown",
              "other": "black"}  # fmt: skip
    n = table["trials"].to_numpy(dtype=float)
    for c in OUTCOME_CATEGORIES:
        v = table["converged" if c == "converged" else c].to_numpy(dtype=float) / n * 100
        ax.barh(y, v, left=left, color=colors[c], label=c)
        left += v
    ax.set_yticks(y, table["method"])
    ax.invert_yaxis()
    ax.set_xlabel("share of trials (%)")
    ax.set_xlim(0, 100)
    ax.legend(fontsize=7, ncol=4, loc="upper center", bbox_to_anchor=(0.5, -0.15))
    ax.set_title("outcomes per method")
    fig.tight_layout()
    fig.savefig(path)


def write_report(out: str | Path) -> Path:
    """Write ``out/summary.md`` and the figures from ``out/trials.parquet`` (and ``out/sweep.json``).

    Returns
    -------
    Path
        ``out/summary.md``.
    """
    out = Path(out)
    df = pd.read_parquet(out / TRIALS_FILE)
    meta: dict[str, Any] = {}
    if (out / SWEEP_FILE).is_file():
        meta = json.loads((out / SWEEP_FILE).read_text())
    cfg = meta.get("config", {})
    name = cfg.get("name", out.name)
    table = summary_table(df)
    per_trial = df.drop_duplicates("trial")
    n_trials = len(per_trial)
    invalid = per_trial[per_trial["outcome"] == INVALID_SCENARIO]
    draws = int(per_trial["draws"].sum())
    md = [f"# Sweep `{name}`", ""]
    md.append(f"- mode: {cfg.get('mode', df['mode'].iloc[0])}, seed {cfg.get('seed', df['seed'].iloc[0])}, "
              f"{n_trials} trials x {len(table)} methods = {len(df)} runs")  # fmt: skip
    scen = (cfg.get("scenarios") or {}).get("file")
    if scen or len(invalid):
        where = f"`{Path(scen).name}`" if scen else "the scenario file"
        md.append(f"- scenarios: {n_trials} rows of {where}; {len(invalid)} fail the acceptance "
                  f"(outcome `{INVALID_SCENARIO}`, not redrawn, left out of every rate)")  # fmt: skip
        for r in invalid.itertuples():
            md.append(f"  - trial {r.trial}: {r.message}")
    else:
        rej = {c.removeprefix("rejected_"): int(per_trial[c].sum()) for c in per_trial.columns
               if c.startswith("rejected_")}  # fmt: skip
        md.append(f"- scenario acceptance: {n_trials} accepted of {draws} draws, rejection rate "
                  f"{_pct(1 - n_trials / draws) if draws else 'n/a'} (rejected: "
                  + ", ".join(f"{k} {v}" for k, v in rej.items()) + ")")  # fmt: skip
    runs = meta.get("runs", [])
    if runs:
        total_new = sum(r["new_trials"] for r in runs)
        last = next((r for r in reversed(runs) if r["new_trials"]), runs[-1])
        md.append(
            f"- runs: {len(runs)} ({total_new} trials run in total); last run that computed: "
            f"{last['new_trials']} trials on {last['workers']} workers in {last['wall_time_s']:.1f} s wall "
            f"({last['compute_time_s']:.1f} s computing, {_num(last['trials_per_s'], '.2f')} trials/s)"
        )
    md += ["", "## Success rate per method", ""]
    md.append(_md_table(
        ["method", "trials", "converged", "rate", "Wilson 95% CI", *OUTCOME_CATEGORIES[1:], "median final px",
         "median sim time (s)", "median retreat (m)"],
        [[r.method, r.trials, r.converged, _pct(r.success_rate), f"[{_pct(r.ci_low)}, {_pct(r.ci_high)}]",
          *[getattr(r, c) for c in OUTCOME_CATEGORIES[1:]], _num(r.median_final_error_px),
          _num(r.median_sim_time_s), _num(r.median_retreat_m)] for r in table.itertuples()],
    ))  # fmt: skip
    md += [
        "",
        "Success = `converged`: every feature within the pixel tolerance of the desired image *and* the "
        "camera within the pose tolerance of the goal; with pixel noise both averaged over the convergence window, "
        'the pose against the one the taught desired image implies (docs/DESIGN.md, "Convergence under noise"). '
        "Medians are over the converged runs.",
        "",
    ]
    md.append("![success rate](success_rate.png)")
    _plot_success(table, out / "success_rate.png", name)
    md += _scenario_md(df, out, name)
    md += _noise_and_calibration_md(df, out, name)
    md += _failures_md(df, table, out)
    path = out / "summary.md"
    path.write_text("\n".join(md) + "\n")
    return path


def _scenario_md(df: pd.DataFrame, out: Path, name: str) -> list[str]:
    """The sections of success vs rotation angle and vs the target's tilt, size and distance (+ figures)."""
    md = ["", "## Success rate vs rotation angle", ""]
    b = binned_success(df, "rotation_deg")
    if b is None:
        md.append(f"The rotation angle is fixed in this sweep ({df['rotation_deg'].iloc[0]:.1f} deg).")
    else:
        md.append(_binned_md(b, "rotation (deg)"))
        _plot_binned([("rotation angle of gRi (deg)", b)], out / "success_vs_rotation.png", name)
        md += ["", "![success vs rotation](success_vs_rotation.png)"]

    md += ["", "## Success rate vs target tilt, size and distance", ""]
    panels = []
    for col, label in TARGET_COLUMNS.items():
        b = binned_success(df, col) if col in df.columns else None
        if b is None:
            continue
        panels.append((label, b))
        md += [f"### {label}", "", _binned_md(b, label), ""]
    if panels:
        _plot_binned(panels, out / "success_vs_target.png", name)
        md.append("![success vs target](success_vs_target.png)")
    else:
        md.append("The target's tilt, size and distance are fixed in this sweep.")
    return md


def _noise_and_calibration_md(df: pd.DataFrame, out: Path, name: str) -> list[str]:
    """The sections of success vs pixel noise (:func:`noise_success`) and vs each calibration error (+ figures)."""
    md: list[str] = []
    nb = noise_success(df)
    if nb is not None:
        md += ["", "## Success rate vs pixel noise", ""]
        md += _noise_md(nb)
        _plot_binned([("pixel noise sigma (px)", nb)], out / "success_vs_noise.png", name)
        md += ["", "![success vs noise](success_vs_noise.png)"]

    md += ["", "## Success rate vs calibration error and noise", ""]
    panels = []
    for col, label in CALIBRATION_COLUMNS.items():
        b = binned_success(df, col) if col != "noise_px" or nb is None else None
        if b is None:
            continue
        panels.append((label, b))
        md += [f"### {label}", "", _binned_md(b, label), ""]
    if panels:
        _plot_binned(panels, out / "success_vs_calibration.png", name)
        md.append("![success vs calibration](success_vs_calibration.png)")
    else:
        fixed = ", ".join(f"{c} = {df[c].iloc[0]:g}" for c in CALIBRATION_COLUMNS if c != "noise_px" or nb is None)
        what = "calibration error (the noise: above)" if nb is not None else "calibration error or noise level"
        md.append(f"No {what} varies in this sweep ({fixed}).")
    return md


def _failures_md(df: pd.DataFrame, table: pd.DataFrame, out: Path) -> list[str]:
    """The failure-causes section: the outcome figure, planning failures by class, goal-view timeouts, messages."""
    md = ["", "## Failure causes", ""]
    _plot_failures(table, out / "failure_causes.png")
    md.append("![failure causes](failure_causes.png)")
    fc = failure_classes(df)
    classes = planning_failure_counts(df)
    if classes is not None:
        md += ["", "Planning failures by class (:func:`vsplan.planning.failure_class`; every class listed):", ""]
        md.append(_md_table(["class", *classes.columns], [[c, *map(int, r)] for c, r in classes.iterrows()]))
    gv = goal_view_timeouts(df)
    if gv is not None:
        md += [
            "",
            "Timeouts whose *measured desired image* alone defines a goal pose beyond the pose tolerance "
            "(`goal_view_beyond_tolerance`: the camera that sees that image exactly, "
            ":func:`vsplan.sweep.trial.goal_view_pose_error`): the image converges, the pose cannot.",
            "",
        ]
        md.append(_md_table(["method", "timeouts", "of which the desired image is beyond the tolerance"],
                            [[m, int(r.timeouts), int(r.beyond)] for m, r in gv.iterrows()]))  # fmt: skip
    if len(fc):
        md += ["", "Every failure outcome, with the first message of each (its cause):", ""]
        md.append(_md_table(["method", "outcome", "trials", "first message"],
                            [[r.method, r.outcome, r.trials, r.message[:160].replace("|", "/")]
                             for r in fc.itertuples()]))  # fmt: skip
    else:
        md += ["", "No failures."]
    return md


def _binned_md(b: pd.DataFrame, label: str) -> str:
    order = list(dict.fromkeys(b["bin"]))
    methods = list(dict.fromkeys(b["method"]))
    rows = []
    for bin_ in order:
        d = b[b["bin"] == bin_].set_index("method")
        rows.append([bin_, int(d["trials"].iloc[0])] + [
            f"{_pct(d.loc[m, 'success_rate'])} [{_pct(d.loc[m, 'ci_low'])}, {_pct(d.loc[m, 'ci_high'])}]"
            for m in methods
        ])  # fmt: skip
    return _md_table([label, "trials", *methods], rows)
