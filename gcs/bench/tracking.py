"""`rover-gcs bench tracking`: thesis chapter 6 on our closed loop (`gcs.closed_loop`).

(a) Table 6.1: controller hyper-parameter sweep on the winding path with ground-truth feedback.
(b) Framework grid (Figs. 6.2/6.5): controllers x filters x {gaussian, outliers, packet_loss},
    Table 6.2 parameters, N seeded trials each; the simulated pose gets process noise 1e-5 I
    per step, the observers assume Q = 1e-3 I (adaptive ones start from Lambda_0 = 1e-5 I).
(c) Improper prior Q (thesis 6.5, Figs. 6.7/6.8): every observer assumes Q = 1e-5 I.

All trials of one filter run as one batch (controllers x disturbances x trials). Prints the
thesis's values beside ours, a findings check, writes `--json` (contracts section 8) and plots
into `--plots DIR`.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path as FsPath
from typing import Any

import numpy as np

DISTURBANCES = ("gaussian", "outliers", "packet_loss")
THESIS_FILTERS = ("ekf", "ekf_iw", "ekf_b", "ekf_b_adp", "ekf_iw_adp")
CONTROLLER_ORDER = ("pure_pursuit", "stanley", "stanley_robust")
SWEEP = {"pure_pursuit": (0.1, 0.2, 0.5, 1.0, 1.5, 2.0, 3.0),
         "stanley": (0.1, 0.5, 1.0, 2.0, 5.0, 10.0, 15.0),
         "stanley_robust": (0.5, 1.0, 2.0, 5.0)}
SIM_PROCESS_NOISE = 1e-5   # Table 6.2 "process noise covariance" (x I), per 0.1 s step
PRIOR_Q = 1e-3             # Table 6.2 "prior process noise covariance"
SMALL_Q = 1e-5             # Table 6.2 Lambda_0 of EKF-B-adp; thesis 6.5 improper Q
OBS_R = 1e-3               # Table 6.2 observation noise covariance
ADAPTIVE = ("ekf_b_adp", "ekf_iw_adp")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trials", type=int, default=20, help="seeded trials per cell (default 20)")
    p.add_argument("--plots", default="runs/bench_tracking", metavar="DIR",
                   help="directory for the figures (default runs/bench_tracking/)")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--path", default="winding", help="path spec (gcs.paths.make_path)")
    p.add_argument("--filters", default=None,
                   help="comma list (default: every registered filter)")
    p.add_argument("--controllers", default=",".join(CONTROLLER_ORDER))
    p.add_argument("--vehicle", default="dcsc_rover")
    p.add_argument("--duration", type=float, default=100.0,
                   help="longest trial (s); Table 6.2: 100 s")
    p.add_argument("--skip", default="", help="comma list of parts to skip: sweep,grid,improper")


def _thesis_tables() -> dict:
    from rover_common.config import REPO_ROOT

    for cand in (REPO_ROOT.parent / "shared" / "reference" / "thesis_tables.yaml",
                 REPO_ROOT / "shared" / "reference" / "thesis_tables.yaml"):
        if cand.exists():
            import yaml

            return yaml.safe_load(cand.read_text(encoding="utf-8")) or {}
    return {}


def _thesis_sweep(tables: dict) -> dict:
    """{controller: {param: (rmse_orientation, rmse_lateral)}} from Table 6.1 (or built in)."""
    t = tables.get("table_6_1_controller_sweep")
    if not t:
        t = {"pure_pursuit": {0.1: [0.0959, 0.1054], 0.2: [0.0893, 0.1050], 0.5: [0.0814, 0.1044],
                              1.0: [0.1131, 0.1048], 1.5: [0.1912, 0.1181], 2.0: [0.2638, 0.1559],
                              3.0: [0.4245, 0.2876]},
             "stanley": {0.1: [0.0691, 0.1052], 0.5: [0.0699, 0.1038], 1.0: [0.0755, 0.1040],
                         2.0: [0.0789, 0.1044], 5.0: [0.0827, 0.1048], 10.0: [0.0845, 0.1048],
                         15.0: [0.0855, 0.1048]}}
    return {c: {float(k): tuple(v) for k, v in d.items()} for c, d in t.items()}


class _Progress:
    def __init__(self, label: str, stream=sys.stdout):
        self.label, self.stream, self.t0, self.last = label, stream, time.perf_counter(), -1

    def __call__(self, k: int, n: int) -> None:
        pct = int(100 * k / n) // 20 * 20
        if pct != self.last and self.stream.isatty():
            self.last = pct
            self.stream.write(f"\r  {self.label}: {pct:3d}% ")
            self.stream.flush()

    def done(self, extra: str = "") -> float:
        dt = time.perf_counter() - self.t0
        if self.stream.isatty():
            self.stream.write("\r")
        print(f"  {self.label}: {dt:5.1f} s {extra}", flush=True)
        return dt


# --- observers ----------------------------------------------------------------------------------

def filter_names() -> list[str]:
    from filters import registry

    names = list(getattr(registry, "FILTERS", None) or registry.names())
    return names


def make_observer(name: str, q: float, vehicle, maps):
    """An `Observer` for filter `name` with Table 6.2 parameters and assumed process noise q."""
    from filters import registry

    from ..closed_loop import Observer

    spec = registry.get(name)
    table = {"ekf_b": {"alpha0": 1.31, "beta0": 3.92, "i": 8.0},
             "ekf_b_adp": {"alpha0": 10.0, "beta0": 4.83, "nu0": 3.0, "i": 2.0},
             "ekf_iw": {"nu0": 14.9, "i": 10.0},
             "ekf_iw_adp": {"nuQ0": 17.6, "nuR0": 3.0, "i": 10.0}}.get(name, {})
    base = registry.default_params(name, vehicle) if _takes_vehicle(registry.default_params) \
        else registry.default_params(name)
    fields = set(type(base).__dataclass_fields__)
    kw = {k: v for k, v in table.items() if k in fields}
    kw.update(Q=(q, q, q), R=(OBS_R, OBS_R, OBS_R), model="kinematic",
              wheelbase_m=vehicle.l_f + vehicle.l_r)
    params = base.replace(**{k: v for k, v in kw.items() if k in fields})

    def input_fn(steer_pwm, throttle_pwm, delta_rad, v_mps):
        # the process model sees the commanded steering angle and speed (thesis 3.1.1)
        return np.stack([delta_rad, v_mps], axis=-1)

    return Observer(spec=spec, params=params, P0=np.eye(3) * 1e-4, input_fn=input_fn, name=name)


def _takes_vehicle(fn) -> bool:
    import inspect

    try:
        return len(inspect.signature(fn).parameters) >= 2
    except (TypeError, ValueError):
        return False


# --- parts --------------------------------------------------------------------------------------

def run_sweep(path, vehicle, cmap, controllers, duration_s, thesis) -> tuple[list, Any, list]:
    """Table 6.1 with ground-truth feedback: one deterministic trial per parameter."""
    from .. import controllers as ctl
    from ..closed_loop import TrialGroup, run_closed_loop
    from ..metrics import thesis_tracking_error

    groups, rows = [], []
    for c in controllers:
        key = ctl.SWEEP_PARAM[c]
        for val in SWEEP.get(c, ()):
            groups.append(TrialGroup(c, 1, ctl.controller_params(c, vehicle, **{key: val}),
                                     None, f"{c} {val}"))
            rows.append((c, val))
    prog = _Progress("sweep (Table 6.1, ground truth)")
    res = run_closed_loop(path, groups, vehicle, cmap=cmap, max_duration_s=duration_s,
                          progress=prog)
    prog.done(f"({len(groups)} runs)")
    lat, hd = res.rmse("lateral_m"), res.rmse("heading_rad")
    out = []
    for i, (c, val) in enumerate(rows):
        te = thesis_tracking_error(path, res.truth[i, :, :3])
        th = thesis.get(c, {}).get(float(val))
        out.append({"controller": c, "param": float(val), "rmse_lateral": float(lat[i]),
                    "rmse_orientation": float(hd[i]),
                    "emax_lateral": float(np.nanmax(np.abs(res.lateral_m[i]))),
                    "eq61_nearest_waypoint_rmse_xe": float(np.sqrt(np.nanmean(te[:, 0] ** 2))),
                    "eq61_nearest_waypoint_rmse_ye": float(np.sqrt(np.nanmean(te[:, 1] ** 2))),
                    "finished": bool(res.finished[i]),
                    "thesis_rmse_lateral": None if th is None else th[1],
                    "thesis_rmse_orientation": None if th is None else th[0]})
    return out, res, rows


def waypoint_spacing_study(path_spec: str, truth_pose: np.ndarray) -> list[dict]:
    """Eq. 6.1 verbatim (nearest waypoint) on one trajectory for several waypoint spacings."""
    from ..metrics import thesis_tracking_error, tracking_errors
    from ..paths import make_path

    out = []
    for ds in (0.05, 0.1, 0.2, 0.36, 0.5):
        p = _with_ds(path_spec, ds)
        te = thesis_tracking_error(p, truth_pose)
        ours = tracking_errors(p, truth_pose, s0=0.0)
        out.append({"ds_m": ds,
                    "rmse_xe_nearest_waypoint": float(np.sqrt(np.nanmean(te[:, 0] ** 2))),
                    "rmse_ye_nearest_waypoint": float(np.sqrt(np.nanmean(te[:, 1] ** 2))),
                    "rmse_lateral_interpolated": float(np.sqrt(np.nanmean(ours.lateral_m ** 2)))})
    return out


def _with_ds(path_spec: str, ds: float):
    from ..paths import make_path, path_from_spec

    p = path_from_spec(path_spec)
    name = path_spec.split(":")[0]
    if name in ("winding",):
        return make_path(f"sine:ds={ds}")
    if name in ("sine", "circle", "figure8"):
        sep = "," if ":" in path_spec else ":"
        return make_path(f"{path_spec}{sep}ds={ds}")
    from ..paths import resample

    return resample(p.xy, ds, p.closed, p.name)


def run_grid(path, vehicle, cmap, controllers, filters, n_trials, seed, duration_s, q_mode,
             label) -> tuple[dict, dict]:
    """One batched closed loop per filter: controllers x disturbances x trials.

    q_mode 'proper': Table 6.2 (Q = 1e-3 I, adaptive filters' prior 1e-5 I); 'improper': all
    1e-5 I. Returns (table {C: {D: {F: metrics}}}, kept results {F: ClosedLoopResult})."""
    from mocap_bridge.disturbances import load_disturbance

    from ..closed_loop import TrialGroup, run_closed_loop

    table: dict = {c: {d: {} for d in DISTURBANCES} for c in controllers}
    kept = {}
    dists = {d: load_disturbance(d) for d in DISTURBANCES}
    for fi, f in enumerate(filters):
        q = SMALL_Q if (q_mode == "improper" or f in ADAPTIVE) else PRIOR_Q
        obs = make_observer(f, q, vehicle, cmap.maps)
        groups = [TrialGroup(c, n_trials, None, dists[d], f"{c}/{d}")
                  for c in controllers for d in DISTURBANCES]
        # the same seeds for every filter: paired comparison across filters
        rng = np.random.default_rng([seed, 6 if q_mode == "proper" else 7])
        prog = _Progress(f"{label} [{fi + 1}/{len(filters)}] {f}")
        res = run_closed_loop(path, groups, vehicle, observer=obs, cmap=cmap, rng=rng,
                              max_duration_s=duration_s, process_noise_var=[SIM_PROCESS_NOISE] * 3,
                              progress=prog)
        lat, hd, est = res.rmse("lateral_m"), res.rmse("heading_rad"), res.rmse("estimate_xy")
        for gi, g in enumerate(groups):
            sl = res.group_slice(gi)
            c, d = g.label.split("/")
            inl = res.inlier_prob[sl]
            table[c][d][f] = {
                "rmse_lateral": float(np.mean(lat[sl])),
                "rmse_orientation": float(np.mean(hd[sl])),
                "rmse_lateral_median": float(np.median(lat[sl])),
                "emax_lateral": float(np.mean(np.nanmax(np.abs(res.lateral_m[sl]), axis=1))),
                "rmse_estimate_xy": float(np.mean(est[sl])),
                "finished_frac": float(np.mean(res.finished[sl])),
                "inlier_prob_mean": (float(np.nanmean(inl)) if np.isfinite(inl).any() else None),
            }
        kept[f] = res
        prog.done()
    return table, kept


# --- printing -----------------------------------------------------------------------------------

def _print_sweep(rows: list[dict]) -> None:
    print("\n(a) Table 6.1 controller sweep, ground-truth feedback "
          "(thesis: v_ref 0.5 m/s, 200 s; ours: v_ref 0.4 m/s, to the path end)")
    print(f"  {'controller':<15}{'param':>7} | {'RMSE lat [m]':>12} {'thesis':>7} | "
          f"{'RMSE psi [rad]':>14} {'thesis':>7} | {'eq6.1 x_e@wp':>12}")
    for r in rows:
        tl = "" if r["thesis_rmse_lateral"] is None else f"{r['thesis_rmse_lateral']:.4f}"
        to = "" if r["thesis_rmse_orientation"] is None else f"{r['thesis_rmse_orientation']:.4f}"
        print(f"  {r['controller']:<15}{r['param']:>7.2f} | {r['rmse_lateral']:>12.4f} {tl:>7} | "
              f"{r['rmse_orientation']:>14.4f} {to:>7} | {r['eq61_nearest_waypoint_rmse_xe']:>12.4f}")


def _print_grid(title: str, table: dict, filters) -> None:
    print(f"\n{title}: mean over trials of per-trial RMSE, lateral [m] / orientation [rad] "
          "(finished fraction)")
    for c, byd in table.items():
        print(f"  {c}")
        print("    " + f"{'filter':<12}" + "".join(f"{d:>26}" for d in DISTURBANCES))
        for f in filters:
            cells = []
            for d in DISTURBANCES:
                m = byd[d].get(f)
                cells.append("" if m is None else
                             f"{m['rmse_lateral']:.3f}/{m['rmse_orientation']:.3f} ({m['finished_frac']:.2f})")
            print("    " + f"{f:<12}" + "".join(f"{x:>26}" for x in cells))


def findings(sweep: list, grid: dict, improper: dict, filters) -> list[dict]:
    """The thesis's chapter-6 findings checked on our numbers."""
    out = []

    def add(name, ok, detail):
        out.append({"finding": name, "holds": bool(ok), "detail": detail})

    if sweep:
        best = min(r["rmse_lateral"] for r in sweep if r["controller"] in ("pure_pursuit", "stanley"))
        tuned = [r for r in sweep if (r["controller"], r["param"]) in
                 (("pure_pursuit", 0.1), ("stanley", 1.0), ("pure_pursuit", 0.5), ("stanley", 0.5))]
        worst_tuned = max((r["rmse_lateral"] for r in tuned), default=best)
        add("ground truth: lateral RMSE well below the thesis's ~0.104 m",
            worst_tuned < 0.05,
            f"ours {best:.4f}..{worst_tuned:.4f} m at l_d 0.1/0.5 m and k_c 0.5/1.0 vs thesis 0.1038..0.1054 m")
    for c, byd in grid.items():
        o = byd.get("outliers", {})
        if "ekf" in o and "ekf_b_adp" in o:
            a, b = o["ekf_b_adp"]["rmse_lateral"], o["ekf"]["rmse_lateral"]
            add(f"{c}: EKF-B-adp tracks better than EKF under outliers", a < b,
                f"lateral RMSE {a:.4f} vs {b:.4f} m")
    for c, byd in improper.items():
        for f in ("ekf_b", "ekf_iw"):
            vals = [byd[d][f] for d in DISTURBANCES if f in byd[d]]
            if not vals:
                continue
            lat = float(np.mean([v["rmse_lateral"] for v in vals]))
            fin = float(np.mean([v["finished_frac"] for v in vals]))
            proper = [grid.get(c, {}).get(d, {}).get(f, {}).get("rmse_lateral") for d in DISTURBANCES]
            proper = [p for p in proper if p is not None]
            pm = float(np.mean(proper)) if proper else float("nan")
            add(f"{c}: improper Q, non-adaptive {f} loses the path", lat > 0.3 or fin < 0.5,
                f"lateral RMSE {lat:.3f} m (proper Q: {pm:.3f} m), finished {fin:.2f}")
        for f in ADAPTIVE:
            vals = [byd[d][f] for d in DISTURBANCES if f in byd[d]]
            if vals:
                lat = float(np.mean([v["rmse_lateral"] for v in vals]))
                add(f"{c}: improper Q, adaptive {f} keeps tracking", lat < 0.1,
                    f"lateral RMSE {lat:.3f} m")
    if "stanley_robust" in grid:
        for base in ("pure_pursuit", "stanley"):
            if base not in grid:
                continue
            wins, total, ours_m, base_m = 0, 0, [], []
            for d in DISTURBANCES:
                for f in filters:
                    a = grid["stanley_robust"][d].get(f)
                    b = grid[base][d].get(f)
                    if a and b:
                        total += 1
                        wins += a["rmse_lateral"] < b["rmse_lateral"]
                        ours_m.append(a["rmse_lateral"])
                        base_m.append(b["rmse_lateral"])
            if total:
                add(f"stanley_robust beats {base} (lateral RMSE, proper Q)", wins > total / 2,
                    f"better in {wins}/{total} cells; mean {np.mean(ours_m):.4f} vs {np.mean(base_m):.4f} m")
    return out


# --- plots --------------------------------------------------------------------------------------

def _plots(dirpath: FsPath, path, cmap, vehicle, sweep_res, sweep_rows, grid, improper,
           kept, kept_imp, filters, controllers, n_trials) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sitl_rover.rc_maps import steady_speed, steady_turn, throttle_for_speed

    dirpath.mkdir(parents=True, exist_ok=True)
    files = []

    def save(fig, name):
        fp = dirpath / name
        fig.savefig(fp, dpi=110, bbox_inches="tight")
        plt.close(fig)
        files.append(str(fp))

    # Fig. 3.4: fitted RC maps against the dynamic model's steady state
    m = cmap.maps
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    su = np.linspace(1100, 1900, 17)
    vx, r = steady_turn(su, float(throttle_for_speed(0.4, vehicle)), vehicle)
    d_eff = np.arctan(vehicle.wheelbase * r / np.maximum(vx, 1e-6))
    ax[0].plot(su, d_eff, "o", label="dynamic model, steady state")
    ax[0].plot(su, m.steer_angle(su), "-", label=f"eq. 3.7 fit: k={m.k_delta:.3g} rad/us")
    ax[0].axvspan(*m.steer_fit_range, color="0.9", label="fit range")
    ax[0].set(xlabel="steering command [us]", ylabel="steady steering angle [rad]",
              title="(a) steering map")
    ax[0].legend(fontsize=8)
    tu = np.linspace(1500, 1900, 41)
    ax[1].plot(tu, steady_speed(tu, vehicle), "o", ms=3, label="dynamic model, steady state")
    ax[1].plot(tu, m.speed(tu), "-", label=f"eq. 3.6 fit: k={m.k_v:.3g} m/s/us")
    ax[1].axvspan(*m.throttle_fit_range, color="0.9", label="fit range")
    ax[1].axhline(0.4, color="k", lw=0.6, ls=":")
    ax[1].set(xlabel="throttle command [us]", ylabel="steady speed [m/s]",
              title="(b) throttle map")
    ax[1].set_ylim(bottom=-0.05)
    ax[1].legend(fontsize=8)
    save(fig, "fig3_4_rc_maps.png")

    # Table 6.1 trajectories
    if sweep_res is not None:
        fig, ax = plt.subplots(figsize=(10, 3.5))
        ax.plot(path.xy[:, 0], path.xy[:, 1], "k-", lw=2, alpha=0.3, label="path")
        for i, (c, val) in enumerate(sweep_rows):
            if (c, val) in (("pure_pursuit", 0.1), ("pure_pursuit", 3.0), ("stanley", 1.0),
                            ("stanley_robust", 1.0)):
                tr = sweep_res.truth[i]
                ax.plot(tr[:, 0], tr[:, 1], lw=1, label=f"{c} {val}")
        ax.set_aspect("equal")
        ax.legend(fontsize=7, ncol=3)
        ax.set(title="Ground-truth feedback (Table 6.1 sweep)", xlabel="x [m]", ylabel="y [m]")
        save(fig, "table6_1_trajectories.png")

    def bars(table, title, name):
        cs = [c for c in controllers if c in table]
        fig, axs = plt.subplots(2, len(cs), figsize=(5 * len(cs), 6), squeeze=False)
        w = 0.8 / max(1, len(filters))
        for j, c in enumerate(cs):
            for row, key, ylab in ((0, "rmse_lateral", "RMSE lateral [m]"),
                                   (1, "rmse_orientation", "RMSE orientation [rad]")):
                a = axs[row, j]
                for fi, f in enumerate(filters):
                    vals = [table[c][d].get(f, {}).get(key, np.nan) for d in DISTURBANCES]
                    a.bar(np.arange(3) + (fi - (len(filters) - 1) / 2) * w, vals, w, label=f)
                a.set_xticks(range(3), DISTURBANCES)
                a.set_yscale("log")
                a.set_ylabel(ylab)
                if row == 0:
                    a.set_title(c)
        axs[0, 0].legend(fontsize=7, ncol=2)
        fig.suptitle(title)
        save(fig, name)

    if grid:
        if "pure_pursuit" in grid:
            bars({"pure_pursuit": grid["pure_pursuit"]},
                 f"Fig. 6.2: pure pursuit, {n_trials} trials", "fig6_2_rmse_pure_pursuit.png")
        if "stanley" in grid:
            bars({"stanley": grid["stanley"]}, f"Fig. 6.5: Stanley, {n_trials} trials",
                 "fig6_5_rmse_stanley.png")
        bars(grid, f"Framework grid, all controllers, {n_trials} trials", "framework_rmse_all.png")
    if improper:
        bars(improper, "Fig. 6.7: improper assumed Q (1e-5 I)", "fig6_7_rmse_improper_q.png")

    def traj(res, gi_label, title, ax):
        gi = [g.label for g in res.groups].index(gi_label)
        i = int(res.group_slice(gi)[0])
        n = int(res.n_steps[i]) + 1
        ax.plot(path.xy[:, 0], path.xy[:, 1], "k-", lw=2, alpha=0.25, label="path")
        y = res.observation[i, :n]
        ax.plot(y[:, 0], y[:, 1], ".", ms=2, color="tab:red", alpha=0.5, label="observation")
        ax.plot(res.estimate[i, :n, 0], res.estimate[i, :n, 1], "-", lw=0.8, color="tab:orange",
                label="estimate")
        ax.plot(res.truth[i, :n, 0], res.truth[i, :n, 1], "-", lw=1.2, color="tab:blue",
                label="truth")
        st = res.stale[i, :n]
        if st.any():
            ax.plot(y[st, 0], y[st, 1], "kx", ms=6, label="stale frame")
        lim_y = max(1.5, float(np.nanmax(np.abs(path.xy[:, 1]))) + 0.7)
        ax.set_ylim(-lim_y, lim_y)
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=6, ncol=5, loc="lower left")

    def figpair(items, name, suptitle):
        fig, axs = plt.subplots(len(items), 1, figsize=(11, 3.2 * len(items)), squeeze=False)
        for a, (res, lab, t) in zip(axs[:, 0], items):
            traj(res, lab, t, a)
        fig.suptitle(suptitle)
        save(fig, name)

    if kept:
        items = [(kept[f], "pure_pursuit/outliers", f"pure pursuit, outliers, {f}")
                 for f in ("ekf", "ekf_b_adp") if f in kept and "pure_pursuit" in controllers]
        if items:
            figpair(items, "fig6_3_outliers_pure_pursuit.png", "Fig. 6.3")
        f = "ekf_b_adp" if "ekf_b_adp" in kept else next(iter(kept))
        if "pure_pursuit" in controllers:
            figpair([(kept[f], "pure_pursuit/packet_loss", f"pure pursuit, packet loss, {f}")],
                    "fig6_4_packet_loss_pure_pursuit.png", "Fig. 6.4")
        items = [(kept[f], f"{c}/outliers", f"{c}, outliers, {f}") for c in controllers]
        figpair(items, "fig6_6_controllers_outliers.png", "Fig. 6.6 (+ ours)")
    if kept_imp and "ekf_b" in kept_imp and "stanley" in controllers:
        figpair([(kept_imp["ekf_b"], "stanley/gaussian", "Stanley, gaussian, EKF-B, Q = 1e-5 I")],
                "fig6_8_improper_q_ekf_b_stanley.png", "Fig. 6.8")
    return files


