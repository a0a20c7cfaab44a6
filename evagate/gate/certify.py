"""From a predictor's calibration record to intervals, a novelty test, and a verdict.

What the gate promises is marginal: for a candidate exchangeable with the calibration policies
(drawn from the same population), the interval covers its J with probability >= the suite's
confidence c, and the novelty test refuses such a candidate with probability <= the suite's
`novelty_level`. Nothing is promised for a candidate unlike the calibration population; the
novelty test is there to refuse those. See docs/certification.md.

Lemma 3.2: |J - J_hat| <= zeta + |E_mu V_hat - J_hat|, with zeta^2 the predictor's mean squared
value error on the candidate. Neither term is observable at gate time. The error budget 1 - c is
split by the union bound: zeta_hat bounds the candidate's zeta at 1 - ZETA_SHARE (1 - c), the query
margin bounds the query sample's error at 1 - (1 - ZETA_SHARE)(1 - c), so the interval holds at c.
zeta_hat^2 is, by default, the ceil((n + 1) level)-th smallest calibration squared error (a
distribution-free prediction bound for an exchangeable candidate's zeta^2); the Student-t
prediction bound is reported beside it.

Calibration squared errors are de-biased where each sampled deployment state was rolled out
R >= 2 times: per state (mean g - V_hat)^2 - S^2 / R estimates (V - V_hat)^2 without the return
variance; only the final bound is clipped at 0.

The split-conformal interval uses |J - J_hat| of the calibration policies, with each J_hat computed
exactly as `assess` computes it, on its own independent draw of query states, so the scores carry
the query-sampling error the gate's J_hat has. Its half-width is the ceil((n + 1) c)-th smallest
score. A record that predates independent draws has no such scores: its conformal interval adds the
query margin to the quantile at the split levels instead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from scipy.special import stdtrit  # Student-t quantiles; scipy.stats would add 0.3 s to every gate's start

from evagate.errors import CheckpointError
from evagate.report.record import CONFORMAL, LEMMA

ORDER_STATISTIC, STUDENT_T = "order-statistic", "student-t"
# Of the lemma interval's error budget 1 - c, the share given to zeta_hat; the rest bounds the query
# sample's error. zeta_hat is usually the larger term, and its order statistic needs
# ceil(1 / (ZETA_SHARE (1 - c))) - 1 policies to be finite (24 at c = 0.95).
ZETA_SHARE = 0.8

# Where a calibration record's policies came from, most to least independent of the predictor.
ZOO, HELD_OUT, IN_RUN, IN_SAMPLE = "zoo", "held-out", "in-run", "in-sample"
PROVENANCES = (ZOO, HELD_OUT, IN_RUN, IN_SAMPLE)
PROVENANCE_TEXT = {
    ZOO: "held-out policies of a reference population (evagate zoo)",
    HELD_OUT: "held-out policies supplied to evagate calibrate",
    IN_RUN: "snapshots of the predictor's own training run, held out from its fit",
    IN_SAMPLE: "the policies the predictor was fitted on",
}
# The most calibration entries a bundle may claim, and the most numbers per entry: a record is
# read on every gate and must not be a memory bomb.
MAX_CALIBRATION_POLICIES = 100_000
MAX_ENTRY_VALUES = 65_536

Finite = Annotated[float, Field(strict=True, allow_inf_nan=False)]


class CalibrationEntry(BaseModel):
    """One calibration policy as a bundle stores it (JSON). Numbers must be JSON numbers and finite."""

    model_config = ConfigDict(extra="ignore", frozen=True)
    checkpoint: str = ""
    sha256: str = ""
    assessment_returns: list[Finite] = Field(min_length=1, max_length=MAX_ENTRY_VALUES)
    value: Finite  # Monte Carlo J
    value_se: Finite | None = Field(None, ge=0.0)
    predicted: Finite  # mean V_hat over the deployment sample's own start states
    squared_error: Finite = Field(ge=0.0)  # mean (g - V_hat)^2 over the deployment sample (raw)
    gate_j_hat: Finite | None = None  # J_hat as assess computes it, on an independent draw of query states
    debiased_squared_error: Finite | None = None  # mean over states of (mean g - V_hat)^2 - S^2 / R; may be < 0
    rollouts_per_state: int | None = Field(None, ge=1)
    fingerprint: list[list[Finite]] | None = Field(None, max_length=MAX_ENTRY_VALUES)
    episodes: int | None = Field(None, ge=0)


@dataclass(frozen=True)
class Calibration:
    """Calibration policies: squared errors `[n]` (de-biased where every entry allows), conformal
    scores |J - J_hat| `[n]`, assessment returns `[n, k]`, action fingerprints `[n, F]` or None,
    and where the policies came from."""

    squared_errors: np.ndarray
    abs_errors: np.ndarray
    assessment_returns: np.ndarray
    fingerprints: np.ndarray | None
    method: str
    note: str
    provenance: str
    debiased: bool
    independent_queries: bool

    @classmethod
    def from_metadata(cls, calibration: dict[str, Any] | None, file: str | None = None) -> Calibration:
        """Validate a bundle's calibration record. Raises `CheckpointError` naming the entry and field."""
        calibration = calibration or {}
        raw = calibration.get("policies", [])
        where = "metadata.calibration.policies"
        if not isinstance(raw, list):
            raise CheckpointError("must be a list", file=file, field=where)
        if len(raw) > MAX_CALIBRATION_POLICIES:
            raise CheckpointError(
                f"holds {len(raw)} entries (at most {MAX_CALIBRATION_POLICIES})", file=file, field=where
            )
        entries = []
        for i, item in enumerate(raw):
            try:
                entries.append(CalibrationEntry.model_validate(item))
            except ValidationError as exc:
                err = exc.errors()[0]
                loc = ".".join(str(part) for part in err["loc"])
                raise CheckpointError(err["msg"], file=file, field=f"{where}.{i}.{loc}") from None
        lengths = {len(entry.assessment_returns) for entry in entries}
        if len(lengths) > 1:
            raise CheckpointError(
                f"entries hold assessment returns of different lengths {sorted(lengths)}", file=file, field=where
            )
        provenance = calibration_provenance(calibration, entries, file)
        n = len(entries)
        debiased = n > 0 and all(e.debiased_squared_error is not None for e in entries)
        squared = np.asarray([e.debiased_squared_error if debiased else e.squared_error for e in entries], np.float64)
        independent = n > 0 and all(e.gate_j_hat is not None for e in entries)
        absolute = np.asarray(
            [
                abs(e.value - (e.gate_j_hat if independent and e.gate_j_hat is not None else e.predicted))
                for e in entries
            ],
            np.float64,
        )
        returns = np.asarray([e.assessment_returns for e in entries], np.float64).reshape(n, -1 if n else 0)
        fingerprints = None
        present = [e.fingerprint for e in entries if e.fingerprint is not None]
        if n and len(present) == n:
            shapes = {np.shape(fingerprint) for fingerprint in present}
            if len(shapes) != 1 or len(next(iter(shapes))) != 2:
                raise CheckpointError(
                    f"entries hold fingerprints of different shapes {sorted(map(str, shapes))}", file=file, field=where
                )
            fingerprints = np.asarray(present, np.float64).reshape(n, -1)
        return cls(
            squared,
            absolute,
            returns,
            fingerprints,
            str(calibration.get("method", "none")),
            str(calibration.get("note", "")),
            provenance,
            debiased,
            independent,
        )

    @property
    def policies(self) -> int:
        return len(self.squared_errors)

    def half_widths(self, confidence: float, zeta_bound: str = ORDER_STATISTIC) -> dict[str, float]:
        """Each interval's half-width before any query margin: zeta_hat for Lemma 3.2, the
        conformal quantile for the conformal interval."""
        level = confidence if self.independent_queries else zeta_level(confidence)
        return {LEMMA: self.zeta_bounds(confidence)[zeta_bound], CONFORMAL: order_statistic(self.abs_errors, level)}

    def zeta_bounds(self, confidence: float) -> dict[str, float]:
        """zeta_hat by each bound at the lemma interval's zeta level."""
        level = zeta_level(confidence)
        return {
            ORDER_STATISTIC: order_statistic_zeta(self.squared_errors, level),
            STUDENT_T: student_t_zeta(self.squared_errors, level),
        }


