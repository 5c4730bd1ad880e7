"""`rover-gcs bench observers`: thesis chapter 5, 3 scenarios x 3 disturbances x all filters.

Scenarios (thesis 5.3, 5.4, 5.5): ``kinematic`` (kinematic dataset, bicycle process model,
Q = 1e-6 I), ``identified_small_q`` and ``identified_large_q`` (identified-model dataset, RC
kinematic process model eq. 3.9, Q = 1e-5 I and 1e-3 I); R = 1e-3 I. The thesis filters use the
thesis's tuned parameters of each cell (Tables 5.3/5.6/5.8), ours (`ekf_aqr`), WoLF and the EKF
one fixed set. Every filter starts at the true initial state with P0 = 1e-3 I.

Metrics (eq. 5.1/5.2) on the X-Y position: per trial RMSE and EMax over the steps, then the mean
and median over trials; ``us_per_step`` is the wall time of the batched run divided by
steps x trials (microseconds per trial-step). The thesis's numbers (Tables 5.4/5.7/5.9) are
printed beside ours; its computation time column is given as reported (s).
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from filters import registry
from filters import thesis_params as T
from rover_common.cli import finite_float, int_range
from rover_common.pool import add_jobs_argument, n_jobs, process_map

SCENARIO_DATA = {"kinematic": "kinematic", "identified_small_q": "identified",
                 "identified_large_q": "identified"}
TITLES = {"ekf": "EKF", "ekf_iw": "EKF-IW", "ekf_b": "EKF-B", "ekf_b_adp": "EKF-B-adp",
          "ekf_iw_adp": "EKF-IW-adp", "wolf": "WoLF", "ekf_aqr": "ours"}


def run_filter(name: str, params, ds) -> tuple[np.ndarray, float]:
    """Run one filter batched over the dataset's trials; returns (estimates (B,N,3), seconds)."""
    sp = registry.get(name)
    bel = sp.init(ds.x0, 1e-3, params)
    est = np.empty_like(ds.truth)
    y, u, dt = ds.y, ds.u, ds.dt_s
    step = sp.step
    t0 = time.perf_counter()
    for k in range(ds.steps):
        bel, _ = step(bel, y[:, k], u[:, k], dt, params)
        est[:, k] = bel.x
    return est, time.perf_counter() - t0


