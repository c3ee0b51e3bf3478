"""The arm cases' figure: image trajectories next to the joint positions against their limits (T-RA 2002 style).

Left: the planned (thin) and executed (thick) image trajectories. Middle: every joint's position along the
plan, right: along the executed servo, both normalized to its range, ``(q - q_min) / (q_max - q_min)``, so
the limits are the lines 0 and 1 for every joint.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vsplan.stages.figures import COLORS, plot_trajectories, plt, save_figure


def joints_figure(
    path: Path,
    title: str,
    size: tuple[int, int],
    planned: np.ndarray | None,
    s: np.ndarray,
    s_init: np.ndarray,
    s_goal: np.ndarray,
    t: np.ndarray,
    q: np.ndarray,
    q_planned: np.ndarray | None,
    lower: np.ndarray,
    upper: np.ndarray,
    names: list[str],
) -> None:
    """Write the three-panel figure to ``path``.

    Parameters
    ----------
    planned : ndarray, shape (steps, N, 2) or None
        Planned image points (px).
    s : ndarray, shape (F, N, 2)
        Measured image points per servo frame (px).
    t : ndarray, shape (F,)
        Servo time (s).
    q : ndarray, shape (F, n)
        Executed joint positions (rad or m), NaN rows allowed.
    q_planned : ndarray, shape (steps, n) or None
        Joints along the plan.
    lower, upper : ndarray, shape (n,)
        Joint limits.
    names : list of str
        Joint names.
    """
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    plot_trajectories(axes[0], planned, size, "image: planned (thin), executed (thick)", s_init, s_goal)
    for j in range(s.shape[1]):
        axes[0].plot(s[:, j, 0], s[:, j, 1], color=COLORS[j % len(COLORS)], lw=2.4, alpha=0.5)
    span = upper - lower

    def panel(ax, x, Q, xlabel, what):
        for i in range(Q.shape[1]):
            ax.plot(x, (Q[:, i] - lower[i]) / span[i], color=COLORS[i % len(COLORS)], lw=1.3, label=names[i])
        ax.axhline(0.0, color="k", lw=1.2)
        ax.axhline(1.0, color="k", lw=1.2)
        ax.set_ylim(-0.1, 1.1)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("(q - q_min) / (q_max - q_min)")
        m = np.nanmin(np.minimum(Q - lower, upper - Q)) if np.isfinite(Q).any() else np.nan
        ax.set_title(f"joints {what}: min margin {m:.3f} rad", fontsize=10)
        ax.legend(loc="center right", fontsize=6)

    if q_planned is not None and len(q_planned):
        panel(axes[1], np.linspace(0.0, 1.0, len(q_planned)), q_planned, "plan step / steps", "along the plan")
    else:
        axes[1].set_axis_off()
    panel(axes[2], t, q, "t (s)", "executed")
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    save_figure(fig, path)
