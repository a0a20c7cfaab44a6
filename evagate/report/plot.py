"""PNG of a predictor's calibration: predicted J_hat against the Monte Carlo J of each calibration
policy, with the gate's intervals around each prediction and the threshold, so a reviewer sees at a
glance how far to trust the gate."""

from __future__ import annotations

import math
import os
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from evagate.report.record import CONFORMAL, LEMMA


def calibration_plot(
    points: Sequence[tuple[float, float]],
    half_widths: dict[str, float],
    threshold: float,
    path: str | Path,
    title: str,
) -> Path:
    """points: each calibration policy's (Monte Carlo J, J_hat as the gate computes it);
    half_widths: per interval kind. A policy whose interval misses its J is drawn in red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    truth = [j for j, _ in points]
    predicted = [j_hat for _, j_hat in points]
    fig, ax = plt.subplots(figsize=(5.5, 5))
    offsets = {LEMMA: -0.12, CONFORMAL: 0.12}
    colours = {LEMMA: "tab:blue", CONFORMAL: "tab:orange"}
    span = [min(truth + predicted + [threshold]), max(truth + predicted + [threshold])]
    pad = 0.1 * max(span[1] - span[0], 1e-3)
    for kind, half in half_widths.items():
        if not math.isfinite(half):
            ax.plot([], [], " ", label=f"{kind}: unbounded with {len(points)} policies")
            continue
        width = pad * offsets[kind]
        for j, j_hat in zip(truth, predicted, strict=False):
            missed = abs(j - j_hat) > half
            ax.errorbar(
                j + width,
                j_hat,
                yerr=half,
                fmt="none",
                ecolor="tab:red" if missed else colours[kind],
                alpha=0.6,
                capsize=2,
            )
        ax.plot([], [], color=colours[kind], label=f"{kind} interval ± {half:.3g}")
    ax.scatter(truth, predicted, s=14, color="black", zorder=3, label="calibration policy")
    lo, hi = span[0] - pad, span[1] + pad
    ax.plot([lo, hi], [lo, hi], color="grey", lw=0.8, ls=":", label="J_hat = J")
    ax.axhline(threshold, color="tab:green", lw=0.8, ls="--", label=f"threshold {threshold:g}")
    ax.axvline(threshold, color="tab:green", lw=0.8, ls="--")
    ax.set(xlabel="J (Monte Carlo)", ylabel="J_hat (predicted from the assessment)", title=title)
    ax.legend(fontsize=7, loc="best")
    return save_figure(fig, path)


def save_figure(fig: Any, path: str | Path) -> Path:
    """Write a matplotlib figure as PNG to a temporary sibling, rename it into place, close it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}.png")
    try:
        fig.savefig(tmp, dpi=110)
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        tmp.unlink(missing_ok=True)
    return path


def design_plot(result: Any, path: str | Path, title: str) -> Path:
    """PNG of an assessment design (`evagate.population.design.DesignResult`): cross-validated error of J_hat
    against the environment steps per assessment, one line per (H_A, M), the best design per
    budget, and the error with no assessment at all."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for (horizon, m), curve in sorted(result.curves.items()):
        if curve:
            ax.plot(
                [c[0] for c in curve],
                [c[1] for c in curve],
                marker="o",
                lw=0.8,
                alpha=0.6,
                label=f"H_A {horizon}, M {m}",
            )
    best = sorted(result.by_budget.items())
    ax.plot([b for b, _ in best], [d.cv_rmse for _, d in best], color="black", lw=2, label="best design per budget")
    ax.axhline(result.baseline_rmse, color="grey", ls=":", label="no assessment (the mean J)")
    ax.set(
        xscale="log",
        xlabel="environment steps per assessment (k x M x H_A)",
        ylabel="cross-validated RMSE of J_hat",
        title=title,
    )
    ax.legend(fontsize=7)
    return save_figure(fig, path)
