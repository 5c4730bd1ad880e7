"""Plots of a live run (matplotlib, Agg): trajectory against the path, tracking errors over
time, and the filter internals laid out as thesis Fig. 5.11 (observation noise, ||Q_t||,
inlier probability with the classification threshold, estimation error of X)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .runlog import RUN_LOG_NAME, read_run_log

INLIER_THRESHOLD = 0.5


def plot_run(run_dir: str | Path, path=None) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    d = read_run_log(run_dir / RUN_LOG_NAME)
    if len(d["t"]) < 2:
        return []
    t = d["t"] - d["t"][0]
    have_truth = np.isfinite(d["truth_x"]).any()
    out = []

    fig, ax = plt.subplots(figsize=(9, 4.5))
    if path is not None:
        ax.plot(path.xy[:, 0], path.xy[:, 1], "k--", lw=1, label="path")
    ok = d["mocap_valid"] > 0
    ax.plot(d["mocap_x"][ok], d["mocap_y"][ok], ".", ms=2, color="0.6", label="mocap")
    if have_truth:
        ax.plot(d["truth_x"], d["truth_y"], "g-", lw=1.2, label="truth (SITL)")
    ax.plot(d["est_x"], d["est_y"], "b-", lw=1, label="estimate")
    hold = np.asarray(d["action"]).astype(str) == "hold"
    if hold.any():
        ax.plot(d["est_x"][hold], d["est_y"][hold], "rx", ms=4, label="safety hold")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("trajectory")
    out.append(_save(fig, run_dir / "trajectory.png"))

    fig, axs = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    axs[0].plot(t, d["lateral_m"], lw=1, label="lateral (controller, estimate)")
    if path is not None and have_truth:
        from gcs.metrics import tracking_errors

        te = tracking_errors(path, np.stack([d["truth_x"], d["truth_y"], d["truth_yaw"]], 1))
        axs[0].plot(t, te.lateral_m, lw=1, label="lateral (truth)")
        axs[1].plot(t, te.heading_rad, lw=1, label="heading (truth)")
    axs[1].plot(t, d["heading_err_rad"], lw=1, label="heading (controller)")
    axs[0].set_ylabel("m")
    axs[1].set_ylabel("rad")
    axs[2].plot(t, d["steer_pwm"], lw=1, label="steer cmd")
    axs[2].plot(t, d["throttle_pwm"], lw=1, label="throttle cmd")
    if np.isfinite(d["servo1"]).any():
        axs[2].plot(t, d["servo1"], lw=0.8, ls=":", label="SERVO1")
        axs[2].plot(t, d["servo3"], lw=0.8, ls=":", label="SERVO3")
    axs[2].set_ylabel("PWM (us)")
    axs[2].set_xlabel("t (s)")
    for a in axs:
        a.legend(loc="upper right", fontsize=7)
        a.grid(alpha=0.3)
    out.append(_save(fig, run_dir / "errors.png"))

    fig, axs = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    if have_truth:
        noise = np.hypot(d["mocap_x"] - d["truth_x"], d["mocap_y"] - d["truth_y"])
        axs[0].set_ylabel("|y - truth| (m)")
    else:
        noise = np.hypot(d["mocap_x"] - d["est_x"], d["mocap_y"] - d["est_y"])
        axs[0].set_ylabel("|y - estimate| (m)")
    axs[0].plot(t, noise, lw=0.8)
    axs[0].set_title("(a) observation noise")
    axs[1].semilogy(t, d["q_norm"], lw=1)
    axs[1].set_ylabel("||Q_t||_2")
    axs[1].set_title("(b) estimated process covariance")
    axs[2].plot(t, d["inlier_prob"], ".", ms=2)
    axs[2].axhline(INLIER_THRESHOLD, color="r", lw=0.8, ls="--", label="threshold")
    axs[2].set_ylabel("P(inlier)")
    axs[2].set_title("(c) inlier probability")
    axs[2].legend(fontsize=7)
    if have_truth:
        axs[3].plot(t, d["est_x"] - d["truth_x"], lw=1)
        axs[3].set_ylabel("X error (m)")
    else:
        axs[3].plot(t, np.sqrt(d["var_x"]), lw=1)
        axs[3].set_ylabel("std X (m)")
    axs[3].set_title("(d) estimation error of X")
    axs[3].set_xlabel("t (s)")
    for a in axs:
        a.grid(alpha=0.3)
    out.append(_save(fig, run_dir / "filter.png"))
    return out


def _save(fig, p: Path) -> Path:
    fig.tight_layout()
    fig.savefig(p, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return p
