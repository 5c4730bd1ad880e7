"""The diagnosis report: ranked table, sentences, residual atlas and before/after overlays.

`write_report(res, base, out_dir)` writes `atlas.png`, `regimes.png`, `coverage.png`,
`candidates.png`, `overlay.png` and an `index.html` that embeds them (base64) next to the table
and the sentences.
"""
from __future__ import annotations

import base64
import html
import math
from pathlib import Path

import numpy as np

from rover_model.vehicle import VehicleParams

from .core import where
from .model import predict_windows


def ranked_table(res: dict) -> str:
    """Plain-text table of the candidates, best first."""
    lines = [f"{'rank':<5}{'effect':<23}{'held-out rmse':>14}{'gap':>11}{'shrink':>9}{'raw':>8}{'p':>9}  sig  parameters"]
    b = res["baseline"]
    lines.append(f"{'-':<5}{'(nominal)':<23}{b['rmse_xy'] * 100:>11.2f} cm{b['gap_xy'] * 100:>8.2f} cm"
                 f"{'':>9}{'':>8}{'':>9}")
    m = res.get("measured")
    if m:
        ps = ", ".join(f"{k}={v:.4g}" for e in m["effects"].values() for k, v in e.items())
        lines.append(f"{'-':<5}{'(measured)':<23}{m['rmse_xy'] * 100:>11.2f} cm{m['gap_xy'] * 100:>8.2f} cm"
                     f"{m['shrink_pct']:>8.1f}%{m['shrink_raw_pct']:>7.1f}%{m['p_value']:>9.4f}  "
                     f"{'yes' if m['held'] else ' no'}  {ps}"
                     + ("" if not m["held"] else "  (kept)" if m["kept"] else "  (not kept: the selection without it predicts as well)"))
    for i, c in enumerate(res["candidates"], 1):
        ps = ", ".join(f"{k}={v:.4g}" + (f"+-{c['stderr'].get(k, float('nan')):.2g}" if c.get("stderr") else "")
                       for k, v in c["params"].items())
        lines.append(f"{i:<5}{c['effect']:<23}{c['rmse_xy'] * 100:>11.2f} cm{c['gap_xy'] * 100:>8.2f} cm"
                     f"{c['shrink_pct']:>8.1f}%{c['shrink_raw_pct']:>7.1f}%{c['p_value']:>9.4f}  "
                     f"{'yes' if c['significant'] else ' no'}  {ps}")
    sel = " + ".join(s["effect"] for s in res["selected"]) or "nothing"
    f = res["final"]
    lines.append(f"selected: {sel}; final held-out rmse {f['rmse_xy'] * 100:.2f} cm, gap "
                 f"{f['gap_xy'] * 100:.2f} cm (shrink {f['shrink_pct']:.0f} %, raw {f['shrink_raw_pct']:.0f} %)")
    for r in res.get("refused", []):
        with_ = f" with {'+'.join(r['with'])}" if r["with"] else ""
        if r.get("reason") == "off":
            lines.append(f"refused: {r['effect']} switched off by the joint refit{with_}")
            continue
        lines.append(f"refused as a proxy: {r['effect']} removed {r['removed_xy'] * 100:.2f} cm, the selection{with_} "
                     f"leaves {r['gap_left_xy'] * 100:.2f} cm")
    u = res.get("unexplained")
    if u:
        verdict = ("nothing left" if u["nothing_left"] else "unexplained" if u["unexplained"] else "partly explained")
        lines.append(f"left: {verdict}; gap {u['gap_xy'] * 100:.2f} cm ({u['share_of_gap_pct']:.0f} % of the "
                     f"nominal model's), k-step floor {u['kstep_floor_xy'] * 100:.2f} cm")
    lines.append("")
    lines.append(where_table(res.get("where_final") or res["where"],
                             "with the selected effects" if res.get("where_final") else "nominal model"))
    return "\n".join(lines)


