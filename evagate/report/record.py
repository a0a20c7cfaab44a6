"""The gate's report record (docs/contracts.md, 'Report'). Terminal, JSON, JUnit and Markdown views all
render this one record."""

from __future__ import annotations

from typing import Final, Literal

from pydantic import BaseModel, ConfigDict

from evagate import __version__
from evagate.runtime.provenance import library_versions, utc_now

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


class _Record(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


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


class Report(_Record):
    verdict: Literal["PASS", "FAIL"]
    exit_code: int
    reasons: list[str]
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


class VerifyReport(_Record):
    """`evagate verify`: Monte Carlo truth in the deployment environment beside the prediction."""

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


class OPEReport(_Record):
    """`evagate ope`: off-policy estimates of the suite's J from logged behaviour data."""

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
    provenance: Provenance


class CompareRow(_Record):
    method: str  # "predictor" or an OPE estimator
    estimate: float
    low: float
    high: float
    interval: str  # what [low, high] is
    abs_error: float | None  # |estimate - J (Monte Carlo)| when the truth was measured
    covered: bool | None


class CompareReport(_Record):
    """`evagate compare`: the predictor beside OPE on the same candidate, and the Monte Carlo truth."""

    suite: SuiteInfo
    checkpoint: FileRef
    predictor: FileRef | None
    data: FileRef | None
    episodes: int  # Monte Carlo episodes behind j_mc (0: not measured)
    j_mc: float | None
    j_mc_se: float | None
    rows: list[CompareRow]
    provenance: Provenance


def provenance(seed: int) -> Provenance:
    versions = library_versions()
    return Provenance(evagate=__version__, jax=versions["jax"], seed=seed, created=utc_now(), versions=versions)


def suite_info(loaded) -> SuiteInfo:
    """From a `suite.LoadedSuite`."""
    return SuiteInfo(name=loaded.suite.name, path=str(loaded.path), sha256=loaded.sha256)
