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
from evagate.runtime.atomic import hidden_sibling, named_write_failure


def calibration_plot(
    points: Sequence[tuple[float, float]],
    half_widths: dict[str, float],
    threshold: float,
    path: str | Path,
    title: str,
) -> Path:
    """points: each calibration policy's (Monte Carlo J, J_hat as the gate computes it);
    half_widths: per interval kind. Equal axes, so the identity line is the diagonal; each interval
    is drawn on its own point, red where it misses the policy's J, and cut at the axes with an
    arrow where it runs past them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    truth = [j for j, _ in points]
    predicted = [j_hat for _, j_hat in points]
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    values = truth + predicted + [threshold]
    span = max(max(values) - min(values), 1e-3)
    lo, hi = min(values) - 0.15 * span, max(values) + 0.15 * span
    styles: dict[str, dict[str, Any]] = {
        LEMMA: dict(color="tab:blue", lw=5, alpha=0.25),
        CONFORMAL: dict(color="tab:orange", lw=1.5, alpha=0.9),
    }
    handles = [Line2D([], [], color="black", marker="o", ls="", ms=4, label="calibration policy")]
    seen = {"missed": False, "cut": False}
    for kind, half in half_widths.items():
        style = styles[kind]
        if not math.isfinite(half):
            handles.append(Line2D([], [], ls="", label=f"{kind}: unbounded with {len(points)} policies"))
            continue
        for j, j_hat in zip(truth, predicted, strict=False):
            missed = abs(j - j_hat) > half
            seen["missed"] |= missed
            bottom, top = max(j_hat - half, lo), min(j_hat + half, hi)
            colour = "tab:red" if missed else style["color"]
            ax.plot([j, j], [bottom, top], color=colour, lw=style["lw"], alpha=style["alpha"], solid_capstyle="butt")
            for end, edge, marker in ((j_hat - half, lo, "v"), (j_hat + half, hi, "^")):
                if (end < lo) if marker == "v" else (end > hi):
                    ax.plot(j, edge, marker=marker, color=colour, ms=5)
                    seen["cut"] = True
        handles.append(
            Line2D(
                [],
                [],
                color=style["color"],
                lw=style["lw"],
                alpha=style["alpha"],
                label=f"{kind} interval ± {half:.3g}",
            )
        )
    if seen["missed"]:
        handles.append(Line2D([], [], color="tab:red", lw=3, label="interval misses the policy's J"))
    ax.scatter(truth, predicted, s=16, color="black", zorder=3)
    ax.plot([lo, hi], [lo, hi], color="grey", lw=0.8, ls=":")
    handles.append(Line2D([], [], color="grey", lw=0.8, ls=":", label="J_hat = J"))
    ax.axhline(threshold, color="tab:green", lw=0.8, ls="--")
    ax.axvline(threshold, color="tab:green", lw=0.8, ls="--")
    handles.append(Line2D([], [], color="tab:green", lw=0.8, ls="--", label=f"threshold {threshold:g}"))
    if seen["cut"]:
        handles.append(Line2D([], [], color="grey", marker="^", ls="", ms=5, label="interval cut at the axes (arrow)"))
    ax.set_xlim(lo, hi)
    ax.set_ylim(lo, hi)
    ax.set_aspect("equal")
    ax.set(xlabel="J (Monte Carlo)", ylabel="J_hat (predicted from the assessment)")
    ax.set_title(title, fontsize=10)
    ax.legend(handles=handles, fontsize=7, loc="upper left")
    return save_figure(fig, path)


def save_figure(fig: Any, path: str | Path) -> Path:
    """Write a matplotlib figure as PNG to a temporary sibling, rename it into place, close it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    tmp = hidden_sibling(path, f"tmp-{uuid.uuid4().hex[:8]}")  # a staging name a later run clears
    try:
        with named_write_failure(path):
            path.parent.mkdir(parents=True, exist_ok=True)
            fig.savefig(tmp, dpi=110, format="png")
            os.replace(tmp, path)
    finally:
        plt.close(fig)
        tmp.unlink(missing_ok=True)
    return path


def design_plot(result: Any, path: str | Path, title: str) -> Path:
    """PNG of an assessment design (`evagate.population.design.DesignResult`): cross-validated error of J_hat
    against the environment steps per assessment, one line per (H_A, M, gamma), the best design per
    budget, and the error with no assessment at all."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gammas = sorted({gamma for _, _, gamma in result.curves}, reverse=True)
    drawn = [(key, curve) for key, curve in sorted(result.curves.items()) if curve]
    # past a dozen lines the legend goes beside the axes, in as many columns as it needs
    columns = -(-len(drawn) // 16) if len(drawn) > 12 else 0
    fig, ax = plt.subplots(figsize=(6 + 2.4 * columns, 4))
    for (horizon, m, gamma), curve in drawn:
        ax.plot(
            [c[0] for c in curve],
            [c[1] for c in curve],
            marker="o",
            lw=0.8,
            alpha=0.6,
            ls=("-", "--", "-.", ":")[gammas.index(gamma) % 4],  # one line style per discount
            label=f"H_A {horizon}, M {m}" + (f", gamma {gamma:g}" if len(gammas) > 1 else ""),
        )
    best = sorted(result.by_budget.items())
    ax.plot([b for b, _ in best], [d.cv_rmse for _, d in best], color="black", lw=2, label="best design per budget")
    ax.axhline(result.baseline_rmse, color="grey", ls=":", label="no assessment (the mean J)")
    ax.set(
        xscale="log",
        xlabel="environment steps per assessment (k x M x H_A)",
        ylabel="cross-validated RMSE of J_hat (a fresh draw)",
        title=title,
    )
    if columns:
        ax.legend(fontsize=7, ncol=columns, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    else:
        ax.legend(fontsize=7)
    return save_figure(fig, path)