def where_table(w: dict, label: str, n_vars: int = 5) -> str:
    """Plain-text ranking of where the held-out gap lies: channels, then the regime variables
    (best-ranked first, `eta2`) with their quantile bins (share of the squared error / share of
    the time, rmse_xy), then the residual's strongest correlations with the state."""
    lines = [f"where ({label}):"]
    ch = w.get("channel_ranking") or []
    if ch:
        lines.append("  channels: " + ", ".join(f"{c['channel']} {c['share'] * 100:.0f} % "
                                              f"({c['rmse_m'] * 100:.2f} cm)" for c in ch)
                     + f", heading {w['by_channel']['heading_rad']:.4f} rad")
    bins = w.get("by_regime_bins") or []
    if bins:
        lines.append(f"  {'regime':<32}{'eta2':>5}{'chance':>7}  bins: range (error share / time share, rmse_xy)")
        for r in bins[:n_vars]:
            cells = [f"{b['lo']:.3g}-{b['hi']:.3g}: {b['share'] * 100:.0f}/{b['time_share'] * 100:.0f} % "
                     f"{b['rmse_xy'] * 100:.1f} cm" + ("*" if i == r["worst"] else "")
                     for i, b in enumerate(r["bins"])]
            lines.append(f"  {r['name'] + ' (' + r['unit'] + ')':<32}{r['eta2']:>5.2f}{r.get('eta2_chance', float('nan')):>7.2f}  "
                         + " | ".join(cells))
        lines.append("  (* the bin where the error is densest; eta2: share of the windows' error variance the bins "
                     "explain, chance: its mean for an unrelated variable)")
    cov = w.get("coverage") or {}
    if cov.get("by_variable"):
        a = cov["any"]
        lines.append("  outside the identification data's range: "
                     + ", ".join(f"{r['variable']} {r['window_share'] * 100:.0f} % of the windows "
                                 f"({r['error_share'] * 100:.0f} % of the error)" for r in cov["by_variable"])
                     + f"; any {a['window_share'] * 100:.0f} % ({a['error_share'] * 100:.0f} %)"
                     + f"; operating point (all at once) {cov['joint']['window_share'] * 100:.0f} % "
                       f"({cov['joint']['error_share'] * 100:.0f} %)")
    rc = w.get("residual_correlation") or {}
    sc = rc.get("state_correlation") or []
    if sc:
        top = sc[:6]
        lines.append(f"  {rc['horizon_s']:g} s-ahead residual vs state (|r| > {rc['state_band']:.2f} significant): "
                     + ", ".join(f"{c['residual']}~{c['feature']} {c['r']:+.2f}{'' if c['significant'] else '(ns)'}"
                                 for c in top))
        if rc.get("state_r2"):
            lines.append("  R^2 of a linear fit on all state features: "
                         + ", ".join(f"{k} {v:.2f}" for k, v in rc["state_r2"].items()))
    return "\n".join(lines)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _atlas(res: dict, path: Path) -> None:
    plt = _plt()
    wb, wf = res["where"], res.get("where_final")
    fig, ax = plt.subplots(2, 2, figsize=(12, 8))
    ch = ["longitudinal_m", "lateral_m"]
    xb = np.arange(3)
    vb = [wb["by_channel"][c] * 100 for c in ch] + [wb["by_channel"]["heading_rad"] * 30]
    ax[0, 0].bar(xb - 0.2, vb, 0.4, label="nominal")
    if wf:
        vf = [wf["by_channel"][c] * 100 for c in ch] + [wf["by_channel"]["heading_rad"] * 30]
        ax[0, 0].bar(xb + 0.2, vf, 0.4, label="with selected effects")
    ax[0, 0].set_xticks(xb, ["longitudinal (cm)", "lateral (cm)", "heading (rad x 30)"])
    ax[0, 0].set_title("held-out k-step error by body-frame channel")
    ax[0, 0].legend()
    regs = wb["by_regime"]
    if regs:
        names = [r["regime"] for r in regs]
        y = np.arange(len(regs))
        ax[0, 1].barh(y - 0.2, [r["share"] * 100 for r in regs], 0.4, label="share of squared error")
        ax[0, 1].barh(y + 0.2, [r["time_share"] * 100 for r in regs], 0.4, label="share of time")
        ax[0, 1].set_yticks(y, names)
        ax[0, 1].invert_yaxis()
        ax[0, 1].set_xlabel("%")
        ax[0, 1].legend(fontsize=8)
    ax[0, 1].set_title("where: regimes (top third of each variable)")
    tb = wb["by_time"]
    ax[1, 0].step([r["t0"] for r in tb], [r["rmse_xy"] * 100 for r in tb], where="post", label="nominal")
    if wf:
        tf = wf["by_time"]
        ax[1, 0].step([r["t0"] for r in tf], [r["rmse_xy"] * 100 for r in tf], where="post",
                      label="with selected effects")
    ax[1, 0].set_xlabel("time in held-out log (s)")
    ax[1, 0].set_ylabel("rmse_xy (cm)")
    ax[1, 0].set_title("by time")
    ax[1, 0].legend()
    hb = wb["by_horizon"]
    ax[1, 1].plot([r["lag_s"] for r in hb], [r["rmse_xy"] * 100 for r in hb], "o-", label="nominal")
    if wf:
        hf = wf["by_horizon"]
        ax[1, 1].plot([r["lag_s"] for r in hf], [r["rmse_xy"] * 100 for r in hf], "o-",
                      label="with selected effects")
    fl = res["baseline"].get("kstep_floor_xy", res["baseline"].get("noise_floor_xy"))
    if fl and math.isfinite(fl):
        ax[1, 1].axhline(fl * 100, color="gray", ls="--", label="k-step noise floor")
    ax[1, 1].set_xlabel("prediction horizon (s)")
    ax[1, 1].set_ylabel("rmse_xy (cm)")
    ax[1, 1].set_title("error growth with the horizon")
    ax[1, 1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _regimes(res: dict, path: Path, n_vars: int = 6) -> None:
    """Gap by regime: per regime variable (best-ranked first), rmse_xy per quantile bin of the
    nominal model and with the selected effects, the bins' error share against time share."""
    plt = _plt()
    wb, wf = res["where"], res.get("where_final")
    rows = (wb.get("by_regime_bins") or [])[:n_vars]
    if not rows:
        return
    fin = {r["variable"]: r for r in (wf or {}).get("by_regime_bins", [])}
    ncol = min(3, len(rows))
    nrow = int(math.ceil(len(rows) / ncol))
    fig, axs = plt.subplots(nrow, ncol, figsize=(5 * ncol, 3.6 * nrow), squeeze=False)
    for a, r in zip(axs.flat, rows):
        x = np.arange(len(r["bins"]))
        a.bar(x - 0.2, [b["rmse_xy"] * 100 for b in r["bins"]], 0.4, label="nominal")
        if r["variable"] in fin and len(fin[r["variable"]]["bins"]) == len(r["bins"]):
            a.bar(x + 0.2, [b["rmse_xy"] * 100 for b in fin[r["variable"]]["bins"]], 0.4,
                  label="with selected effects")
        a.set_xticks(x, [f"{b['lo']:.2g}-{b['hi']:.2g}" for b in r["bins"]], fontsize=8)
        for i, b in enumerate(r["bins"]):
            a.annotate(f"{b['share'] * 100:.0f}/{b['time_share'] * 100:.0f}%", (i - 0.2, b["rmse_xy"] * 100),
                       ha="center", va="bottom", fontsize=7)
        a.set_xlabel(f"{r['name']} ({r['unit']})")
        a.set_ylabel("rmse_xy (cm)")
        a.set_title(f"eta2 = {r['eta2']:.2f} (chance {r.get('eta2_chance', float('nan')):.2f})", fontsize=9)
    for a in list(axs.flat)[len(rows):]:
        a.axis("off")
    axs.flat[0].legend(fontsize=7)
    fig.suptitle("held-out gap by regime (quantile bins; labels: share of squared error / share of time)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _coverage(res: dict, path: Path) -> None:
    """Where the identification data went: the identification windows' operating points (mean
    speed against throttle and against steering) and the held-out windows', sized by the
    nominal model's window rmse_xy, ringed where they lie outside (`core.outside`'s joint mask)."""
    it = res.get("_internal") or {}
    cf = it.get("coverage_features")
    if not cf:
        return
    held, ident, out = cf["held"], cf["ident"], cf["outside"]
    sb = it["base_score"]
    rm = np.sqrt(sb.sse_xy / np.maximum(sb.count, 1)) * 100
    size = 8 + 120 * rm / max(float(np.nanmax(rm)), 1e-9)
    plt = _plt()
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.5))
    for a, var in zip(ax, ("throttle", "steer")):
        a.plot(ident[var], ident["speed"], "x", color="0.4", ms=5, label="identification windows")
        a.scatter(held[var][~out], held["speed"][~out], s=size[~out], color="tab:blue", alpha=0.5,
                  label="held-out, inside")
        a.scatter(held[var][out], held["speed"][out], s=size[out], facecolor="none", edgecolor="tab:red",
                  label="held-out, outside")
        a.set_xlabel(f"{var} (share of full scale, window mean)")
        a.set_ylabel("speed |vx| (m/s, window mean)")
    ax[0].legend(fontsize=8)
    j = (res.get("where", {}).get("coverage") or {}).get("joint")
    share = (f"\n{j['window_share'] * 100:.0f} % of the held-out windows outside, {j['error_share'] * 100:.0f} % "
             f"of the nominal model's squared error" if j else "")
    fig.suptitle("where the identification data went (marker size: the nominal model's window rmse_xy)" + share,
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _candidates(res: dict, path: Path) -> None:
    plt = _plt()
    cs = res["candidates"]
    fig, ax = plt.subplots(figsize=(8, 4))
    y = np.arange(len(cs))
    ax.barh(y, [c["shrink_pct"] for c in cs], color=["tab:green" if c["significant"] else "tab:gray" for c in cs])
    ax.set_yticks(y, [c["effect"] for c in cs])
    ax.invert_yaxis()
    ax.axvline(0, color="k", lw=0.5)
    ax.set_xlabel("held-out gap shrink (%)  (green: significant)")
    ax.set_title("which: each catalogue effect fitted with the nominal parameters")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _overlay(res: dict, base: VehicleParams, path: Path) -> None:
    plt = _plt()
    it = res["_internal"]
    w = it["eval_windows"][0]
    err_b = it["base_score"].sse_xy / np.maximum(it["base_score"].count, 1)
    order = np.argsort(-err_b)[:4]
    starts = w.starts[order]
    vb = {k: np.array([v]) for k, v in it["nominal_values"].items()}
    vf = {k: np.array([v]) for k, v in it["final_values"].items()}
    pb = predict_windows(base, vb, w.g, starts, w.k_steps)[0]
    pf = predict_windows(base, vf, w.g, starts, w.k_steps)[0]
    meas = w.g.pose[starts[:, None] + np.arange(w.k_steps + 1)[None, :]]
    fig, ax = plt.subplots(1, 5, figsize=(18, 4), gridspec_kw={"width_ratios": [1, 1, 1, 1, 1.6]})
    for i in range(len(starts)):
        a = ax[i]
        a.plot(meas[i, :, 0], meas[i, :, 1], "k.", ms=3, label="measured")
        a.plot(pb[i, :, 0], pb[i, :, 1], "-", label="nominal")
        a.plot(pf[i, :, 0], pf[i, :, 1], "-", label="with selected effects")
        a.set_aspect("equal", adjustable="datalim")
        a.set_title(f"t={w.g.t[starts[i]]:.1f} s", fontsize=9)
        if i == 0:
            a.legend(fontsize=7)
    sb, sf = it["base_score"], it["final_score"]
    tt = w.g.t[w.starts]
    ax[4].plot(tt, np.sqrt(sb.sse_xy / np.maximum(sb.count, 1)) * 100, label="nominal")
    ax[4].plot(tt, np.sqrt(sf.sse_xy / np.maximum(sf.count, 1)) * 100, label="with selected effects")
    ax[4].set_xlabel("window start (s)")
    ax[4].set_ylabel("window rmse_xy (cm)")
    ax[4].legend(fontsize=8)
    ax[4].set_title("before/after, every held-out window")
    fig.suptitle("held-out k-step predictions: the four worst windows of the nominal model")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def write_report(res: dict, base: VehicleParams, out_dir: str | Path) -> Path:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    imgs = {"atlas.png": _atlas, "regimes.png": _regimes, "coverage.png": _coverage, "candidates.png": _candidates}
    for name, fn in imgs.items():
        (out / name).unlink(missing_ok=True)
        fn(res, out / name)
    names = [n for n in imgs if (out / n).exists()]
    if "_internal" in res:
        _overlay(res, base, out / "overlay.png")
        names.append("overlay.png")
    parts = ["<html><head><meta charset='utf-8'><title>sim-to-real gap diagnosis</title></head><body>",
             "<h1>Sim-to-real gap diagnosis</h1><ul>"]
    parts += [f"<li>{html.escape(s)}</li>" for s in res.get("sentences", [])]
    parts.append("</ul><h2>Ranked candidates (held-out data)</h2><pre>")
    parts.append(html.escape(ranked_table(res)))
    parts.append("</pre>")
    for n in names:
        b64 = base64.b64encode((out / n).read_bytes()).decode()
        parts.append(f"<h2>{html.escape(n[:-4])}</h2><img src='data:image/png;base64,{b64}'/>")
    m = res.get("method", {})
    parts.append("<h2>Method</h2><ul>" + "".join(f"<li><b>{html.escape(k)}</b>: {html.escape(str(v))}</li>"
                                                 for k, v in m.items()) + "</ul></body></html>")
    (out / "index.html").write_text("\n".join(parts), encoding="utf-8")
    return out / "index.html"


__all__ = ["ranked_table", "where_table", "write_report", "where"]
