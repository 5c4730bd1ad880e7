"""`rover-gcs bench tracking`: thesis chapter 6 on our closed loop (`gcs.closed_loop`).

(a) Table 6.1: controller hyper-parameter sweep on the winding path with ground-truth feedback.
(b) Framework grid (Figs. 6.2/6.5): controllers x filters x {gaussian, outliers, packet_loss},
    Table 6.2 parameters, N seeded trials each; the simulated pose gets process noise 1e-5 I
    per step, the observers assume Q = 1e-3 I (adaptive ones start from Lambda_0 = 1e-5 I).
(c) Improper prior Q (thesis 6.5, Figs. 6.7/6.8): every observer assumes Q = 1e-5 I.

The grid and the improper-Q cells run as one batch (modes x filters x controllers x
disturbances x trials; each filter steps its own trials, every filter sees the same noise).
Prints the thesis's values beside ours and a findings check, writes `--json` (contracts
section 8) and plots into `--plots DIR`.

Differences from the thesis, on purpose: v_ref = 0.4 m/s (contracts; the model's top speed is
0.49 m/s, so Table 6.1's 0.5 m/s is unreachable); trials run to the path end (capped at
`--duration`, Table 6.2's 100 s) instead of 200 s; the tracking error is eq. 6.1 against the
interpolated path (`gcs.metrics`), and the sweep also reports eq. 6.1 verbatim (nearest
waypoint) to show where the thesis's ~0.104 m floor comes from. Pure pursuit runs at Table
6.2's l_d = 0.1 m and at Table 6.1's pick 0.5 m (`pure_pursuit_ld0.5`): 0.1 m is shorter than
the CoG-rear-axle distance (0.11 m) and its gain 2L/l_d^2 = 66 rad/m saturates the steering on
any estimate noise. The thesis gives the grid as bar charts only, so no numbers are printed
beside ours there.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path as FsPath
from typing import Any

import numpy as np

from rover_common.cli import POSITIVE, add_flag, int_range

DISTURBANCES = ("gaussian", "outliers", "packet_loss")
THESIS_FILTERS = ("ekf", "ekf_iw", "ekf_b", "ekf_b_adp", "ekf_iw_adp")
CONTROLLER_CONFIGS = {
    "pure_pursuit": ("pure_pursuit", {}),                        # Table 6.2: l_d = 0.1 m
    "pure_pursuit_ld0.5": ("pure_pursuit", {"lookahead_m": 0.5}),  # Table 6.1's pick (6.2.3)
    "stanley": ("stanley", {}),                                  # Table 6.2: k_c = 1.0
    "stanley_robust": ("stanley_robust", {}),                    # ours
}
CONTROLLER_ORDER = ("pure_pursuit", "pure_pursuit_ld0.5", "stanley")
SWEEP = {"pure_pursuit": (0.1, 0.2, 0.5, 1.0, 1.5, 2.0, 3.0),
         "stanley": (0.1, 0.5, 1.0, 2.0, 5.0, 10.0, 15.0),
         "stanley_robust": (0.5, 1.0, 2.0, 5.0)}
SIM_PROCESS_NOISE = 1e-5   # Table 6.2 "process noise covariance" (x I), per 0.1 s step
PRIOR_Q = 1e-3             # Table 6.2 "prior process noise covariance"
SMALL_Q = 1e-5             # Table 6.2 Lambda_0 of EKF-B-adp; thesis 6.5 improper Q
OBS_R = 1e-3               # Table 6.2 observation noise covariance
ADAPTIVE = ("ekf_b_adp", "ekf_iw_adp")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trials", type=int_range(1, 10**6), default=20, help="seeded trials per cell (default 20)")
    p.add_argument("--plots", default="runs/bench_tracking", metavar="DIR",
                   help="directory for the figures (default runs/bench_tracking/)")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument("--seed", type=int_range(0, 2**32 - 1), default=0, help="base seed of the noise draws")
    p.add_argument("--path", default="winding", help="path spec (gcs.paths.make_path)")
    p.add_argument("--filters", default=None,
                   help="comma list (default: every registered filter)")
    p.add_argument("--controllers", default=",".join(CONTROLLER_ORDER),
                   help="comma list of " + ", ".join(CONTROLLER_CONFIGS)
                   + f" (default {','.join(CONTROLLER_ORDER)})")
    p.add_argument("--vehicle", default="dcsc_rover", help="vehicle profile name or YAML")
    add_flag(p, "--duration-s", "--duration", dest="duration", type=POSITIVE, default=100.0,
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
        pct = int(100 * k / n) // 10 * 10
        if pct == self.last or pct >= 100:
            return
        self.last = pct
        el = time.perf_counter() - self.t0
        if self.stream.isatty():
            self.stream.write(f"\r  {self.label}: {pct:3d}% ({el:.0f} s) ")
            self.stream.flush()
        elif pct in (20, 40, 60, 80):
            print(f"  {self.label}: {pct}% of the steps ({el:.0f} s)", flush=True)

    def done(self, extra: str = "") -> float:
        dt = time.perf_counter() - self.t0
        if self.stream.isatty():
            self.stream.write("\r")
        print(f"  {self.label}: {dt:5.1f} s {extra}", flush=True)
        return dt


# --- observers ----------------------------------------------------------------------------------

def filter_names() -> list[str]:
    from filters import registry

    return list(registry.names())


def make_observer(name: str, q: float, vehicle_name: str):
    """An `Observer` for filter `name`: the registry's closed-loop defaults (Table 6.2, process
    model eq. 3.9 on the PWM commands, R = 1e-3 I) with the assumed process noise ``q I``."""
    from filters import registry

    from ..closed_loop import Observer

    spec = registry.get(name)
    params = registry.default_params(name, vehicle=vehicle_name).replace(Q=(q, q, q))
    input_fn = None
    if params.model == "kinematic":
        def input_fn(steer_pwm, throttle_pwm, delta_rad, v_mps):
            return np.stack([delta_rad, v_mps], axis=-1)
    return Observer(spec=spec, params=params, P0=np.eye(3) * 1e-4, input_fn=input_fn, name=name)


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


def run_grid(path, vehicle, vehicle_name, cmap, ckeys, filters, n_trials, seed, duration_s,
             modes=("proper", "improper")) -> tuple[dict, Any]:
    """Every cell of the framework grid and the improper-Q experiment in ONE batched loop.

    Mode 'proper': Table 6.2 (assumed Q = 1e-3 I; the adaptive filters start from
    Lambda_0 = 1e-5 I); 'improper': every filter assumes 1e-5 I. A cell (controller, disturbance,
    trial) sees the same noise for every filter and mode (paired comparison). Returns
    ({mode: {C: {D: {F: metrics}}}}, ClosedLoopResult) with group labels mode/filter/C/D.
    """
    from mocap_bridge.disturbances import load_disturbance

    from .. import controllers as ctl
    from ..closed_loop import TrialGroup, run_closed_loop

    dists = {d: load_disturbance(d) for d in DISTURBANCES}
    cparams = {c: ctl.controller_params(CONTROLLER_CONFIGS[c][0], vehicle,
                                        **CONTROLLER_CONFIGS[c][1]) for c in ckeys}
    groups = []
    for mode in modes:
        for f in filters:
            q = SMALL_Q if (mode == "improper" or f in ADAPTIVE) else PRIOR_Q
            obs = make_observer(f, q, vehicle_name)
            for ci, c in enumerate(ckeys):
                for di, d in enumerate(DISTURBANCES):
                    groups.append(TrialGroup(CONTROLLER_CONFIGS[c][0], n_trials, cparams[c],
                                             dists[d], f"{mode}/{f}/{c}/{d}", observer=obs,
                                             seed=(seed, ci, di)))
    prog = _Progress(f"{len(modes)} modes x {len(filters)} filters x {len(ckeys)} controllers x "
                     f"{len(DISTURBANCES)} disturbances x {n_trials} trials = "
                     f"{sum(g.n_trials for g in groups)} closed loops")
    res = run_closed_loop(path, groups, vehicle, cmap=cmap, rng=np.random.default_rng(seed),
                          max_duration_s=duration_s, process_noise_var=[SIM_PROCESS_NOISE] * 3,
                          progress=prog)
    prog.done()
    lat, hd, est = res.rmse("lateral_m"), res.rmse("heading_rad"), res.rmse("estimate_xy")
    tables: dict = {m: {c: {d: {} for d in DISTURBANCES} for c in ckeys} for m in modes}
    for gi, g in enumerate(groups):
        sl = res.group_slice(gi)
        mode, f, c, d = g.label.split("/")
        inl = res.inlier_prob[sl]
        tables[mode][c][d][f] = {
            "rmse_lateral": float(np.mean(lat[sl])),
            "rmse_orientation": float(np.mean(hd[sl])),
            "rmse_lateral_median": float(np.median(lat[sl])),
            "emax_lateral": float(np.mean(np.nanmax(np.abs(res.lateral_m[sl]), axis=1))),
            "rmse_estimate_xy": float(np.mean(est[sl])),
            "finished_frac": float(np.mean(res.finished[sl])),
            "inlier_prob_mean": (float(np.nanmean(inl)) if np.isfinite(inl).any() else None),
            # share of delivered frames the observer (almost) ignored, and the longest such run
            "ignored_frac": _ignored_frac(inl),
            "ignored_longest_s": _ignored_longest_s(inl, 0.1),
        }
    return tables, res


def _ignored_frac(inl: np.ndarray):
    ok = np.isfinite(inl)
    return float(np.mean(inl[ok] < 0.1)) if ok.any() else None


def _ignored_longest_s(inl: np.ndarray, dt_s: float):
    """Mean over trials of the longest stretch (s) of delivered frames weighted < 0.1."""
    if not np.isfinite(inl).any():
        return None
    out = []
    for row in inl:
        w = row[np.isfinite(row)]  # nothing delivered: neither breaks nor extends a stretch
        b = np.concatenate([[0], (w < 0.1).astype(np.int8), [0]])
        d = np.diff(b)
        starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
        out.append(float(np.max(ends - starts, initial=0)) * dt_s)
    return float(np.mean(out))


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
    """The thesis's chapter-6 findings checked on our numbers (one line each)."""
    out = []

    def add(name, ok, detail):
        out.append({"finding": name, "holds": bool(ok), "detail": detail})

    def tracks(cell):
        return cell is not None and cell["finished_frac"] >= 0.9

    if sweep:
        sel = [r for r in sweep if (r["controller"], r["param"]) in
               (("pure_pursuit", 0.1), ("pure_pursuit", 0.5), ("stanley", 0.5), ("stanley", 1.0))]
        if sel:
            lo = min(r["rmse_lateral"] for r in sel)
            hi = max(r["rmse_lateral"] for r in sel)
            add("ground truth: lateral RMSE well below the thesis's ~0.104 m", hi < 0.05,
                f"ours {lo:.4f}..{hi:.4f} m (l_d 0.1/0.5 m, k_c 0.5/1.0) vs thesis 0.1038..0.1054 m;"
                " eq. 6.1 verbatim against waypoints 0.36 m apart gives ~0.104 m on our trajectory")
    for c, byd in grid.items():
        o = byd.get("outliers", {})
        if "ekf" in o and "ekf_b_adp" in o:
            a, b = o["ekf_b_adp"], o["ekf"]
            if not (tracks(a) or tracks(b)):
                add(f"{c}: EKF-B-adp vs EKF under outliers", False,
                    f"neither tracks (finished {a['finished_frac']:.2f}/{b['finished_frac']:.2f}):"
                    " l_d = 0.1 m pure pursuit loses the path on noisy estimates")
                continue
            add(f"{c}: EKF-B-adp tracks better than EKF under outliers",
                a["rmse_lateral"] < b["rmse_lateral"],
                f"lateral RMSE {a['rmse_lateral']:.4f} vs {b['rmse_lateral']:.4f} m, "
                f"estimate {a['rmse_estimate_xy']:.4f} vs {b['rmse_estimate_xy']:.4f} m")
    for c, byd in improper.items():
        if not all(tracks(grid.get(c, {}).get(d, {}).get("ekf_b_adp")) for d in DISTURBANCES):
            continue  # a controller that loses the path anyway says nothing about Q
        for f in ("ekf_b", "ekf_iw"):
            vals = [byd[d][f] for d in DISTURBANCES if f in byd[d]]
            if not vals:
                continue
            lat = float(np.mean([v["rmse_lateral"] for v in vals]))
            fin = float(np.mean([v["finished_frac"] for v in vals]))
            inl = [v["inlier_prob_mean"] for v in vals if v["inlier_prob_mean"] is not None]
            proper = [grid.get(c, {}).get(d, {}).get(f, {}).get("rmse_lateral") for d in DISTURBANCES]
            proper = [p for p in proper if p is not None]
            pm = float(np.mean(proper)) if proper else float("nan")
            ign = [v.get("ignored_longest_s") for v in vals if v.get("ignored_longest_s") is not None]
            add(f"{c}: improper Q, non-adaptive {f} ignores observations and loses the path",
                lat > 0.3 or fin < 0.5,
                f"lateral RMSE {lat:.3f} m (proper Q {pm:.3f} m, x{lat / pm:.1f}), finished "
                f"{fin:.2f}, mean inlier weight {np.mean(inl) if inl else float('nan'):.2f}, "
                f"longest stretch of ignored frames {np.mean(ign) if ign else float('nan'):.1f} s")
        for f in ADAPTIVE:
            vals = [byd[d][f] for d in DISTURBANCES if f in byd[d]]
            if vals:
                lat = float(np.mean([v["rmse_lateral"] for v in vals]))
                add(f"{c}: improper Q, adaptive {f} keeps tracking", lat < 0.05,
                    f"lateral RMSE {lat:.3f} m")

        def ratio(f):
            a = [byd[d][f]["rmse_lateral"] for d in DISTURBANCES if f in byd[d]]
            b = [grid.get(c, {}).get(d, {}).get(f, {}).get("rmse_lateral") for d in DISTURBANCES]
            b = [x for x in b if x]
            return float(np.mean(a) / np.mean(b)) if a and b else float("nan")

        nonad = [ratio(f) for f in ("ekf_b", "ekf_iw") if f in filters]
        ad = [ratio(f) for f in ADAPTIVE if f in filters]
        if nonad and ad:
            add(f"{c}: improper Q hurts the non-adaptive robust filters more than the adaptive",
                min(nonad) > max(ad),
                "lateral RMSE improper/proper: " + ", ".join(
                    f"{f} x{ratio(f):.2f}" for f in ("ekf_b", "ekf_iw", *ADAPTIVE) if f in filters)
                + " (the collapse of thesis Fig. 6.8 needs a larger model discrepancy than"
                  " ours: the observers' eq. 3.9 maps are fitted to this simulator)")
    if "stanley_robust" in grid:
        for base in ("pure_pursuit_ld0.5", "stanley"):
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
           res, filters, controllers, n_trials) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rover_model.rc_maps import steady_speed, steady_turn, throttle_for_speed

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
        pps = {k: grid[k] for k in ("pure_pursuit", "pure_pursuit_ld0.5") if k in grid}
        if pps:
            bars(pps,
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
        fig, axs = plt.subplots(len(items), 1, figsize=(11, 2.3 * len(items) + 0.6), squeeze=False)
        for a, (lab, t) in zip(axs[:, 0], items):
            traj(res, lab, t, a)
        fig.suptitle(suptitle)
        save(fig, name)

    if res is not None:
        labels = {g.label for g in res.groups}

        def have(*labs):
            return all(l in labels for l in labs)

        pp = "pure_pursuit_ld0.5" if "pure_pursuit_ld0.5" in controllers else "pure_pursuit"
        items = [(f"proper/{f}/{pp}/outliers", f"{pp}, outliers, {f}") for f in ("ekf", "ekf_b_adp")]
        if have(*(l for l, _ in items)):
            figpair(items, "fig6_3_outliers_pure_pursuit.png", "Fig. 6.3")
        f = "ekf_b_adp" if "ekf_b_adp" in filters else filters[0]
        lab = f"proper/{f}/{pp}/packet_loss"
        if have(lab):
            figpair([(lab, f"{pp}, packet loss, {f}")], "fig6_4_packet_loss_pure_pursuit.png",
                    "Fig. 6.4")
        items = [(f"proper/{f}/{c}/outliers", f"{c}, outliers, {f}") for c in controllers]
        if have(*(l for l, _ in items)):
            figpair(items, "fig6_6_controllers_outliers.png", "Fig. 6.6")
        lab = "improper/ekf_b/stanley/gaussian"
        if have(lab):
            figpair([(lab, "Stanley, gaussian, EKF-B, assumed Q = 1e-5 I")],
                    "fig6_8_improper_q_ekf_b_stanley.png", "Fig. 6.8")
    return files


# --- entry --------------------------------------------------------------------------------------

def run(args: argparse.Namespace) -> int:
    from rover_common.jsonout import write_json
    from rover_model.vehicle import load_vehicle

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
        if c not in CONTROLLER_CONFIGS:
            from rover_common.config import ConfigError

            raise ConfigError(f"unknown controller '{c}' (available: {', '.join(CONTROLLER_CONFIGS)})")
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    tables = _thesis_tables()
    thesis_sweep = _thesis_sweep(tables)
    print(f"bench tracking: path {args.path} ({path.length:.1f} m, {path.n} waypoints at "
          f"{np.median(np.diff(path.s)):.3f} m), vehicle {vehicle.name}, v_ref 0.4 m/s, "
          f"dt 0.1 s, {args.trials} trials/cell", flush=True)

    sweep, sweep_res, sweep_rows, spacing = [], None, [], []
    if "sweep" not in skip:
        sweep, sweep_res, sweep_rows = run_sweep(path, vehicle, cmap,
                                                 sorted({CONTROLLER_CONFIGS[c][0] for c in controllers},
                                                        key=list(SWEEP).index),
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
    grid, improper, res = {}, {}, None
    modes = tuple(m for m, part in (("proper", "grid"), ("improper", "improper"))
                  if part not in skip)
    if modes:
        try:
            available = filter_names()
        except ImportError as e:
            print(f"\nfilters not available ({e}); skipping the framework grid", flush=True)
            available = []
        filters = ([f.strip() for f in args.filters.split(",")] if args.filters else available)
        filters = [f for f in filters if f in available]
    if filters and modes:
        print(f"\n(b) framework grid (Table 6.2) and (c) improper prior Q = {SMALL_Q:g} I "
              f"(thesis 6.5), one batched loop:", flush=True)
        tabs, res = run_grid(path, vehicle, args.vehicle, cmap, controllers, filters, args.trials,
                             args.seed, args.duration, modes)
        grid, improper = tabs.get("proper", {}), tabs.get("improper", {})
        if grid:
            _print_grid("(b) framework (Table 6.2; thesis Figs. 6.2/6.5 give bars only)", grid,
                        filters)
        if improper:
            _print_grid("(c) improper Q (thesis Fig. 6.7 gives bars only)", improper, filters)

    checks = findings(sweep, grid, improper, filters)
    if checks:
        print("\nfindings check (thesis chapter 6):")
        for c in checks:
            print(f"  [{'ok' if c['holds'] else 'NO'}] {c['finding']}: {c['detail']}")
    files = []
    if not args.no_plots:
        files = _plots(FsPath(args.plots), path, cmap, vehicle, sweep_res, sweep_rows, grid,
                       improper, res, filters, controllers, args.trials)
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
