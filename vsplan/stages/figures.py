"""Paper-style figures (matplotlib, headless PNG): the four panels of the paper's Figures 5-7, Figure 4(a)/(b)
(the initial and desired images) and Figure 4c (planned trajectories)."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

COLORS = ["tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:gray"]


def save_figure(fig, path: Path, dpi: int = 110) -> None:
    """Write ``fig`` to ``path`` atomically (``<path>.partial``, then renamed) and close it.

    A reader never sees a half-written PNG; an interrupted write leaves only the ``.partial``.
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    try:
        fig.savefig(tmp, dpi=dpi, format=path.suffix.lstrip(".") or "png")
        os.replace(tmp, path)
    finally:
        plt.close(fig)


def _image_axes(ax: Axes, size: tuple[int, int], title: str) -> None:
    w, h = size
    ax.add_patch(plt.Rectangle((0, 0), w, h, fill=False, lw=1.5, color="k"))
    ax.set_xlim(-0.25 * w, 1.25 * w)
    ax.set_ylim(1.25 * h, -0.25 * h)  # v down, as in the image
    ax.set_aspect("equal")
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    ax.set_title(title, fontsize=10)


def plot_trajectories(
    ax: Axes, traj: np.ndarray, size: tuple[int, int], title: str, s_init=None, s_goal=None, silhouettes=None
) -> None:
    """Image trajectories of N points, shape (steps, N, 2) px, with the image border.

    The axes show the image plus a quarter of its size around it, widened (up to 3 image sizes) to show
    trajectories that leave the image (Figure 4c). ``silhouettes``: occluder silhouettes (list of (M, 2) px
    polygons, e.g. at a few camera poses along the run), drawn as grey patches.
    """
    _image_axes(ax, size, title)
    for i, poly in enumerate(silhouettes or []):
        ax.add_patch(
            plt.Polygon(
                poly, closed=True, color="0.4", alpha=0.18, lw=0.6, label="occluder silhouettes" if i == 0 else None
            )
        )
    if traj is not None and len(traj) and np.isfinite(traj).any():
        w, h = size
        lo = np.clip(np.nanmin(traj.reshape(-1, 2), axis=0), [-3 * w, -3 * h], None)
        hi = np.clip(np.nanmax(traj.reshape(-1, 2), axis=0), None, [4 * w, 4 * h])
        ax.set_xlim(min(-0.25 * w, lo[0] - 0.05 * w), max(1.25 * w, hi[0] + 0.05 * w))
        ax.set_ylim(max(1.25 * h, hi[1] + 0.05 * h), min(-0.25 * h, lo[1] - 0.05 * h))
    if traj is not None and len(traj):
        for j in range(traj.shape[1]):
            ax.plot(traj[:, j, 0], traj[:, j, 1], color=COLORS[j % len(COLORS)], lw=1.2)
    if s_init is not None:
        ax.plot(s_init[:, 0], s_init[:, 1], "o", mfc="none", mec="k", ms=6, label="initial")
    if s_goal is not None:
        ax.plot(s_goal[:, 0], s_goal[:, 1], "x", color="k", ms=7, label="desired")
    if s_init is not None or s_goal is not None:
        ax.legend(loc="lower right", fontsize=7)


