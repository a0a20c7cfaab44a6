"""A predictor's calibration record as a bundle stores it: its entries (validated, with limits on
every size), the arrays the bounds read, and where its policies came from (provenance)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import ValidationError

from evagate.errors import CheckpointError
from evagate.evaluation.records import CalibrationEntry
from evagate.gate.bounds import (
    ORDER_STATISTIC,
    STUDENT_T,
    order_statistic,
    order_statistic_zeta,
    student_t_zeta,
    zeta_level,
)
from evagate.report.record import CONFORMAL, LEMMA

# Where a calibration record's policies came from, most to least independent of the predictor.
ZOO, HELD_OUT, IN_RUN, IN_SAMPLE = "zoo", "held-out", "in-run", "in-sample"


PROVENANCES = (ZOO, HELD_OUT, IN_RUN, IN_SAMPLE)


PROVENANCE_TEXT = {
    ZOO: "held-out policies of a reference population (evagate zoo)",
    HELD_OUT: "held-out policies supplied to evagate calibrate",
    IN_RUN: "snapshots of the predictor's own training run, held out from its fit",
    IN_SAMPLE: "the policies the predictor was fitted on",
}


# The most calibration entries a bundle may claim (records.MAX_ENTRY_VALUES bounds each entry): a
# record is read on every gate and must not be a memory bomb.
MAX_CALIBRATION_POLICIES = 100_000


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
    entries: tuple[CalibrationEntry, ...] = ()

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
        absolute = np.asarray([abs(e.value - (e.gate_estimate if independent else e.predicted)) for e in entries])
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
            tuple(entries),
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
