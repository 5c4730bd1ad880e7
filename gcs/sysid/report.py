"""Scores, verdict, JSON object and plots (thesis Fig. 4.4/4.5) of an identification."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from . import core


def _fit_block(m: dict) -> dict:
    return {"rmse_xy": m["rmse_xy"], "rmse_yaw": m["rmse_yaw"], "nrmse_pct": m["nrmse_pct"]}


def evaluate(prep, params, effects, segment_s: float, horizon_s: float = 1.0) -> dict:
    """Multiple-shooting (segment starts fitted), k-step-ahead and free-run scores."""
    seg = core.predict_segments(prep, params, effects, segment_s=segment_s)
    ks = core.predict_kstep(prep, params, effects, horizon_s=horizon_s)
    # the first segment's fitted state is one more start candidate for the free run
    first = (seg.x0[0],) if seg.x0.shape[0] and abs(seg.seg_t0[0] - prep.t_grid[0]) < 1e-9 else ()
    fr = core.free_run(prep, params, effects, candidates=first)
    out = _fit_block(seg.metrics)
    out.update({"segment_s": segment_s, "n": seg.metrics.get("n", 0),
                "kstep": {"horizon_s": horizon_s, "rmse_xy": ks.rmse_xy, "rmse_yaw": ks.rmse_yaw,
                          "rmse_xy_by_lag": ks.rmse_xy_by_lag, "n": _finite_rows(ks.resid)},
                "free_run": {"rmse_xy": fr.rmse_xy, "rmse_yaw": fr.rmse_yaw,
                             "nrmse_pct": fr.nrmse_pct, "duration_s": prep.duration_s,
                             "n": _finite_rows(fr.resid)},
                "noise_floor_xy": float(math.hypot(prep.noise_std[0], prep.noise_std[1]))})
    return out, seg, ks, fr


def _finite_rows(r: np.ndarray) -> int:
    return int(np.sum(np.all(np.isfinite(np.asarray(r, float).reshape(len(r), -1)), axis=1))) if len(r) else 0


def _pool(blocks: list[dict], keys=("rmse_xy", "rmse_yaw"), mean_keys=("nrmse_pct",)) -> dict:
    """Root mean square over all the samples of `blocks` (each with its `n`) for `keys`, the
    sample-weighted mean for `mean_keys`."""
    n = np.array([b.get("n", 0) for b in blocks], float)
    out = {"n": int(n.sum())}
    for k in (*keys, *mean_keys):
        v = np.array([b[k] for b in blocks], float)
        ok = (n > 0) & np.isfinite(v)
        if not ok.any():
            out[k] = math.nan
            continue
        w = n[ok] / n[ok].sum()
        out[k] = float(np.sqrt(np.sum(w * v[ok] ** 2))) if k in keys else float(np.sum(w * v[ok]))
    return out


def pooled(scores: list[dict]) -> dict:
    """The `evaluate` scores of several runs as one: each error the root mean square over all
    the runs' samples (nrmse the sample-weighted mean), the free run of each run from its own
    start (never across a join), the noise floor the runs' largest; the k-step error by lag
    is per run only."""
    ks = [s["kstep"] for s in scores]
    out = _pool(scores)
    out.update({"segment_s": scores[0]["segment_s"],
                "kstep": {"horizon_s": ks[0]["horizon_s"], **_pool(ks, mean_keys=()),
                          "rmse_xy_by_lag": []},
                "free_run": {**_pool([s["free_run"] for s in scores]),
                             "duration_s": float(sum(s["free_run"]["duration_s"] for s in scores))},
                "noise_floor_xy": max(s["noise_floor_xy"] for s in scores)})
    return out


def verdict(res: core.FitResult, fit_scores: dict, val_scores: dict | None) -> str:
    # a value outside the thesis's range is pinned all the same: noted apart
    NOTE_ONLY = {"outside_thesis_range"}
    pinned = [n for n in res.values if not set(res.flags.get(n, ())) - NOTE_ONLY]
    weak = [f"{n} ({', '.join(v)})" for n, v in res.flags.items() if set(v) - NOTE_ONLY]
    unusual = [n for n, v in res.flags.items() if "outside_thesis_range" in v]
    floor = fit_scores.get("noise_floor_xy", float("nan"))
    parts = [f"Identified {len(res.values)} parameters on {res.info['segments']} segments of "
             f"~{res.info['segment_s']:g} s; the fit error is {fit_scores['rmse_xy'] * 100:.1f} cm "
             f"(measurement-noise floor ~{floor * 100:.1f} cm), "
             f"{fit_scores['kstep']['horizon_s']:g}-s-ahead {fit_scores['kstep']['rmse_xy'] * 100:.1f} cm."]
    if val_scores is not None:
        ok = val_scores["rmse_xy"] < max(0.05, 1.5 * val_scores.get("noise_floor_xy", 0))
        parts.append(f"On the validation log the model predicts to {val_scores['rmse_xy'] * 100:.1f} cm "
                     f"({'good' if ok else 'worse than the 5 cm target'}) with only the "
                     f"{val_scores.get('segment_s', 0):g}-s segment starts fitted, "
                     f"{val_scores['kstep']['horizon_s']:g}-s-ahead from the data "
                     f"{val_scores['kstep']['rmse_xy'] * 100:.1f} cm, free run over "
                     f"{val_scores['free_run']['duration_s']:.0f} s "
                     f"{val_scores['free_run']['rmse_xy'] * 100:.1f} cm.")
    parts.append(f"Well determined: {', '.join(pinned) if pinned else 'none'}.")
    if unusual:
        parts.append("Outside the thesis's Table 4.1 range (pinned all the same): "
                     + ", ".join(unusual) + ".")
    if weak:
        parts.append("Not pinned by this data: " + "; ".join(weak) +
                     " (treat these values as assumptions, or excite the vehicle more).")
    if res.info.get("reweighted"):
        parts.append("Residuals exceed the noise level (model error), so the channels were "
                     "re-weighted and the standard errors include the residual-autocorrelation factor "
                     f"{res.info['acf_factor']:.2g}.")
    return " ".join(parts)


def result_object(res: core.FitResult, prep, fit_scores, val_scores, elapsed_s: float,
                  extra: dict | None = None) -> dict:
    names, corr = res.corr
    obj = {"params": res.values, "stderr": res.stderr,
           "rel_stderr_pct": {n: (100 * res.stderr[n] / abs(v) if v else None)
                              for n, v in res.values.items()},
           "ci95": {n: list(v) for n, v in res.intervals.items()},
           "ci_method": res.info.get("intervals_method"),
           "fit": {k: fit_scores[k] for k in ("rmse_xy", "rmse_yaw", "nrmse_pct")},
           "validation": (None if val_scores is None else
                          {k: val_scores[k] for k in ("rmse_xy", "rmse_yaw", "nrmse_pct")}),
           "elapsed_s": elapsed_s,
           "kstep": fit_scores["kstep"], "free_run": fit_scores["free_run"],
           "validation_detail": val_scores,
           "correlations": {"names": names, "matrix": np.asarray(corr).tolist()},
           "flags": res.flags, "preprocessing": prep.counts,
           "noise_std": prep.noise_std.tolist(), "dt_s": prep.dt_s,
           "optimizer": {"success": res.success, "message": res.message, "nfev": res.nfev,
                         "cost": res.cost, **{k: v for k, v in res.info.items()}},
           "vehicle": {"name": res.params.name, "input_units": res.params.input_units},
           "effects": {k: v for k, v in vars(res.effects).items() if v}}
    obj["verdict"] = verdict(res, fit_scores, val_scores)
    if extra:
        obj.update(extra)
    return obj


def _wrap(a):
    return np.angle(np.exp(1j * np.asarray(a, float)))


def plots(report_dir: Path, prep, seg: core.FitResult, fr, title: str, tag: str = "fit") -> list[Path]:
    """Thesis Fig. 4.4 (x, y, yaw over time), 4.5 (trajectory) and the residuals for one log.

    Yaw is wrapped to (-pi, pi] (a yaw that winds up over laps would flatten the other panels);
    one colour per signal in every figure: measured grey dots, segments blue, free run red dashed."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    C_MEAS, C_SEG, C_FREE = "0.55", "tab:blue", "tab:red"
    report_dir.mkdir(parents=True, exist_ok=True)
    out = []
    rs = seg.residuals
    fr_pose = fr.pose_grid[:-1] if len(fr.pose_grid) > len(fr.t_grid) else fr.pose_grid
    fig, ax = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    labels = ("x (m)", "y (m)", "yaw (rad, wrapped)")
    for c in range(3):
        meas = prep.pose_meas[:, c] if c < 2 else _wrap(prep.pose_meas[:, c])
        ax[c].plot(prep.t_meas, meas, ".", ms=2, color=C_MEAS, label="measured", zorder=1)
        for s in np.unique(rs.seg):
            m = rs.seg == s
            pred = rs.pred[m, c] if c < 2 else _wrap(rs.pred[m, c])
            if c == 2:   # no vertical line where the wrapped yaw jumps by 2 pi
                pred = np.where(np.abs(np.diff(pred, prepend=pred[:1])) > np.pi, np.nan, pred)
            ax[c].plot(rs.t[m], pred, "-", color=C_SEG, lw=1.2, zorder=2,
                       label="simulated (segments, starts fitted)" if s == rs.seg[0] else None)
        fp = fr_pose[:, c] if c < 2 else _wrap(fr_pose[:, c])
        if c == 2:
            fp = np.where(np.abs(np.diff(fp, prepend=fp[:1])) > np.pi, np.nan, fp)
        ax[c].plot(fr.t_grid, fp, "--", color=C_FREE, lw=1, label="free run", zorder=3)
        ax[c].set_ylabel(labels[c])
        ax[c].grid(alpha=0.3)
        if c < 2:
            lo, hi = np.nanpercentile(meas, [0, 100])
            pad = 0.2 * (hi - lo + 1e-3)
            ax[c].set_ylim(lo - pad, hi + pad)
        else:
            ax[c].set_ylim(-3.4, 3.4)
    ax[0].legend(loc="best", fontsize=8)
    ax[-1].set_xlabel("t (s)")
    fig.suptitle(f"{title}: measured vs simulated (cf. thesis Fig. 4.4)")
    p = report_dir / f"{tag}_states.png"
    fig.tight_layout()
    fig.savefig(p, dpi=110)
    plt.close(fig)
    out.append(p)

    fig, ax = plt.subplots(figsize=(7, 7))
    ax.plot(prep.pose_meas[:, 0], prep.pose_meas[:, 1], ".", ms=2, color=C_MEAS, label="measured", zorder=1)
    for s in np.unique(rs.seg):
        m = rs.seg == s
        ax.plot(rs.pred[m, 0], rs.pred[m, 1], "-", color=C_SEG, lw=1.2, zorder=2,
                label="simulated (segments, starts fitted)" if s == rs.seg[0] else None)
    ax.plot(fr_pose[:, 0], fr_pose[:, 1], "--", color=C_FREE, lw=1, label="free run", zorder=3)
    ax.set_aspect("equal", adjustable="datalim")
    lo, hi = np.nanpercentile(prep.pose_meas[:, :2], [0, 100], axis=0)
    pad = 0.15 * (hi - lo).max() + 0.05
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{title}: trajectory (cf. thesis Fig. 4.5)")
    p = report_dir / f"{tag}_trajectory.png"
    fig.tight_layout()
    fig.savefig(p, dpi=110)
    plt.close(fig)
    out.append(p)

    # residuals (simulated - measured) of the segment fit: structure in time is model error
    fig, ax = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
    res = np.asarray(rs.pred, float) - np.asarray(rs.meas, float)
    res[:, 2] = _wrap(res[:, 2])
    units = ("x residual (m)", "y residual (m)", "yaw residual (rad)")
    for c in range(3):
        ax[c].plot(rs.t, res[:, c], ".", ms=2, color=C_SEG, label="simulated - measured (segments)")
        ax[c].axhline(0.0, color="k", lw=0.8)
        r = res[np.isfinite(res[:, c]), c]
        if r.size:
            ax[c].set_title(f"RMS {np.sqrt(np.mean(r ** 2)):.4g}", fontsize=8, loc="right")
        ax[c].set_ylabel(units[c])
        ax[c].grid(alpha=0.3)
    ax[0].legend(loc="upper left", fontsize=8)
    ax[-1].set_xlabel("t (s)")
    fig.suptitle(f"{title}: residuals of the segment fit")
    p = report_dir / f"{tag}_residuals.png"
    fig.tight_layout()
    fig.savefig(p, dpi=110)
    plt.close(fig)
    out.append(p)
    return out


def write_profile(path: str | Path, res: core.FitResult, base_name: str, log_name: str) -> Path:
    """Write the identified vehicle profile (the fitted parameters on top of the base profile,
    the schema `load_vehicle` loads) to `path`, atomically; its `name` is the file's stem.
    Effects fitted with `--fit-effects` are not part of a profile (they go in an effects file)."""
    from rover_common.atomic import write_atomic
    from rover_model.vehicle import dump_vehicle

    p = Path(path)
    params = res.params.replace(name=p.stem)
    fitted = ", ".join(f"{k}={v:.6g}" for k, v in res.values.items())
    header = (f"Vehicle profile identified by `rover-gcs sysid {log_name}` on top of '{base_name}':\n"
              f"fitted {fitted};\nevery other value is the base profile's.")
    write_atomic(p, dump_vehicle(params, header))
    return p
