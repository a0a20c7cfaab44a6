"""The conformal novelty test: is a candidate's assessment behaviour (and action fingerprint) like
the calibration policies'? Refused at the suite's level, so an exchangeable candidate is refused at
a known rate."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from evagate.gate.calibration_record import Calibration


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
    `evagate.nets.predictor.fingerprint_summary`, which the gate must not import: it needs no JAX)."""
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
    if calibration.fingerprints is not None and fingerprint is None:
        # A kind that exposes no action distribution is not thereby exempt from the fingerprint
        # half of the test: the calibration policies were compared on theirs.
        features = "no action fingerprint (the kind exposes no action distribution; the calibration policies have one)"
        return Novelty(math.inf, 0.0, level, False, features, len(calibration.fingerprints))
    if calibration.fingerprints is not None and fingerprint is not None:
        fp = np.asarray(fingerprint, np.float64).reshape(-1)
        k = returns.shape[0]
        if fp.shape[0] != calibration.fingerprints.shape[1] or fp.shape[0] % k != 0:
            # Not comparable with the calibration policies' is not like them: comparing the returns
            # alone would let a candidate switch the fingerprint half of the test off.
            features = "action fingerprint of another shape than the calibration policies'"
            return Novelty(math.inf, 0.0, level, False, features, len(calibration.fingerprints))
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