def calibration_provenance(calibration: dict[str, Any], entries: list[CalibrationEntry], file: str | None) -> str:
    """The record's `provenance`, or for a record written before it was stored: in-sample for a
    fit's own policies, in-run for training's held-out snapshots (they have no bundle, so no hash),
    held-out otherwise."""
    stated = calibration.get("provenance")
    if stated is not None:
        if stated not in PROVENANCES:
            raise CheckpointError(
                f"unknown provenance {stated!r} (one of {', '.join(PROVENANCES)})",
                file=file,
                field="metadata.calibration.provenance",
            )
        return stated
    if calibration.get("method") == IN_SAMPLE:
        return IN_SAMPLE
    if entries and all(not entry.sha256 for entry in entries):
        return IN_RUN
    return HELD_OUT


@dataclass(frozen=True)
class Interval:
    kind: str  # LEMMA or CONFORMAL
    half_width: float  # +inf when the calibration set cannot support it
    lower: float
    upper: float


@dataclass(frozen=True)
class Novelty:
    """The conformal novelty test of a candidate's behaviour against the calibration policies'.
    p_value: the share of the n + 1 policies (calibration and candidate) at least as novel as the
    candidate; refused iff p_value <= level. `level` is the suite's, or 1 / (n + 1) where so few
    calibration policies allow no smaller p-value (then it is the false-refusal rate)."""

    score: float
    p_value: float
    level: float
    ok: bool
    features: str
    policies: int


