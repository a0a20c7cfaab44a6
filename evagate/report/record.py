"""The gate's report record (docs/contracts.md, 'Report'). Terminal, JSON, JUnit and Markdown views all
render this one record."""

from __future__ import annotations

from typing import Final, Literal

from pydantic import BaseModel, ConfigDict

from evagate.runtime.provenance import library_versions, utc_now
from evagate.version import __version__

# The report's vocabulary, shared by the gate that fills it and the views that show it.
LEMMA, CONFORMAL = "lemma-3.2", "conformal"  # interval kinds
PINNED_BY_SUITE: Final = "suite"  # who pinned the judging predictor (evagate.gate.trust)
PINNED_BY_FLAG: Final = "--predictor-sha256"
NOT_PINNED: Final = "none"
PinnedBy = Literal["suite", "--predictor-sha256", "none"]
PIN_TEXT = {
    PINNED_BY_SUITE: "pinned by the suite (gate.predictor)",
    PINNED_BY_FLAG: "pinned by --predictor-sha256",
    NOT_PINNED: "not pinned (named by --predictor)",
}


# The JSON records' version: a reader checks it before anything else (docs/contracts.md, 'Report').
SCHEMA_VERSION: Final = 1


class _Record(BaseModel):
    # JSON has no infinity: +inf, -inf and NaN are written as the strings "Infinity", "-Infinity"
    # and "NaN", which read back as the same floats (an unbounded interval stays unbounded).
    model_config = ConfigDict(extra="forbid", frozen=True, ser_json_inf_nan="strings")


class _TopRecord(_Record):
    """A record a command writes: versioned, and named by its `kind`."""

    schema_version: Literal[1] = SCHEMA_VERSION

    def to_json(self) -> str:
        """The JSON view, as `--json` writes it."""
        return self.model_dump_json(indent=2) + "\n"


class FileRef(_Record):
    path: str
    sha256: str


class SuiteInfo(_Record):
    name: str
    path: str
    sha256: str


class StateReturns(_Record):
    state: int
    mean: float
    std: float


class AssessmentInfo(_Record):
    k: int
    horizon: int
    gamma: float
    rollouts_per_state: int
    env: str
    returns: list[StateReturns]


class IntervalInfo(_Record):
    half_width: float  # +inf when the calibration set cannot support it (null in JSON)
    lower: float
    upper: float


class Estimate(_Record):
    j_hat: float
    zeta: float  # +inf when it cannot be estimated (serialised as null in JSON)
    zeta_bound: str = "order-statistic"  # which bound `zeta` is
    zeta_bounds: dict[str, float] = {}  # zeta_hat by every bound, at `zeta_level`
    zeta_level: float = 0.96  # the level zeta_hat holds at: its share of the error budget
    lower: float  # of the interval the suite chose (`interval`)
    upper: float
    query_states: int = 1  # N query states J_hat averages over
    query_se: float = 0.0  # standard error of that mean
    query_margin: float = 0.0  # one-sided Student-t margin for it at `query_level`
    query_level: float = 0.99
    confidence: float
    calibration_policies: int
    method: str
    provenance: str = (
        "held-out"  # where the calibration policies came from (evagate.gate.calibration_record.PROVENANCES)
    )
    provenance_text: str = ""
    debiased: bool = False  # squared errors with the return variance subtracted
    independent_queries: bool = False  # calibration J_hat on independent query draws, as the gate's
    note: str = ""
    interval: str = "lemma-3.2"  # which interval lower/upper are: "lemma-3.2" or "conformal"
    lemma: IntervalInfo | None = None  # J_hat ± (zeta + query_margin)
    conformal: IntervalInfo | None = None  # J_hat ± split-conformal quantile of calibration |J - J_hat|


class BaselineInfo(_Record):
    """The deployed policy a candidate is compared with (assess --baseline), by the same predictor."""

    path: str
    sha256: str
    j_hat: float
    lower: float
    upper: float


class GateInfo(_Record):
    rule: str
    threshold: float
    interval: str = "lemma-3.2"
    baseline_margin: float = 0.0  # for the baseline criterion
    baseline: BaselineInfo | None = None


class CriterionInfo(_Record):
    name: str  # threshold, in-distribution, baseline
    passed: bool
    message: str


class InDistribution(_Record):
    """The conformal novelty test of the candidate's behaviour against the calibration policies'."""

    score: float  # nearest-neighbour distance in scaled behaviour features
    ok: bool
    p_value: float = 1.0
    level: float = 0.05  # refused iff p_value <= level
    features: str = "assessment returns"
    calibration_policies: int = 0


class Provenance(_Record):
    evagate: str
    jax: str
    seed: int
    created: str
    versions: dict[str, str]


class Timings(_Record):
    total_s: float
    compile_s: float


class Report(_TopRecord):
    kind: Literal["assess"] = "assess"
    verdict: Literal["PASS", "FAIL"]
    exit_code: int
    reasons: list[str]  # why it FAILed: the failed criteria's messages (empty on PASS)
    notes: list[str] = []  # what a reader must know that is not a failure (e.g. the point rule's intervals)
    criteria: list[CriterionInfo] = []
    suite: SuiteInfo
    checkpoint: FileRef
    predictor: FileRef
    predictor_pin: PinnedBy = "none"  # who pinned the predictor (evagate.gate.trust)
    assessment: AssessmentInfo
    estimate: Estimate
    gate: GateInfo
    in_distribution: InDistribution
    provenance: Provenance
    timings: Timings

    @property
    def passed(self) -> bool:
        return self.verdict == "PASS"


class RankedCandidate(_Record):
    """One candidate's line in a batch (`assess A B ...`)."""

    position: int  # 1-based: the rank with `ranked`, else the order given
    checkpoint: FileRef
    verdict: Literal["PASS", "FAIL"]
    j_hat: float
    lower: float  # of the suite's chosen interval
    upper: float
    failed: list[str]  # the criteria it failed


