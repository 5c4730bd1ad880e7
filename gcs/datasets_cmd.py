"""`rover-gcs datasets`: generate the thesis chapter-5 synthetic datasets and report them.

Generates the six datasets (kinematic / identified x gaussian / outliers / packet_loss) in
memory, prints what they contain and how long the generation took, optionally saves them as
``.npz`` (``--save DIR``) and plots one trial of each (thesis Fig. 5.2 / 5.7) with all trials'
trajectories (Fig. B.1 / B.2).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from rover_common.cli import int_range


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--trials", type=int_range(1, 100000), default=100)
    parser.add_argument("--steps", type=int_range(1, 10**7), default=1000)
    parser.add_argument("--seed", type=int_range(0, 2**32 - 1), default=0)
    parser.add_argument("--save", metavar="DIR", help="write each dataset as DIR/<kind>_<dist>.npz")
    parser.add_argument("--plots", metavar="DIR", help="write trajectory plots here")


def _plot(all_ds: dict, outdir: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    outdir.mkdir(parents=True, exist_ok=True)
    files = []
    for kind in sorted({k for k, _ in all_ds}):
        fig, axes = plt.subplots(1, 4, figsize=(18, 4.5))
        ds0 = all_ds[(kind, "gaussian")]
        for b in range(ds0.trials):
            axes[0].plot(ds0.truth[b, :, 0], ds0.truth[b, :, 1], lw=0.5)
        axes[0].set_title(f"{kind}: all {ds0.trials} trials (truth)")
        for ax, d in zip(axes[1:], ("gaussian", "outliers", "packet_loss")):
            ds = all_ds[(kind, d)]
            ax.plot(ds.y[0, :, 0], ds.y[0, :, 1], ".", ms=2, color="tab:orange", label="observed")
            st = ds.obs.stale[0]
            ax.plot(ds.y[0, st, 0], ds.y[0, st, 1], "x", color="red", label="stale")
            ax.plot(ds.truth[0, :, 0], ds.truth[0, :, 1], "k-", lw=1, label="truth")
            lim = np.nanmax(np.abs(ds.truth[0, :, :2])) * 1.5 + 0.5
            ax.set_xlim(-lim, lim)
            ax.set_ylim(-lim, lim)
            ax.set_title(f"trial 0, {d}")
            ax.legend(loc="upper right", fontsize=7)
        for ax in axes:
            ax.set_aspect("equal")
            ax.set_xlabel("X [m]")
        axes[0].set_ylabel("Y [m]")
        fig.tight_layout()
        p = outdir / f"datasets_{kind}.png"
        fig.savefig(p, dpi=80)
        plt.close(fig)
        files.append(str(p))
    return files


def run(args) -> int:
    from rover_common.jsonout import write_json
    from gcs.datasets import make_all, summary

    all_ds, gen_s = make_all(args.trials, args.steps, args.seed)
    rows = []
    print(f"{'dataset':<24} {'outliers':>9} {'lost':>7} {'stale':>6} {'speed':>7}")
    for (kind, dist), ds in all_ds.items():
        s = summary(ds)
        rows.append(s)
        print(f"{kind + '/' + dist:<24} {s['outlier_frac']:9.4f} {s['lost_frac']:7.4f} "
              f"{s['stale_frames']:6d} {s['speed_mps_final_mean']:7.3f}")
        if args.save:
            out = Path(args.save)
            out.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(out / f"{kind}_{dist}.npz", t=ds.t, x0=ds.x0, truth=ds.truth,
                                u=ds.u, y=ds.y, stamp=ds.obs.stamp, outlier=ds.obs.outlier,
                                stale=ds.obs.stale, lost=ds.obs.lost, steer_rad=ds.steer_rad)
    print(f"generated {len(all_ds)} datasets of {args.trials} trials x {args.steps} steps in "
          f"{gen_s:.2f} s")
    plots = _plot(all_ds, Path(args.plots)) if args.plots else []
    for p in plots:
        print(f"wrote {p}")
    write_json(args, {"datasets": rows, "generation_s": gen_s, "trials": args.trials,
                      "steps": args.steps, "seed": args.seed, "plots": plots})
    return 0