@dataclass(frozen=True)
class Criterion:
    """One gate criterion: JUnit shows each as a test case."""

    name: str
    passed: bool
    message: str


@dataclass(frozen=True)
class Decision:
    passed: bool
    criteria: tuple[Criterion, ...]

    @property
    def reasons(self) -> tuple[str, ...]:
        return tuple(criterion.message for criterion in self.criteria)


def zeta_level(confidence: float) -> float:
    return 1.0 - ZETA_SHARE * (1.0 - confidence)


def query_level(confidence: float) -> float:
    return 1.0 - (1.0 - ZETA_SHARE) * (1.0 - confidence)


def order_statistic(values: np.ndarray, level: float) -> float:
    """The ceil((n + 1) level)-th smallest of n values: for an exchangeable next value X,
    P(X <= it) >= level. +inf where n is too small for that rank."""
    scores = np.sort(np.asarray(values, dtype=np.float64))
    rank = math.ceil((len(scores) + 1) * level - 1e-9)
    return float(scores[rank - 1]) if 1 <= rank <= len(scores) else math.inf


def min_policies(level: float) -> int:
    """The fewest exchangeable values for which `order_statistic` at `level` is finite."""
    return math.ceil(level / (1.0 - level) - 1e-9)


def order_statistic_zeta(squared_errors: np.ndarray, level: float) -> float:
    """zeta_hat = sqrt of the order-statistic bound on the candidate's zeta^2, clipped at 0."""
    bound = order_statistic(squared_errors, level)
    return math.sqrt(max(bound, 0.0)) if math.isfinite(bound) else math.inf


def student_t_zeta(squared_errors: np.ndarray, level: float) -> float:
    """zeta_hat^2 = a one-sided Student-t prediction bound for the next policy's zeta^2:
    mean + t_{level, n-1} sd sqrt(1 + 1/n). It assumes roughly normal squared errors; on
    right-skewed ones it under-covers (0.92 at n = 40 for exponential errors at 0.95), which is why
    the order statistic decides by default. +inf below two policies."""
    errors = np.asarray(squared_errors, dtype=np.float64)
    n = len(errors)
    if n < 2:
        return math.inf
    spread = errors.std(ddof=1) * math.sqrt(1.0 + 1.0 / n)
    return math.sqrt(max(errors.mean() + stdtrit(n - 1, level) * spread, 0.0))


def query_margin(values: np.ndarray, level: float) -> tuple[float, float]:
    """J_hat averages V_hat over N sampled query states: the sample mean's own error. -> (standard
    error, one-sided Student-t margin at `level`). One query state (a deterministic start, as in the
    gridworld) has no spread to estimate: both are 0."""
    values = np.asarray(values, dtype=np.float64)
    n = len(values)
    if n < 2:
        return 0.0, 0.0
    se = float(values.std(ddof=1) / math.sqrt(n))
    return se, float(stdtrit(n - 1, level) * se)


def lemma_interval(j_hat: float, zeta: float, margin: float) -> Interval:
    """J_hat ± (zeta_hat + query margin), each at its share of the error budget."""
    half = zeta + margin
    return Interval(LEMMA, half, j_hat - half, j_hat + half)


def conformal_interval(j_hat: float, calibration: Calibration, confidence: float, values: np.ndarray) -> Interval:
    """J_hat ± the split-conformal quantile of the calibration scores."""
    if calibration.independent_queries:
        half = order_statistic(calibration.abs_errors, confidence)
    else:
        half = (
            order_statistic(calibration.abs_errors, zeta_level(confidence))
            + query_margin(values, query_level(confidence))[1]
        )
    return Interval(CONFORMAL, half, j_hat - half, j_hat + half)


# Per-feature scales below this are treated as this: a feature that no policy varies in makes any
# candidate that differs in it novel, which is the point.
SCALE_FLOOR = 1e-6


