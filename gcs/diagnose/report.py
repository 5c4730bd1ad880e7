"""The diagnosis report: ranked table, sentences, residual atlas and before/after overlays.

`write_report(res, base, out_dir)` writes `atlas.png`, `candidates.png`, `overlay.png` and an
`index.html` that embeds them (base64) next to the table and the sentences.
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
    imgs = {"atlas.png": _atlas, "candidates.png": _candidates}
    for name, fn in imgs.items():
        fn(res, out / name)
    names = list(imgs)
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


__all__ = ["ranked_table", "write_report", "where"]
