"""The gate's report record (DESIGN.md, 'Report'). Terminal, JSON (and later JUnit and
Markdown) views all render this one record."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict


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


class Estimate(_Record):
    j_hat: float
    zeta: float  # +inf when it cannot be estimated (serialised as null in JSON)
    lower: float
    upper: float
    confidence: float
    calibration_policies: int
    method: str
    note: str = ""


class GateInfo(_Record):
    rule: str
    threshold: float


class InDistribution(_Record):
    score: float
    ok: bool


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
    suite: SuiteInfo
    checkpoint: FileRef
    predictor: FileRef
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
    covered: bool | None
    provenance: Provenance
