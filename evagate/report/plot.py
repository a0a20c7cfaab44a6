"""PNG of a predictor's calibration: predicted J_hat against the Monte Carlo J of each calibration
policy, with the gate's intervals around each prediction and the threshold, so a reviewer sees at a
glance how far to trust the gate."""

from __future__ import annotations

import math
import os
import uuid
from pathlib import Path
from typing import Any

from evagate.certify import CONFORMAL, LEMMA


def calibration_plot(entries: list[dict[str, Any]], half_widths: dict[str, float], threshold: float,
                     path: str | Path, title: str) -> Path:
    """entries: calibration entries ({"value": J, "gate_j_hat" or "predicted": J_hat}); half_widths: per interval kind.
    A policy whose interval misses its J is drawn in red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    truth = [entry["value"] for entry in entries]
    predicted = [entry.get("gate_j_hat", entry["predicted"]) for entry in entries]  # J_hat as the gate computes it
    fig, ax = plt.subplots(figsize=(5.5, 5))
    offsets = {LEMMA: -0.12, CONFORMAL: 0.12}
    colours = {LEMMA: "tab:blue", CONFORMAL: "tab:orange"}
    span = [min(truth + predicted + [threshold]), max(truth + predicted + [threshold])]
    pad = 0.1 * max(span[1] - span[0], 1e-3)
    for kind, half in half_widths.items():
        if not math.isfinite(half):
            ax.plot([], [], " ", label=f"{kind}: unbounded with {len(entries)} policies")
            continue
        width = pad * offsets[kind]
        for j, j_hat in zip(truth, predicted):
            missed = abs(j - j_hat) > half
            ax.errorbar(j + width, j_hat, yerr=half, fmt="none", ecolor="tab:red" if missed else colours[kind],
                        alpha=0.6, capsize=2)
        ax.plot([], [], color=colours[kind], label=f"{kind} interval ± {half:.3g}")
    ax.scatter(truth, predicted, s=14, color="black", zorder=3, label="calibration policy")
    lo, hi = span[0] - pad, span[1] + pad
    ax.plot([lo, hi], [lo, hi], color="grey", lw=0.8, ls=":", label="J_hat = J")
    ax.axhline(threshold, color="tab:green", lw=0.8, ls="--", label=f"threshold {threshold:g}")
    ax.axvline(threshold, color="tab:green", lw=0.8, ls="--")
    ax.set(xlabel="J (Monte Carlo)", ylabel="J_hat (predicted from the assessment)", title=title)
    ax.legend(fontsize=7, loc="best")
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
