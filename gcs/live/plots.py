"""Plots of a live run (matplotlib, Agg): trajectory against the path, tracking errors and
commands over time, and the filter internals laid out as thesis Fig. 5.11 (observation noise,
||Q_t||, inlier probability with the classification threshold, estimation error of X).

Made to be read by a person: one colour per signal in every panel (`COLORS`); the truth is
drawn wide and translucent under the estimate, which is thin and dashed on top, so neither hides
the other; every axis has its quantity and unit; each figure's title names the run, the filter,
the controller and the trial's label (the disturbance); safety holds are shaded.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .runlog import RUN_LOG_NAME, SUMMARY_NAME, read_run_log

INLIER_THRESHOLD = 0.5
COLORS = {"path": "0.25", "mocap": "0.6", "estimate": "tab:blue", "truth": "tab:green",
          "command": "tab:purple", "feedback": "tab:orange", "hold": "tab:red", "threshold": "tab:red"}
PLOT_NAMES = ("trajectory.png", "errors.png", "filter.png")


def run_title(run_dir: Path, label: str = "") -> str:
    """'<name>: filter F, controller C, <label>' from the run's summary (if written)."""
    try:
        s = json.loads((Path(run_dir) / SUMMARY_NAME).read_text())
    except (OSError, ValueError):
        s = {}
    parts = [f"filter {s.get('filter', '?')}", f"controller {s.get('controller', '?')}"]
    if label:
        parts.append(label)
    if s.get("speedup"):
        parts.append(f"speedup {s['speedup']:g}")
    return f"{s.get('name', Path(run_dir).name)}: " + ", ".join(parts)