# --- entry --------------------------------------------------------------------------------------

def run(args: argparse.Namespace) -> int:
    from sitl_rover.vehicle import load_vehicle

    from .. import controllers as ctl
    from ..cli import write_json
    from ..command_map import make_command_map
    from ..paths import make_path

    t0 = time.perf_counter()
    if args.trials < 1:
        print("rover-gcs bench tracking: --trials must be >= 1", file=sys.stderr)
        return 2
    vehicle = load_vehicle(args.vehicle)
    path = make_path(args.path)
    cmap = make_command_map(vehicle)
    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    for c in controllers:
        ctl.get(c)
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    tables = _thesis_tables()
    thesis_sweep = _thesis_sweep(tables)
    print(f"bench tracking: path {args.path} ({path.length:.1f} m, {path.n} waypoints at "
          f"{np.median(np.diff(path.s)):.3f} m), vehicle {vehicle.name}, v_ref 0.4 m/s, "
          f"dt 0.1 s, {args.trials} trials/cell", flush=True)

    sweep, sweep_res, sweep_rows, spacing = [], None, [], []
    if "sweep" not in skip:
        sweep, sweep_res, sweep_rows = run_sweep(path, vehicle, cmap, controllers,
                                                 max(args.duration, 1.5 * path.length / 0.4),
                                                 thesis_sweep)
        _print_sweep(sweep)
        i_best = next((i for i, r in enumerate(sweep_rows) if r == ("stanley", 1.0)), 0)
        spacing = waypoint_spacing_study(args.path, sweep_res.truth[i_best, :, :3])
        print("\n  Why the thesis's ~0.104 m: eq. 6.1 taken verbatim (error to the NEAREST WAYPOINT, "
              "component x_e, which the thesis calls lateral) on our Stanley k_c=1 trajectory:")
        for r in spacing:
            print(f"    waypoint spacing {r['ds_m']:.2f} m: x_e RMSE {r['rmse_xe_nearest_waypoint']:.4f} m,"
                  f" y_e RMSE {r['rmse_ye_nearest_waypoint']:.4f} m, interpolated lateral "
                  f"{r['rmse_lateral_interpolated']:.4f} m")

    filters: list[str] = []
    grid, improper, kept, kept_imp = {}, {}, {}, {}
    if not ({"grid", "improper"} <= skip):
        try:
            available = filter_names()
        except ImportError as e:
            print(f"\nfilters not available ({e}); skipping the framework grid", flush=True)
            available = []
        filters = ([f.strip() for f in args.filters.split(",")] if args.filters else available)
        filters = [f for f in filters if f in available]
    if filters and "grid" not in skip:
        print(f"\n(b) framework grid: {len(controllers)} controllers x {len(filters)} filters x "
              f"{len(DISTURBANCES)} disturbances x {args.trials} trials", flush=True)
        grid, kept = run_grid(path, vehicle, cmap, controllers, filters, args.trials, args.seed,
                              args.duration, "proper", "grid")
        _print_grid("(b) framework (Table 6.2; thesis Figs. 6.2/6.5 give bars only)", grid, filters)
    if filters and "improper" not in skip:
        print(f"\n(c) improper prior Q = {SMALL_Q:g} I for every observer (thesis 6.5)", flush=True)
        improper, kept_imp = run_grid(path, vehicle, cmap, controllers, filters, args.trials,
                                      args.seed, args.duration, "improper", "improper Q")
        _print_grid("(c) improper Q (thesis Fig. 6.7 gives bars only)", improper, filters)

    checks = findings(sweep, grid, improper, filters)
    if checks:
        print("\nfindings check (thesis chapter 6):")
        for c in checks:
            print(f"  [{'ok' if c['holds'] else 'NO'}] {c['finding']}: {c['detail']}")
    files = []
    if not args.no_plots:
        files = _plots(FsPath(args.plots), path, cmap, vehicle, sweep_res, sweep_rows, grid,
                       improper, kept, kept_imp, filters, controllers, args.trials)
        print(f"\nplots: {len(files)} files in {args.plots}/")
    elapsed = time.perf_counter() - t0
    result = {
        "controller_sweep": sweep,
        "framework": grid,
        "improper_q": improper,
        "elapsed_s": elapsed,
        "thesis": {"controller_sweep": [{"controller": c, "param": p, "rmse_lateral": v[1],
                                         "rmse_orientation": v[0]}
                                        for c, d in thesis_sweep.items() for p, v in d.items()]},
        "waypoint_spacing_study": spacing,
        "findings": checks,
        "setup": {"path": args.path, "path_length_m": path.length, "trials": args.trials,
                  "seed": args.seed, "controllers": controllers, "filters": filters,
                  "disturbances": list(DISTURBANCES), "v_ref_mps": 0.4, "dt_s": 0.1,
                  "max_duration_s": args.duration, "sim_process_noise_var": SIM_PROCESS_NOISE,
                  "prior_q": PRIOR_Q, "adaptive_prior_q": SMALL_Q, "improper_q": SMALL_Q,
                  "R": OBS_R},
        "plots": files,
    }
    print(f"elapsed {elapsed:.1f} s")
    write_json(args, result)
    return 0
