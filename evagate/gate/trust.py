"""Which predictor may judge a candidate: the gate's trust model.

The predictor and its calibration are trusted artifacts; the candidate is untrusted input (in CI it
may come from a hostile pull request). So the predictor is never taken from the candidate by
default: it is the one the suite pins (`gate.predictor: {path, sha256}`), or the one the command
names with `--predictor`, optionally pinned by `--predictor-sha256`. A pinned predictor must match
its content hash, which covers its metadata, its calibration record and every array. A candidate
judges itself only where that bundle is pinned. See docs/threat-model.md.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

from evagate.errors import CheckpointError, InputError
from evagate.report.record import NOT_PINNED, PIN_TEXT, PINNED_BY_FLAG, PINNED_BY_SUITE, PinnedBy
from evagate.suite import LoadedSuite


@dataclass(frozen=True)
class PredictorChoice:
    """Where the judging predictor is, the content hash it must have (None: not pinned), and who pinned it."""

    path: Path
    sha256: str | None
    pinned_by: PinnedBy


def choose_predictor(loaded: LoadedSuite, given: Path | None, given_sha256: str | None) -> PredictorChoice:
    """The predictor to load for a gate run: `given` (the command's `--predictor`) or the suite's
    pin. Raises `InputError` where there is none, or where the command and the suite disagree."""
    pin = loaded.suite.gate.predictor
    if given_sha256 is not None:
        given_sha256 = given_sha256.lower()
        if not re.fullmatch(r"[0-9a-f]{64}", given_sha256):
            raise InputError(
                "must be 64 hexadecimal digits (evagate inspect --sha256 prints a bundle's)", field="--predictor-sha256"
            )
        if given is None and pin is None:
            raise InputError("pins a predictor that is not named: give --predictor too", field="--predictor-sha256")
        if pin is not None and given_sha256 != pin.sha256:
            raise InputError(
                f"differs from the suite's gate.predictor.sha256 ({pin.sha256[:12]}...)",
                file=str(loaded.path),
                field="--predictor-sha256",
            )
    if given is None:
        pinned = suite_pin(loaded)
        if pinned is None:
            raise InputError(
                "no trusted predictor: a candidate's own predictor and calibration never judge it; "
                "give --predictor BUNDLE (and --predictor-sha256) or pin gate.predictor in the suite",
                file=str(loaded.path),
                field="gate.predictor",
            )
        return pinned
    if given_sha256 is not None:
        return PredictorChoice(given, given_sha256, PINNED_BY_FLAG if pin is None else PINNED_BY_SUITE)
    if pin is not None:
        return PredictorChoice(given, pin.sha256, PINNED_BY_SUITE)
    return PredictorChoice(given, None, NOT_PINNED)


def optional_predictor(loaded: LoadedSuite, given: Path | None, given_sha256: str | None) -> PredictorChoice | None:
    """`choose_predictor` for a command that may fall back to the candidate's own predictor
    (`verify`, `compare`): None where nothing names or pins one."""
    if given is None and given_sha256 is None and loaded.suite.gate.predictor is None:
        return None
    return choose_predictor(loaded, given, given_sha256)


def pinned_path(loaded: LoadedSuite) -> Path | None:
    """Where the suite's pinned predictor is (its path is relative to the suite file), or None."""
    pin = loaded.suite.gate.predictor
    return None if pin is None else loaded.path.parent / pin.path


def suite_pin(loaded: LoadedSuite) -> PredictorChoice | None:
    """The suite's pinned predictor, or None. Raises `InputError` naming `gate.predictor.path`
    where nothing is at its path."""
    pin, path = loaded.suite.gate.predictor, pinned_path(loaded)
    if pin is None or path is None:
        return None
    if not os.path.lexists(path):
        raise InputError(
            f"the pinned predictor '{pin.path}' is not there ({path}; the path is relative to the suite file)",
            file=str(loaded.path),
            field="gate.predictor.path",
        )
    return PredictorChoice(path, pin.sha256, PINNED_BY_SUITE)


def load_predictor(choice: PredictorChoice):
    """Load the chosen predictor bundle, refusing it unless its content hash is the pinned one."""
    from evagate.bundle import load_bundle  # orbax and JAX load only when a predictor does

    bundle = load_bundle(choice.path)
    check_pin(choice, bundle.sha256)
    return bundle


def check_pin(choice: PredictorChoice, predictor_sha256: str) -> None:
    """Refuse a predictor whose content hash is not the pinned one."""
    if choice.sha256 is not None and predictor_sha256 != choice.sha256:
        raise CheckpointError(
            f"content sha256 {predictor_sha256[:12]}... is not the pinned {choice.sha256[:12]}... "
            f"({PIN_TEXT[choice.pinned_by]})",
            file=str(choice.path),
            field="metadata.content_sha256",
        )


def check_not_self_judged(candidate_sha256: str, predictor_sha256: str, pinned_by: str, candidate_path: str) -> None:
    """A candidate's own predictor judges it only where that predictor is pinned."""
    if candidate_sha256 == predictor_sha256 and pinned_by == NOT_PINNED:
        raise InputError(
            "is also the predictor: a candidate's own predictor and calibration judge it only when "
            "pinned (--predictor-sha256 or the suite's gate.predictor)",
            file=candidate_path,
            field="--predictor",
        )