def novelty_scores(features: np.ndarray, groups: tuple[slice, ...]) -> np.ndarray:
    """Nonconformity of each of n + 1 policies `[n + 1, F]` against the others: the distance to its
    nearest neighbour, each feature scaled by its spread over all n + 1 (a symmetric function of
    the set, so the scores stay exchangeable), each feature group weighted equally. -> `[n + 1]`"""
    scale = np.maximum(features.std(axis=0), SCALE_FLOOR)
    z = features / scale
    d2 = np.zeros((len(z), len(z)))
    for group in groups:
        diff = z[:, None, group] - z[None, :, group]
        d2 += np.mean(diff**2, axis=-1)
    np.fill_diagonal(d2, np.inf)
    return np.sqrt(d2.min(axis=1))


def novelty_test(
    candidate: np.ndarray, calibration: np.ndarray, groups: tuple[slice, ...], level: float, features: str
) -> Novelty:
    """Full-conformal novelty test of `candidate` `[F]` against `calibration` `[n, F]`."""
    n = len(calibration)
    if n == 0:
        return Novelty(math.inf, 0.0, level, False, features, 0)
    everything = np.vstack([calibration, candidate[None]]).astype(np.float64)
    scores = novelty_scores(everything, groups)
    p_value = float(np.mean(scores >= scores[-1] - 1e-12))
    used = max(level, 1.0 / (n + 1))
    return Novelty(float(scores[-1]), p_value, used, p_value > used, features, n)


def _are_probabilities(prints: np.ndarray) -> bool:
    return bool(np.all(prints >= -1e-6) and np.allclose(prints.sum(axis=-1), 1.0, atol=1e-4))


def probability_summary(probs: np.ndarray) -> np.ndarray:
    """`[n, k, A]` action probabilities -> `[n, 3k + 2]`: per state entropy, largest and smallest
    probability; the largest mean probability of one action; the mean entropy (the numpy twin of
    `evagate.nets.predictor.fingerprint_summary`, which certify must not import: it needs no JAX)."""
    p = np.clip(probs, 1e-8, 1.0)
    entropy = -np.sum(p * np.log(p), axis=-1)
    return np.concatenate(
        [entropy, p.max(axis=-1), p.min(axis=-1), p.mean(axis=1).max(axis=-1)[:, None], entropy.mean(axis=1)[:, None]],
        axis=1,
    )


def moments_summary(moments: np.ndarray) -> np.ndarray:
    """`[n, k, 2A]` Gaussian action means and standard deviations -> `[n, 2k + 2]` (the numpy twin
    of `evagate.nets.predictor.moments_summary`)."""
    mean, std = np.split(moments, 2, axis=-1)
    magnitude = np.sqrt(np.mean(mean**2, axis=-1))
    log_std = np.mean(np.log(np.clip(std, 1e-8, None)), axis=-1)
    return np.concatenate([magnitude, log_std, magnitude.mean(axis=1)[:, None], log_std.mean(axis=1)[:, None]], axis=1)


def behaviour_novelty(
    returns: np.ndarray,
    fingerprint: np.ndarray | None,
    calibration: Calibration,
    level: float,
    continuous: bool = False,
) -> Novelty:
    """The candidate's assessment returns `[k]`, and its action fingerprint `[k, ...]` where the
    calibration record holds fingerprints too, against the calibration policies'. Discrete
    fingerprints enter as `probability_summary` statistics, Gaussian ones (`continuous`) as
    `moments_summary` statistics."""
    if calibration.fingerprints is not None and fingerprint is not None:
        fp = np.asarray(fingerprint, np.float64).reshape(-1)
        k = returns.shape[0]
        if fp.shape[0] == calibration.fingerprints.shape[1] and fp.shape[0] % k == 0:
            ours: np.ndarray = fp.reshape(1, k, -1)
            theirs: np.ndarray = calibration.fingerprints.reshape(len(calibration.fingerprints), k, -1)
            if _are_probabilities(ours) and _are_probabilities(theirs):
                # Which action a policy prefers differs between equally good training runs; how
                # decided it is, and whether one action dominates everywhere, does not.
                ours, theirs = probability_summary(ours), probability_summary(theirs)
            elif continuous:  # Gaussian (mean, std) pairs: how large and how decided the actions are
                ours, theirs = moments_summary(ours), moments_summary(theirs)
            else:
                ours, theirs = ours.reshape(1, -1), theirs.reshape(len(theirs), -1)
            width = ours.shape[1]
            return novelty_test(
                np.concatenate([returns, ours[0]]),
                np.hstack([calibration.assessment_returns, theirs]),
                (slice(0, k), slice(k, k + width)),
                level,
                "assessment returns + action fingerprint",
            )
    return novelty_test(
        np.asarray(returns, np.float64),
        calibration.assessment_returns,
        (slice(0, returns.shape[0]),),
        level,
        "assessment returns",
    )


