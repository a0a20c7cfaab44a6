"""Limits on the numbers a user gives, shared by the commands and the Python API: counts are
integers in range, seeds fit JAX's 32-bit keys."""

from __future__ import annotations

from typing import Any

from evagate.errors import InputError

MAX_SEED = 2**32 - 1  # JAX's PRNG keys take 32 bits: a larger seed would alias a smaller one
MAX_STEPS = 10**12  # environment steps of one run: far past any budget, and still exact in float64
MAX_EPISODES = 1_000_000  # Monte Carlo episodes of one measurement
MAX_START_STATES = 1024  # k, the assessment start states of one suite


def check_count(value: Any, field: str, low: int = 1, high: int | None = None) -> int:
    """`value` as an integer in [low, high] -> it, or `InputError` naming `field`."""
    if not isinstance(value, int) or isinstance(value, bool):
        raise InputError(f"must be an integer, not {value!r}", field=field)
    if value < low or (high is not None and value > high):
        bound = f"in {low}..{high:,}" if high is not None else f"at least {low}"
        raise InputError(f"must be {bound}, not {value:,}", field=field)
    return value


def check_seed(seed: Any, field: str = "seed", count: int = 1) -> int:
    """A seed, and the `count` consecutive seeds from it, within 0..MAX_SEED."""
    check_count(seed, field, 0, MAX_SEED)
    if seed + count - 1 > MAX_SEED:
        raise InputError(f"{seed} and the {count - 1} seeds after it pass {MAX_SEED}", field=field)
    return seed


def check_number(value: Any, field: str) -> float:
    """A real number (not a string or a boolean) -> float, or `InputError` naming `field`."""
    if not isinstance(value, int | float) or isinstance(value, bool):
        raise InputError(f"must be a number, not {value!r}", field=field)
    return float(value)