class BatchReport(_TopRecord):
    """`evagate assess A B ...`: every candidate's report, and their summary. Ranked (`--rank`): by
    the lower end of the suite's interval, PASS first, ties by J_hat; the batch passes when the
    first one does (a candidate ships). Not ranked: in the order given; it passes when all do."""

    kind: Literal["assess-batch"] = "assess-batch"
    verdict: Literal["PASS", "FAIL"]
    exit_code: int
    ranked: bool
    candidates: list[RankedCandidate]
    reports: list[Report]  # in the order of `candidates`
    provenance: Provenance

    @property
    def passed(self) -> bool:
        return self.verdict == "PASS"

    @property
    def best(self) -> Report | None:
        """The candidate that ships: the first PASS in ranking order (None when none passes)."""
        return next((report for report in self.reports if report.passed), None) if self.ranked else None


class ErrorRecord(_TopRecord):
    """What a command that stopped on bad input (exit 2) or a runtime failure (exit 3) writes in
    place of its report, so that CI still has a record."""

    kind: Literal["error"] = "error"
    command: str
    exit_code: int
    errors: list[str]  # one line each, as printed
    provenance: Provenance


class VerifyReport(_TopRecord):
    """`evagate verify`: Monte Carlo truth in the deployment environment beside the prediction."""

    kind: Literal["verify"] = "verify"
    suite: SuiteInfo
    checkpoint: FileRef
    episodes: int
    j_mc: float
    j_mc_se: float
    estimate: Estimate | None
    predictor: FileRef | None
    covered: bool | None  # by the suite's chosen interval
    covered_by: dict[str, bool] = {}  # per interval kind
    provenance: Provenance


class OPEEstimate(_Record):
    estimator: str
    estimate: float
    low: float
    high: float
    resamples: int  # bootstrap resamples behind [low, high]
    undefined_resamples: int = 0  # resamples whose estimate was undefined, left out of [low, high]
    basic_low: float | None = None  # the basic bootstrap interval (2 estimate - the percentile bounds)
    basic_high: float | None = None


class FQERecord(_Record):
    """How FQE's fits ended: at least max(T, 100) Bellman backups, then until a backup changed J by
    at most the tolerance, up to twice that (`evagate.ope.fqe`)."""

    backups: int  # of the point estimate's fit
    converged: bool
    refits: int = 0  # bootstrap refits (FQE, DR, WDR intervals)
    refits_converged: int = 0


class OPEReport(_TopRecord):
    """`evagate ope`: off-policy estimates of the suite's J from logged behaviour data."""

    kind: Literal["ope"] = "ope"
    suite: SuiteInfo
    checkpoint: FileRef
    data: FileRef
    trajectories: int
    steps: int
    horizon: int
    gamma: float
    confidence: float
    effective_sample_size: float  # of the trajectory-wise importance weights: (sum w)^2 / sum w^2
    estimates: list[OPEEstimate]
    fqe: FQERecord | None = None  # None when no model-based estimator ran
    warnings: list[str] = []  # low effective sample size, coarse intervals, FQE not converged
    provenance: Provenance


class CompareRow(_Record):
    method: str  # "predictor" or an OPE estimator
    estimate: float
    low: float
    high: float
    interval: str  # what [low, high] is
    abs_error: float | None  # |estimate - J (Monte Carlo)| when the truth was measured
    covered: bool | None


class CompareReport(_TopRecord):
    """`evagate compare`: the predictor beside OPE on the same candidate, and the Monte Carlo truth."""

    kind: Literal["compare"] = "compare"
    suite: SuiteInfo
    checkpoint: FileRef
    predictor: FileRef | None
    data: FileRef | None
    episodes: int  # Monte Carlo episodes behind j_mc (0: not measured)
    j_mc: float | None
    j_mc_se: float | None
    rows: list[CompareRow]
    warnings: list[str] = []  # the OPE rows' (evagate.ope.evaluate.ope_warnings)
    provenance: Provenance


def provenance(seed: int) -> Provenance:
    versions = library_versions()
    return Provenance(evagate=__version__, jax=versions["jax"], seed=seed, created=utc_now(), versions=versions)


def suite_info(loaded) -> SuiteInfo:
    """From a `suite.LoadedSuite`."""
    return SuiteInfo(name=loaded.suite.name, path=str(loaded.path), sha256=loaded.sha256)


def batch_report(reports: list[Report], ranked: bool, seed: int) -> BatchReport:
    """The batch record of candidates gated together (`evagate.api.assess_many`)."""
    if ranked:
        reports = sorted(reports, key=lambda r: (not r.passed, -r.estimate.lower, -r.estimate.j_hat))
    passed = reports[0].passed if ranked else all(report.passed for report in reports)
    return BatchReport(
        verdict="PASS" if passed else "FAIL",
        exit_code=0 if passed else 1,
        ranked=ranked,
        candidates=[
            RankedCandidate(
                position=index + 1,
                checkpoint=report.checkpoint,
                verdict=report.verdict,
                j_hat=report.estimate.j_hat,
                lower=report.estimate.lower,
                upper=report.estimate.upper,
                failed=[c.name for c in report.criteria if not c.passed],
            )
            for index, report in enumerate(reports)
        ],
        reports=reports,
        provenance=provenance(seed),
    )


# Every record a command writes, by its `kind` (`evagate report schema`).
RECORD_KINDS: dict[str, type[_TopRecord]] = {
    "assess": Report,
    "assess-batch": BatchReport,
    "verify": VerifyReport,
    "ope": OPEReport,
    "compare": CompareReport,
    "error": ErrorRecord,
}