def four_panel_figure(
    path: Path,
    title: str,
    size: tuple[int, int],
    planned: np.ndarray | None,
    followed: np.ndarray,
    t: np.ndarray,
    twist: np.ndarray,
    error: np.ndarray,
    s_init: np.ndarray,
    s_goal: np.ndarray,
    error_label: str = "s - s* (px)",
    silhouettes: list | None = None,
    note: str | None = None,
) -> None:
    """The paper's panels: (a) planned, (b) followed trajectories, (c) velocities (cm/s, deg/s), (d) pixel error.

    Parameters
    ----------
    planned : ndarray, shape (steps, N, 2) or None
    followed : ndarray, shape (F, N, 2)
        Measured features per frame (px).
    t : ndarray, shape (F,)
        Simulated time (s).
    twist : ndarray, shape (F, 6)
        Camera screw (m/s, rad/s).
    error : ndarray, shape (F, 2N)
        Pixel error per coordinate (px).
    silhouettes : list of ndarray, each (M, 2), optional
        Occluder silhouettes (px) drawn in panels (a) and (b) (:func:`plot_trajectories`).
    note : str, optional
        A line written in panel (d) (e.g. the sensor model's centroid noise, :func:`sensor_note`).
    """
    fig, axes = plt.subplots(2, 2, figsize=(11, 8.5))
    if planned is None:
        _image_axes(axes[0, 0], size, "(a) planned trajectories: none (classical servo)")
    else:
        plot_trajectories(axes[0, 0], planned, size, "(a) planned trajectories", s_init, s_goal, silhouettes)
    plot_trajectories(axes[0, 1], followed, size, "(b) followed trajectories", s_init, s_goal, silhouettes)
    ax = axes[1, 0]
    ok = np.all(np.isfinite(twist), axis=1)
    names = ["vx (cm/s)", "vy (cm/s)", "vz (cm/s)", "wx (deg/s)", "wy (deg/s)", "wz (deg/s)"]
    scale = np.array([100, 100, 100, 180 / np.pi, 180 / np.pi, 180 / np.pi])
    for i in range(6):
        ax.plot(t[ok], twist[ok, i] * scale[i], label=names[i], lw=1.0, ls="-" if i < 3 else "--")
    ax.set_xlabel("t (s)")
    ax.set_title("(c) camera velocities (cm/s and deg/s)", fontsize=10)
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    ax = axes[1, 1]
    for i in range(error.shape[1]):
        ax.plot(t, error[:, i], lw=0.9, color=COLORS[(i // 2) % len(COLORS)], ls="-" if i % 2 == 0 else "--")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("px")
    ax.set_title(f"(d) error on pixel coordinates, {error_label}", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(handles=error_legend_handles(error.shape[1] // 2), fontsize=7, ncol=2, loc="upper right")
    if note:
        ax.text(
            0.02,
            0.02,
            note,
            transform=ax.transAxes,
            fontsize=7,
            va="bottom",
            ha="left",
            bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "0.7"},
        )
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure(fig, path)


def sensor_note(noise_px: list | None, frames: int | None = None) -> str | None:
    """Panel (d)'s line on the camera's sensor model: the centroid noise at rest per mark (px, std), or None.

    Parameters
    ----------
    noise_px : list of (std u, std v) per mark, or None
        ``metrics["centroid_noise_px"]`` (servo.mcap's ``vsplan.sensor`` record).
    frames : int, optional
        Frames it was measured over.
    """
    if not noise_px:
        return None
    per_mark = ", ".join(f"{max(u, v):.3f}" for u, v in noise_px)
    over = f", {frames} frames" if frames else ""
    return f"centroid noise at rest (sensor model{over}):\n{per_mark} px std per mark"


def error_legend_handles(n_points: int) -> list[Line2D]:
    """Legend of panel (d): one color per point, solid for the u coordinate, dashed for v."""
    handles = [Line2D([], [], color=COLORS[j % len(COLORS)], lw=1.5, label=f"point {j}") for j in range(n_points)]
    handles += [
        Line2D([], [], color="k", lw=1.0, ls="-", label="u"),
        Line2D([], [], color="k", lw=1.0, ls="--", label="v"),
    ]
    return handles


def images_figure(
    path: Path,
    title: str,
    image_init: np.ndarray,
    image_goal: np.ndarray,
    s_init: np.ndarray,
    s_goal: np.ndarray,
) -> None:
    """Figure 4(a)/(b): the initial and desired camera images with the measured points.

    Parameters
    ----------
    image_init, image_goal : ndarray of uint8, shape (H, W, 3)
        The rendered initial and desired images (RGB), as logged in ``plan.mcap``.
    s_init, s_goal : ndarray, shape (N, 2)
        The measured initial and desired image points (px).
    """
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6))
    for ax, img, pts, name in (
        (axes[0], image_init, s_init, "(a) initial image"),
        (axes[1], image_goal, s_goal, "(b) desired image"),
    ):
        ax.imshow(img)
        for j, (u, v) in enumerate(pts):
            ax.plot(u, v, "+", color=COLORS[j % len(COLORS)], ms=10, mew=1.5)
            ax.annotate(
                f"{j}", (u, v), xytext=(6, -6), textcoords="offset points", color=COLORS[j % len(COLORS)], fontsize=9
            )
        ax.set_xlabel("u (px)")
        ax.set_ylabel("v (px)")
        ax.set_title(name, fontsize=10)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure(fig, path)


def trajectories_figure(path: Path, title: str, size: tuple[int, int], traj: np.ndarray, s_init, s_goal) -> None:
    """One panel of planned image trajectories (Figure 4c: planned without the repulsive potential)."""
    fig, ax = plt.subplots(figsize=(6.5, 5.5))
    plot_trajectories(ax, traj, size, title, s_init, s_goal)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure(fig, path)