def plot_run(run_dir: str | Path, path=None, label: str = "") -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    d = read_run_log(run_dir / RUN_LOG_NAME)
    if len(d["t"]) < 2:
        return []
    title = run_title(run_dir, label)
    t = d["t"] - d["t"][0]
    have_truth = np.isfinite(d["truth_x"]).any()
    hold = np.asarray(d["action"]).astype(str) == "hold"
    est_ls = "--" if have_truth else "-"
    out = []

    fig, ax = plt.subplots(figsize=(10, 5))
    if path is not None:
        ax.plot(path.xy[:, 0], path.xy[:, 1], ls=":", lw=1.2, color=COLORS["path"], label="path", zorder=1)
    ok = d["mocap_valid"] > 0
    ax.plot(d["mocap_x"][ok], d["mocap_y"][ok], ".", ms=2.5, color=COLORS["mocap"], label="mocap", zorder=2)
    if have_truth:
        ax.plot(d["truth_x"], d["truth_y"], "-", lw=4, alpha=0.45, color=COLORS["truth"],
                label="truth (SITL)", zorder=3)
    ax.plot(d["est_x"], d["est_y"], ls=est_ls, lw=1.2, color=COLORS["estimate"], label="estimate", zorder=4)
    if hold.any():
        ax.plot(d["est_x"][hold], d["est_y"][hold], "x", ms=5, color=COLORS["hold"], label="safety hold", zorder=5)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"{title}\ntrajectory", fontsize=10)
    out.append(_save(fig, run_dir / "trajectory.png"))

    fig, axs = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    te = None
    if path is not None and have_truth:
        from gcs.metrics import tracking_errors

        te = tracking_errors(path, np.stack([d["truth_x"], d["truth_y"], d["truth_yaw"]], 1))
    axs[0].plot(t, d["lateral_m"], ls=est_ls, lw=1, color=COLORS["estimate"], label="of the estimate (controller's)", zorder=2)
    axs[1].plot(t, d["heading_err_rad"], ls=est_ls, lw=1, color=COLORS["estimate"], label="of the estimate (controller's)", zorder=2)
    if te is not None:
        axs[0].plot(t, te.lateral_m, "-", lw=3.5, alpha=0.5, color=COLORS["truth"], label="of the truth (SITL)", zorder=1)
        axs[1].plot(t, te.heading_rad, "-", lw=3.5, alpha=0.5, color=COLORS["truth"], label="of the truth (SITL)", zorder=1)
    axs[0].set_ylabel("lateral error (m)")
    axs[1].set_ylabel("heading error (rad)")
    axs[0].set_title("(a) lateral error to the path")
    axs[1].set_title("(b) heading error to the path tangent")
    axs[2].plot(t, d["steer_pwm"], "-", lw=1, color=COLORS["command"], label="steering command")
    axs[2].plot(t, d["throttle_pwm"], "-", lw=1.5, color=COLORS["command"], alpha=0.5, label="throttle command")
    if np.isfinite(d["servo1"]).any():
        axs[2].plot(t, d["servo1"], ":", lw=1, color=COLORS["feedback"], label="SERVO1 (vehicle report)")
        axs[2].plot(t, d["servo3"], ":", lw=1.5, color=COLORS["feedback"], alpha=0.6, label="SERVO3 (vehicle report)")
    axs[2].set_ylabel("servo PWM (µs)")
    axs[2].set_title("(c) commands and the vehicle's servo outputs")
    axs[2].set_xlabel("time since the first frame (s, mocap clock)")
    for a in axs:
        _shade_holds(a, t, hold)
        a.legend(loc="upper right", fontsize=7)
        a.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    out.append(_save(fig, run_dir / "errors.png"))

    fig, axs = plt.subplots(4, 1, figsize=(10, 10), sharex=True)
    if have_truth:
        noise = np.hypot(d["mocap_x"] - d["truth_x"], d["mocap_y"] - d["truth_y"])
        axs[0].set_ylabel("|mocap - truth| (m)")
    else:
        noise = np.hypot(d["mocap_x"] - d["est_x"], d["mocap_y"] - d["est_y"])
        axs[0].set_ylabel("|mocap - estimate| (m)")
    axs[0].plot(t, noise, ".", ms=2.5, color=COLORS["mocap"])
    axs[0].set_title("(a) observation noise")
    axs[1].semilogy(t, d["q_norm"], lw=1, color=COLORS["estimate"])
    axs[1].set_ylabel("||Q_t||_2 (log scale)")
    axs[1].set_title("(b) estimated process covariance")
    axs[2].plot(t, d["inlier_prob"], ".", ms=2.5, color=COLORS["estimate"], label="P(inlier) of the frame")
    axs[2].axhline(INLIER_THRESHOLD, color=COLORS["threshold"], lw=0.8, ls="--", label="classification threshold")
    axs[2].set_ylabel("P(inlier) (1)")
    axs[2].set_ylim(-0.05, 1.05)
    axs[2].set_title("(c) inlier probability")
    axs[2].legend(fontsize=7, loc="lower right")
    sx = np.sqrt(d["var_x"])
    if have_truth:
        axs[3].plot(t, d["est_x"] - d["truth_x"], lw=1, color=COLORS["estimate"], label="estimate - truth")
        axs[3].fill_between(t, -2 * sx, 2 * sx, color=COLORS["estimate"], alpha=0.15, lw=0, label="±2σ (filter)")
        axs[3].set_ylabel("X error (m)")
    else:
        axs[3].plot(t, sx, lw=1, color=COLORS["estimate"], label="σ_x (filter)")
        axs[3].set_ylabel("std X (m)")
    axs[3].legend(fontsize=7, loc="upper right")
    axs[3].set_title("(d) estimation error of X" + ("" if have_truth else " (no truth: the filter's σ)"))
    axs[3].set_xlabel("time since the first frame (s, mocap clock)")
    for a in axs:
        _shade_holds(a, t, hold)
        a.grid(alpha=0.3)
    fig.suptitle(f"{title}\nfilter internals (cf. thesis Fig. 5.11)", fontsize=10)
    out.append(_save(fig, run_dir / "filter.png"))
    return out


def _shade_holds(ax, t: np.ndarray, hold: np.ndarray) -> None:
    if not hold.any():
        return
    edges = np.flatnonzero(np.diff(np.r_[0, hold.astype(int), 0]))
    for k, (a, b) in enumerate(zip(edges[::2], edges[1::2])):
        ax.axvspan(t[a], t[min(b, len(t) - 1)], color=COLORS["hold"], alpha=0.12, lw=0,
                   label="safety hold" if k == 0 else None)


def _save(fig, p: Path) -> Path:
    fig.tight_layout()
    fig.savefig(p, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return p