def xy_errors(est: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-trial RMSE (eq. 5.1) and EMax (eq. 5.2) of the X-Y position (m); non-finite
    estimates (a diverged filter) count as infinite error."""
    d = est[..., :2] - truth[..., :2]
    e2 = np.sum(d * d, axis=-1)
    e2 = np.where(np.isfinite(e2), e2, np.inf)
    return np.sqrt(e2.mean(axis=1)), np.sqrt(e2.max(axis=1))


def open_loop_gap(ds, params) -> dict:
    """Position gap of the filters' process model run open loop on the dataset's inputs
    against the truth (thesis Fig. 5.8), median over trials at 5, 20 and 100 s (m)."""
    from filters.models import predict

    x = tuple(ds.x0[:, k].copy() for k in range(3))
    p0 = tuple(np.zeros(ds.trials) for _ in range(6))
    out = {}
    marks = {int(round(t / ds.dt_s)) - 1: t for t in (5.0, 20.0, 100.0)}
    for k in range(ds.steps):
        x, _ = predict(x, p0, ds.u[:, k, 0], ds.u[:, k, 1], ds.dt_s, params, np)
        if k in marks:
            gap = np.hypot(x[0] - ds.truth[:, k, 0], x[1] - ds.truth[:, k, 1])
            out[f"{marks[k]:g}s"] = float(np.median(gap))
    return out


def thesis_block() -> dict:
    out: dict = {}
    for s, cells in T.RESULTS.items():
        out[s] = {}
        for d, filt in cells.items():
            out[s][d] = {f: {"rmse_xy_mean": v[0], "rmse_xy_median": None, "emax_xy_mean": v[1],
                             "us_per_step": v[2] * 1e6} for f, v in filt.items()}
    return out


def findings(sc: dict, gap: dict | None = None, probe: dict | None = None) -> list[dict]:
    """The thesis's findings (5.3.3, 5.5.2) checked on our numbers."""
    r = {s: {d: {f: v["rmse_xy_mean"] for f, v in c.items()} for d, c in dd.items()}
         for s, dd in sc.items()}
    out = []

    def add(key, text, ok, numbers, reason=""):
        out.append({"finding": key, "text": text, "reproduced": bool(ok), "numbers": numbers,
                    "reason": "" if ok else reason})

    if "kinematic" in r and "outliers" in r["kinematic"]:
        c = r["kinematic"]["outliers"]
        if "ekf" in c and "ekf_iw" in c:
            add("kinematic_outliers_ekf_gt_2x_ekf_iw",
                "kinematic + outliers: EKF RMSE > 2x EKF-IW (thesis 0.070 vs 0.017)",
                c["ekf"] > 2 * c["ekf_iw"], {"ekf": c["ekf"], "ekf_iw": c["ekf_iw"],
                                             "ratio": c["ekf"] / c["ekf_iw"]},
                "EKF-IW does not down-weight the outliers enough with the Table 5.3 parameters")
    sq = r.get("identified_small_q", {})
    ekf_small = {d: c.get("ekf") for d, c in sq.items()}
    why_small = ("our identified dataset has less model discrepancy than the thesis's: the EKF "
                 "with the small Q reaches {} m RMSE (thesis 0.126/0.160/0.151 m). The RC maps "
                 "of eq. 3.6/3.7 (rover_model.rc_maps) are fitted to the identified model's own "
                 "steady state, so the RC kinematic model only misses the start-up transient and "
                 "the CoG side-slip; the thesis's maps came from field data (Fig. 3.4) and its "
                 "Fig. 5.8 shows a large open-loop gap. Open-loop gap of our process model: {}. "
                 "With Q = 1e-5 I not really too small, the failure modes the thesis reports do "
                 "not appear{}.")
    gap_s = ", ".join(f"{v:.2f} m after {k}" for k, v in (gap or {}).items()) or "not measured"
    if probe:
        pm = probe["rmse"]
        beats = sum(c["ekf_b_adp"] < c["ekf"] for c in pm.values())
        worst = max(c["ekf_b"] / c["ekf_b_adp"] for c in pm.values())
        pr = ("; with the process model's speed map scaled by {:g} (--discrepancy-probe) the "
              "thesis's pattern appears: EKF-B-adp beats EKF in {}/3 disturbances and EKF-B is "
              "up to {:.1f}x EKF-B-adp: ").format(probe["scale"], beats, worst) + ", ".join(
            f"{d} EKF {c['ekf']:.3f} / EKF-B {c['ekf_b']:.3f} / EKF-B-adp {c['ekf_b_adp']:.3f}"
            for d, c in probe["rmse"].items())
    else:
        pr = " (rerun with --discrepancy-probe 1.15 to enlarge the discrepancy)"
    ekf_s = ", ".join(f"{d} {v:.3f}" for d, v in ekf_small.items() if v is not None)
    for d, c in sq.items():
        if "ekf_b" in c and "ekf_b_adp" in c:
            add(f"small_q_{d}_ekf_b_diverges",
                f"identified + small Q, {d}: EKF-B diverges (> 10x EKF-B-adp)",
                c["ekf_b"] > 10 * c["ekf_b_adp"],
                {"ekf_b": c["ekf_b"], "ekf_b_adp": c["ekf_b_adp"],
                 "ratio": c["ekf_b"] / c["ekf_b_adp"]}, why_small.format(ekf_s, gap_s, pr))
    if sq and all("ekf" in c and "ekf_b_adp" in c for c in sq.values()):
        ok = all(c["ekf_b_adp"] < c["ekf"] for c in sq.values())
        add("small_q_ekf_b_adp_beats_ekf",
            "identified + small Q: EKF-B-adp beats EKF under all three disturbances",
            ok, {d: {"ekf": c["ekf"], "ekf_b_adp": c["ekf_b_adp"]} for d, c in sq.items()},
            why_small.format(ekf_s, gap_s, pr))
    lq = r.get("identified_large_q", {}).get("gaussian")
    if lq:
        th = {f: v for f, v in lq.items() if f in registry.THESIS_FILTERS}
        spread = max(th.values()) / min(th.values())
        add("large_q_gaussian_all_alike",
            "identified + large Q, Gaussian: all filters alike (max/min RMSE <= 1.1; thesis 1.06)",
            spread <= 1.1, {**th, "max_over_min": spread},
            "the filters' RMSEs differ by more than 10 %")
    return out


def _plot_one(job) -> str:
    """Box plots of one scenario (thesis Fig. 5.3 / 5.9 / 5.13 layout)."""
    s, dd, outdir = job
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    outdir.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(3, 2, figsize=(11, 11))
    for row, d in enumerate(dd):
        names = list(dd[d])
        for col, (key, lab) in enumerate((("rmse", "RMSE [X,Y] [m]"), ("emax", "EMax [X,Y] [m]"))):
            ax = axes[row, col]
            data = [np.clip(dd[d][n][key], 0, 1e3) for n in names]
            labels = [TITLES.get(n, n) for n in names]
            try:
                ax.boxplot(data, tick_labels=labels, showfliers=True)
            except TypeError:  # matplotlib < 3.9
                ax.boxplot(data, labels=labels, showfliers=True)
            ax.set_yscale("log")
            ax.set_title(f"{lab}, {d.replace('_', ' ')}")
            ax.tick_params(axis="x", labelrotation=30)
            ax.grid(True, axis="y", alpha=0.3)
    fig.suptitle(f"RMSE and EMax of the observers, {s} (cf. thesis Fig. "
                 f"{ {'kinematic': '5.3', 'identified_small_q': '5.9', 'identified_large_q': '5.13'}[s] })")
    fig.tight_layout()
    p = outdir / f"observers_{s}.png"
    fig.savefig(p, dpi=80)
    plt.close(fig)
    return str(p)


_DATA: dict = {}
_NAMES: list = []


def _set_data(data: dict, names: list) -> None:
    """Worker initializer: the datasets and filter names every cell reads."""
    global _DATA, _NAMES
    _DATA, _NAMES = data, names


def _run_cell(cell):
    """All filters on one (scenario, disturbance) cell (in a worker of the `--jobs` pool)."""
    s, d = cell
    ds = _DATA[(SCENARIO_DATA[s], d)]
    stats, e = {}, {}
    for n in _NAMES:
        p = registry.default_params(n, s, d)
        est, el = run_filter(n, p, ds)
        rm, em = xy_errors(est, ds.truth)
        stats[n] = {"rmse_xy_mean": float(np.mean(rm)), "rmse_xy_median": float(np.median(rm)),
                    "emax_xy_mean": float(np.mean(em)),
                    "us_per_step": el / (ds.steps * ds.trials) * 1e6}
        e[n] = {"rmse": rm, "emax": em}
    return s, d, stats, e


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--trials", type=int_range(1, 10**6), default=100)
    parser.add_argument("--steps", type=int_range(1, 10**7), default=1000)
    parser.add_argument("--seed", type=int_range(0, 2**32 - 1), default=0)
    parser.add_argument("--plots", default="runs/bench_observers", metavar="DIR",
                        help="box plots like thesis Fig. 5.3/5.9/5.13 go here ('' for none)")
    parser.add_argument("--filters", default=",".join(registry.names()),
                        help="comma-separated subset of filters")
    parser.add_argument("--scenarios", default=",".join(T.SCENARIOS))
    parser.add_argument("--discrepancy-probe", type=finite_float(0.0, 1e6), default=None, metavar="SCALE",
                        help="also run EKF / EKF-B / EKF-B-adp on identified_small_q with the "
                             "process model's speed map scaled by SCALE (a larger discrepancy; "
                             "diagnostic for the findings, not part of the table)")
    add_jobs_argument(parser, "the nine cells", hidden_aliases=("--workers",))


def _fmt(v):
    return "   -   " if v is None else f"{v:7.4f}"


def run(args) -> int:
    from gcs import datasets as D
    from rover_common.jsonout import write_json

    t_start = time.perf_counter()
    names = [n.strip() for n in args.filters.split(",") if n.strip()]
    for n in names:
        registry.get(n)
    scen = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    for n in [registry.OURS_NAME] if registry.OURS_NAME in names else []:
        registry.default_params(n, "identified_small_q")  # fit the RC maps before timing
    t0 = time.perf_counter()
    kinds = sorted({SCENARIO_DATA[s] for s in scen})
    data = {(k, d): D.make_dataset(k, d, args.trials, args.steps, args.seed)
            for k in kinds for d in D.DISTURBANCES}
    gen_s = time.perf_counter() - t0
    print(f"datasets: {len(data)} x ({args.trials} trials x {args.steps} steps) generated in "
          f"{gen_s:.2f} s", flush=True)
    sc: dict = {s: {d: {} for d in D.DISTURBANCES} for s in scen}
    errs: dict = {s: {d: {} for d in D.DISTURBANCES} for s in scen}
    cells = [(s, d) for s in scen for d in D.DISTURBANCES]
    workers = n_jobs(args.jobs, len(cells))
    plots: list = []
    with process_map(args.jobs, len(cells), _set_data, (data, names)) as pmap:
        for i, (s, d, stats, e) in enumerate(pmap(_run_cell, cells), 1):
            sc[s][d], errs[s][d] = stats, e
            print(f"[{i * len(names):3d}/{len(cells) * len(names)}] {s} / {d} done "
                  f"({time.perf_counter() - t_start:5.1f} s)", flush=True)
        if args.plots:
            plots = list(pmap(_plot_one, [(s, errs[s], Path(args.plots)) for s in scen]))
    sc = {s: {d: {n: sc[s][d][n] for n in names} for d in D.DISTURBANCES} for s in scen}
    th = thesis_block()
    for s in scen:
        print(f"\n== {s} ==  RMSE mean / median, EMax mean [m], us per trial-step | thesis RMSE, EMax")
        for d in D.DISTURBANCES:
            print(f"  -- {d}")
            best = min(v["rmse_xy_mean"] for v in sc[s][d].values())
            for n in names:
                v = sc[s][d][n]
                t = th[s][d].get(n)
                mark = " *" if v["rmse_xy_mean"] == best else ""
                print(f"    {TITLES.get(n, n):<11} {_fmt(v['rmse_xy_mean'])} {_fmt(v['rmse_xy_median'])}"
                      f" {_fmt(v['emax_xy_mean'])} {v['us_per_step']:7.2f} | "
                      f"{_fmt(t and t['rmse_xy_mean'])} {_fmt(t and t['emax_xy_mean'])}{mark}")
    gap = None
    if ("identified", "gaussian") in data:
        gap = open_loop_gap(data[("identified", "gaussian")],
                            registry.default_params("ekf", "identified_small_q"))
    probe = None
    if args.discrepancy_probe and "identified_small_q" in scen:
        probe = {"scale": args.discrepancy_probe, "rmse": {}}
        for d in D.DISTURBANCES:
            probe["rmse"][d] = {}
            for n in ("ekf", "ekf_b", "ekf_b_adp", "ekf_iw", "ekf_iw_adp", "wolf",
                      registry.OURS_NAME):
                p = registry.default_params(n, "identified_small_q", d)
                p = p.replace(k_v=p.k_v * args.discrepancy_probe, v0=p.v0 * args.discrepancy_probe)
                est, _ = run_filter(n, p, data[("identified", d)])
                probe["rmse"][d][n] = float(np.mean(xy_errors(est, data[("identified", d)].truth)[0]))
            print(f"probe (speed map x{args.discrepancy_probe:g}) identified_small_q / {d}: " +
                  " ".join(f"{TITLES[n]} {v:.4f}" for n, v in probe["rmse"][d].items()), flush=True)
    fl = findings(sc, gap, probe)
    print("\nfindings check (thesis 5.3.3, 5.5.2):")
    last_reason = None
    for f in fl:
        nums = {k: (round(v, 4) if isinstance(v, float) else
                    {kk: round(vv, 4) for kk, vv in v.items()} if isinstance(v, dict) else v)
                for k, v in f["numbers"].items()}
        print(f"  [{'yes' if f['reproduced'] else 'NO '}] {f['text']}: {nums}")
        if not f["reproduced"]:
            print(f"        reason: {'as above' if f['reason'] == last_reason else f['reason']}")
            last_reason = f["reason"]
    ours = {}
    if registry.OURS_NAME in names:
        print(f"\nours ({registry.OURS_NAME}, one parameter set) against the best filter of each cell:")
        for s in scen:
            for d in D.DISTURBANCES:
                c = sc[s][d]
                best_n = min(c, key=lambda n: c[n]["rmse_xy_mean"])
                ratio = c[registry.OURS_NAME]["rmse_xy_mean"] / c[best_n]["rmse_xy_mean"]
                ours[f"{s}/{d}"] = {"ratio_to_best": ratio, "best": best_n,
                                    "within_10pct": ratio <= 1.1}
                print(f"  {s:<19} {d:<12} ours/best = {ratio:5.3f} (best: {TITLES.get(best_n, best_n)})"
                      f"{'' if ratio <= 1.1 else '  <-- not within 10 %'}")
        n_ok = sum(v["within_10pct"] for v in ours.values())
        print(f"  within 10 % of the best in {n_ok}/{len(ours)} cells")
    if plots:
        print("plots: " + ", ".join(plots))
    elapsed = time.perf_counter() - t_start
    tm = os.times()
    cpu = tm.user + tm.system + tm.children_user + tm.children_system
    print(f"elapsed {elapsed:.1f} s wall, {cpu:.1f} s CPU over {workers} worker(s) "
          f"(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
    res = {"scenarios": sc, "thesis": {s: th[s] for s in scen}, "elapsed_s": elapsed,
           "dataset_generation_s": gen_s, "findings": fl, "ours_vs_best": ours,
           "open_loop_gap_m": gap, "discrepancy_probe": probe, "cpu_s": cpu,
           "load_average": os.getloadavg()[0],
           "trials": args.trials, "steps": args.steps, "seed": args.seed, "plots": plots}
    write_json(args, res)
    return 0
