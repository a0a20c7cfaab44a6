"""`compare(candidate, ...) -> CompareReport`: the predictor's estimate of J beside the OPE
estimates from logged data and, where the deployment environment can be rolled out, the Monte
Carlo truth, each with its interval and absolute error (the product claim, per candidate)."""

from __future__ import annotations

import jax

from evagate.bundle import Bundle
from evagate.evaluation.measure import SuiteContext, check_policy_fits, measure_deployment
from evagate.gate.assess import predicted_estimate
from evagate.ope.data import LoggedData
from evagate.ope.evaluate import ope_report
from evagate.report.record import CompareReport, CompareRow, FileRef, provenance, suite_info


def compare(
    candidate: Bundle,
    ctx: SuiteContext,
    *,
    predictor: Bundle | None = None,
    data: LoggedData | None = None,
    data_path: str | None = None,
    estimators: tuple[str, ...] = (),
    episodes: int = 0,
    seed: int = 0,
    resamples: int = 1000,
    model_resamples: int = 20,
) -> CompareReport:
    check_policy_fits(candidate, ctx)
    truth = None
    if episodes > 0:
        # The same stream as verify's, so compare and verify report the same truth for one seed.
        truth = measure_deployment(candidate, ctx, jax.random.fold_in(jax.random.PRNGKey(seed), 1), episodes)

    def row(method: str, estimate: float, low: float, high: float, interval: str) -> CompareRow:
        if truth is None:
            return CompareRow(
                method=method, estimate=estimate, low=low, high=high, interval=interval, abs_error=None, covered=None
            )
        return CompareRow(
            method=method,
            estimate=estimate,
            low=low,
            high=high,
            interval=interval,
            abs_error=abs(estimate - truth.value),
            covered=bool(low <= truth.value <= high),
        )

    rows = []
    if predictor is not None:
        estimate = predicted_estimate(candidate, predictor, ctx, seed)
        # The suite's chosen interval is the "predictor" row; the other kind follows as "predictor/KIND".
        assert estimate.lemma is not None and estimate.conformal is not None  # predicted_estimate gives both
        infos = {"lemma-3.2": estimate.lemma, "conformal": estimate.conformal}
        for kind in sorted(infos, key=lambda kind: kind != estimate.interval):
            method = "predictor" if kind == estimate.interval else f"predictor/{kind}"
            rows.append(
                row(
                    method,
                    estimate.j_hat,
                    infos[kind].lower,
                    infos[kind].upper,
                    f"{kind}, calibrated on {estimate.calibration_policies} policies: "
                    f"{estimate.provenance_text or estimate.method} ({estimate.provenance})",
                )
            )
    data_ref, warnings = None, []
    if data is not None:
        ope = ope_report(candidate, ctx, data, data_path or "", estimators, seed, resamples, model_resamples)
        data_ref, warnings = ope.data, ope.warnings
        for item in ope.estimates:
            rows.append(
                row(
                    item.estimator,
                    item.estimate,
                    item.low,
                    item.high,
                    f"bootstrap {ope.confidence:.0%}, {item.resamples} resamples",
                )
            )
    return CompareReport(
        suite=suite_info(ctx.loaded),
        checkpoint=FileRef(path=str(candidate.path), sha256=candidate.sha256),
        predictor=FileRef(path=str(predictor.path), sha256=predictor.sha256) if predictor else None,
        data=data_ref,
        episodes=episodes,
        j_mc=truth.value if truth else None,
        j_mc_se=truth.standard_error if truth else None,
        rows=rows,
        warnings=warnings,
        provenance=provenance(seed),
    )