def _unbounded_reason(interval: Interval, calibration_policies: int, confidence: float, zeta_bound: str) -> str:
    if interval.kind == CONFORMAL:
        return (
            f"a conformal interval at confidence {confidence:g} needs at least "
            f"{min_policies(confidence)} calibration policies; the predictor has {calibration_policies}"
        )
    if zeta_bound == ORDER_STATISTIC:
        return (
            f"the order-statistic zeta_hat at level {zeta_level(confidence):g} needs at least "
            f"{min_policies(zeta_level(confidence))} calibration policies; the predictor has {calibration_policies}"
        )
    return f"zeta cannot be estimated from {calibration_policies} calibration policy(ies)"


def _novelty_criterion(novelty: Novelty) -> Criterion:
    if novelty.policies == 0:
        return Criterion(
            "in-distribution", False, "the predictor holds no calibration policies: the error bound does not hold"
        )
    detail = (
        f"{novelty.features}, p = {novelty.p_value:.3g} against {novelty.policies} calibration policies, "
        f"level {novelty.level:.3g}"
    )
    if not novelty.ok:
        return Criterion(
            "in-distribution",
            False,
            f"behaviour unlike every calibration policy ({detail}): the error bound does not hold",
        )
    return Criterion("in-distribution", True, f"behaviour like the calibration policies' ({detail})")


def decide(
    j_hat: float,
    interval: Interval,
    novelty: Novelty,
    rule: str,
    threshold: float,
    calibration: Calibration,
    confidence: float,
    zeta_bound: str = ORDER_STATISTIC,
    accepted_provenance: tuple[str, ...] = (ZOO, HELD_OUT),
    baseline_j_hat: float | None = None,
    margin: float = 0.0,
) -> Decision:
    """The gate's criteria; it PASSES iff all of them pass.

    - threshold: `point` PASS iff J_hat > threshold (Eq. 57); `lower-bound` PASS iff the chosen
      interval's lower end >= threshold.
    - in-distribution: the novelty test does not refuse the candidate's behaviour.
    - calibration (lower-bound only): the calibration's provenance is one the suite accepts; by
      default a record made of the predictor's own run or fit is no basis for certifying another policy.
    - baseline (when a baseline's J_hat is given): not worse than it by more than `margin`. Under
      `lower-bound` the candidate's lower end is held against the baseline's J_hat (the candidate
      carries the burden of proof); under `point`, J_hat against J_hat."""
    criteria = []
    if rule == "point":
        passed = j_hat > threshold
        criteria.append(
            Criterion(
                "threshold",
                passed,
                f"J_hat = {j_hat:.6g} {'>' if passed else '<='} threshold {threshold:g} (point rule)",
            )
        )
    else:
        passed = interval.lower >= threshold
        message = (
            f"lower end of the {interval.kind} interval = {interval.lower:.6g} "
            f"{'>=' if passed else '<'} threshold {threshold:g} (lower-bound rule)"
        )
        if math.isinf(interval.half_width):
            message += "; " + _unbounded_reason(interval, calibration.policies, confidence, zeta_bound)
        criteria.append(Criterion("threshold", passed, message))

    criteria.append(_novelty_criterion(novelty))

    if rule == "lower-bound":
        ok = calibration.provenance in accepted_provenance
        text = PROVENANCE_TEXT[calibration.provenance]
        criteria.append(
            Criterion(
                "calibration",
                ok,
                f"calibrated on {text} ({calibration.provenance})"
                + (
                    ""
                    if ok
                    else ": no basis for certifying another policy (the suite accepts "
                    f"{', '.join(accepted_provenance)}; gate.accept_calibration opts in)"
                ),
            )
        )

    if baseline_j_hat is not None:
        reference = baseline_j_hat - margin
        value, what = (
            (j_hat, "J_hat") if rule == "point" else (interval.lower, f"lower end of the {interval.kind} interval")
        )
        passed = value >= reference
        criteria.append(
            Criterion(
                "baseline",
                passed,
                f"{what} = {value:.6g} {'>=' if passed else '<'} baseline J_hat {baseline_j_hat:.6g} - margin {margin:g}",
            )
        )
    return Decision(passed=all(c.passed for c in criteria), criteria=tuple(criteria))
