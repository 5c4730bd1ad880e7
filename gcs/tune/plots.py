"""Plots of a study a person reads: the optimisation history and the parameter importances."""
from __future__ import annotations

from pathlib import Path
from typing import Optional


def plot_study(study, outdir: Path, stem: str, title: str, unit: str,
               baseline: Optional[float] = None) -> list[str]:
    """`<stem>_history.png` (score per trial, best so far, the baseline) and
    `<stem>_importance.png` (PED-ANOVA importances, when there are two or more parameters:
    how much each parameter's distribution in the best 10 % of the trials differs from its
    distribution over all of them; numpy only, where fANOVA would need scikit-learn)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    import optuna
    from optuna.trial import TrialState

    outdir.mkdir(parents=True, exist_ok=True)
    trials = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    if not trials:
        return []
    n = np.array([t.number for t in trials])
    v = np.array([t.value for t in trials])
    order = np.argsort(n)
    n, v = n[order], v[order]
    out = []
    fig, ax = plt.subplots(figsize=(7, 4.2))
    ax.plot(n, v, "o", ms=4, color="tab:blue", alpha=0.7, label="trial")
    ax.step(n, np.minimum.accumulate(v), where="post", color="tab:red", label="best so far")
    if baseline is not None and np.isfinite(baseline):
        ax.axhline(baseline, color="k", ls="--", lw=1, label="thesis / default parameters")
    pos = v[np.isfinite(v) & (v > 0)]
    if pos.size and pos.max() / pos.min() > 20:
        ax.set_yscale("log")
    ax.set_xlabel("trial number")
    ax.set_ylabel(unit)
    ax.set_title(f"Optimisation history: {title}")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    p = outdir / f"{stem}_history.png"
    fig.savefig(p, dpi=90)
    plt.close(fig)
    out.append(str(p))
    names = sorted(trials[0].params)
    if len(names) >= 2 and len(trials) >= 4:
        try:
            imp = optuna.importance.get_param_importances(
                study, evaluator=optuna.importance.PedAnovaImportanceEvaluator())
        except Exception:  # too few distinct trials for the quantile
            imp = {}
        if imp:
            keys = list(imp)[::-1]
            fig, ax = plt.subplots(figsize=(6, 0.5 * len(keys) + 1.6))
            ax.barh(keys, [imp[k] for k in keys], color="tab:green")
            ax.set_xlabel("importance for reaching the best 10 % of trials (PED-ANOVA share, 0-1)")
            ax.set_xlim(0, 1)
            ax.set_title(f"Parameter importances: {title}")
            ax.grid(True, axis="x", alpha=0.3)
            fig.tight_layout()
            p = outdir / f"{stem}_importance.png"
            fig.savefig(p, dpi=90)
            plt.close(fig)
            out.append(str(p))
    return out
