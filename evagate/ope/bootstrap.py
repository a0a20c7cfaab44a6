"""Percentile and basic bootstrap intervals over resampled trajectories (Efron & Tibshirani 1993).

A resample is a vector of multiplicities `[N]` (how often each logged trajectory is drawn), so
every estimator's `weights` argument takes it and the B resamples run as one vmap. The interval
narrows as 1/sqrt(N): trajectories are resampled with replacement, N of them each time.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np


@dataclass(frozen=True)
class Interval:
    """A bootstrap interval: [low, high] the percentile interval (the resamples' quantiles),
    [basic_low, basic_high] the basic one (the quantiles reflected about the estimate,
    2 estimate - q_high and 2 estimate - q_low), which corrects the percentile interval's
    direction where the estimator is biased or skewed."""

    estimate: float
    low: float
    high: float
    confidence: float
    resamples: int  # defined resamples behind the intervals
    undefined: int = 0  # resamples whose estimate is undefined (dropped)
    basic_low: float = float("nan")
    basic_high: float = float("nan")


def resample_weights(key: jax.Array, trajectories: int, resamples: int) -> jax.Array:
    """Multiplicities of N draws with replacement, B times: -> `[B, N]` float32 (each row sums to N)."""
    draws = jax.random.randint(key, (resamples, trajectories), 0, trajectories)
    return jax.vmap(lambda d: jnp.bincount(d, length=trajectories))(draws).astype(jnp.float32)


MAX_RESAMPLED_DRAWS = 2**26  # bootstrap multiplicities held at once, B x N (256 MiB of float32)


def resample_chunks(key: jax.Array, trajectories: int, resamples: int) -> Iterator[jax.Array]:
    """The bootstrap's `[B, N]` multiplicities (`resample_weights`), all B at once where they fit in
    MAX_RESAMPLED_DRAWS, else in chunks of as many rows as fit, each drawn from its own key, so a large
    logged file's bootstrap stays within memory."""
    if resamples * trajectories <= MAX_RESAMPLED_DRAWS:
        yield resample_weights(key, trajectories, resamples)
        return
    rows = max(1, MAX_RESAMPLED_DRAWS // trajectories)
    for index, start in enumerate(range(0, resamples, rows)):
        yield resample_weights(jax.random.fold_in(key, index), trajectories, min(rows, resamples - start))


def percentile_interval(
    estimator: Callable[[jax.Array], jax.Array],
    trajectories: int,
    key: jax.Array,
    resamples: int = 1000,
    confidence: float = 0.95,
) -> Interval:
    """`estimator(weights [N]) -> []` at weights 1, and the central `confidence` interval of its
    bootstrap distribution. Resamples whose estimate is undefined (a self-normalized estimator
    whose weights all vanish) are dropped."""
    estimate = float(estimator(jnp.ones(trajectories, jnp.float32)))
    values = np.asarray(jax.vmap(estimator)(resample_weights(key, trajectories, resamples)))
    return interval_from_resamples(estimate, values, confidence)


def interval_from_resamples(estimate: float, values: np.ndarray, confidence: float) -> Interval:
    """The central `confidence` interval of bootstrap `values [B]`, dropping undefined ones (and
    counting them)."""
    values = np.asarray(values, np.float64)
    drawn = len(values)
    values = values[np.isfinite(values)]
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(values, [alpha, 1.0 - alpha]) if len(values) else (np.nan, np.nan)
    return Interval(
        float(estimate),
        float(low),
        float(high),
        confidence,
        int(len(values)),
        drawn - len(values),
        float(2 * estimate - high),
        float(2 * estimate - low),
    )
