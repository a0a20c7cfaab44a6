"""Logged behaviour data: the `.npz` format that `evagate log` writes and `evagate ope` reads.

One file holds N trajectories padded to a common T (docs/ope.md, 'Logged data'):

| key | shape, dtype | meaning |
| --- | --- | --- |
| `obs` | `[N, T, *obs]`, the env's dtype | s_t (zeros past a trajectory's end) |
| `actions` | `[N, T]` int32 (discrete) or `[N, T, A]` float32 (continuous) | a_t |
| `rewards` | `[N, T]` float32 | r_t |
| `behaviour_probs` | `[N, T]` float32, discrete actions | pi_b(a_t | s_t), in (0, 1] on every step taken |
| `behaviour_log_probs` | `[N, T]` float32, continuous actions | log pi_b(a_t | s_t), the log-density, finite on every step |
| `lengths` | `[N]` int32 | steps taken, 1..T; a trajectory ends by termination or at `horizon` |
| `env` | `[]` str | the environment id the data come from |
| `horizon` | `[]` int | the cap on a trajectory's length |
| `format_version` | `[]` int | 1 |

A file holds `behaviour_probs` or `behaviour_log_probs`, as its actions are discrete or continuous.
Files are read with `allow_pickle=False`: an `.npz` holding objects is refused, never unpickled.
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from evagate.errors import InputError
from evagate.runtime.atomic import write_bytes_atomic
from evagate.runtime.safe_files import as_float32, load_npz

FORMAT_VERSION = 1
ARRAYS = ("obs", "actions", "rewards", "lengths")
BEHAVIOUR_KEYS = ("behaviour_probs", "behaviour_log_probs")
MAX_LOGGED_BYTES = 4096 * 1024 * 1024  # all arrays of a logged-data file, decompressed


@dataclass(frozen=True)
class LoggedData:
    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    behaviour_probs: np.ndarray | None  # [N, T] discrete actions
    lengths: np.ndarray
    env: str
    horizon: int
    behaviour_log_probs: np.ndarray | None = None  # [N, T] continuous actions

    @property
    def continuous(self) -> bool:
        return self.actions.ndim == 3

    @property
    def trajectories(self) -> int:
        return int(self.actions.shape[0])

    @property
    def mask(self) -> np.ndarray:
        """`[N, T]` bool: the steps taken."""
        return np.arange(self.actions.shape[1])[None, :] < self.lengths[:, None]

    @property
    def steps(self) -> int:
        return int(self.lengths.sum())


def save_logged(path: str | Path, data: LoggedData) -> Path:
    """Write atomically: a temporary sibling, renamed into place."""
    buffer = io.BytesIO()
    if data.continuous:
        assert data.behaviour_log_probs is not None, "continuous actions are logged with behaviour_log_probs"
        behaviour = dict(
            actions=data.actions.astype(np.float32), behaviour_log_probs=data.behaviour_log_probs.astype(np.float32)
        )
    else:
        assert data.behaviour_probs is not None, "discrete actions are logged with behaviour_probs"
        behaviour = dict(actions=data.actions.astype(np.int32), behaviour_probs=data.behaviour_probs.astype(np.float32))
    np.savez_compressed(
        buffer,
        obs=data.obs,
        rewards=data.rewards.astype(np.float32),
        lengths=data.lengths.astype(np.int32),
        env=np.asarray(data.env),
        horizon=np.asarray(data.horizon),
        format_version=np.asarray(FORMAT_VERSION),
        **behaviour,  # type: ignore[arg-type]  # numpy's stub checks **arrays against allow_pickle
    )
    write_bytes_atomic(path, buffer.getvalue())
    return Path(path)


def _scalar_int(raw: dict[str, np.ndarray], key: str, where) -> int:
    value = raw[key]
    if value.shape != () or not np.issubdtype(value.dtype, np.integer):
        raise InputError(f"must be one integer, not shape {list(value.shape)} {value.dtype}", **where(key))
    return int(value)


def _real(raw: dict[str, np.ndarray], key: str, where) -> np.ndarray:
    value = raw[key]
    if value.dtype.kind not in "biuf":  # booleans too: MinAtar's observations are
        raise InputError(f"must hold real numbers, not {value.dtype}", **where(key))
    return value


def load_logged(path: str | Path) -> LoggedData:
    """Read and check a logged-data file. Raises `InputError` naming the file and the field."""
    path = Path(path)
    if not os.path.lexists(path):
        raise InputError("no such logged-data file", file=str(path))
    raw = load_npz(path, max_bytes=MAX_LOGGED_BYTES)
    where = lambda field: dict(file=str(path), field=field)
    for key in (*ARRAYS, "env", "horizon", "format_version"):
        if key not in raw:
            raise InputError("missing from the logged data (evagate's docs/ope.md, 'Logged data')", **where(key))
    for key in raw:
        if key not in (*ARRAYS, *BEHAVIOUR_KEYS, "env", "horizon", "format_version"):
            raise InputError("is not a logged-data key (evagate's docs/ope.md, 'Logged data')", **where(key))
    version = _scalar_int(raw, "format_version", where)
    if version != FORMAT_VERSION:
        raise InputError(f"format version {version} is not {FORMAT_VERSION}", **where("format_version"))
    if raw["env"].shape != () or raw["env"].dtype.kind != "U":
        raise InputError(f"must be one string, not shape {list(raw['env'].shape)} {raw['env'].dtype}", **where("env"))
    horizon = _scalar_int(raw, "horizon", where)
    if horizon < 1:
        raise InputError(f"must be at least 1, not {horizon}", **where("horizon"))
    actions, lengths = raw["actions"], raw["lengths"]
    rewards, obs = _real(raw, "rewards", where), _real(raw, "obs", where)
    continuous = actions.ndim == 3
    behaviour_key = "behaviour_log_probs" if continuous else "behaviour_probs"
    if behaviour_key not in raw:
        kind = "continuous" if continuous else "discrete"
        raise InputError(
            f"missing: {kind} actions need it (evagate's docs/ope.md, 'Logged data')", **where(behaviour_key)
        )
    other = next(key for key in BEHAVIOUR_KEYS if key != behaviour_key)
    if other in raw:
        raise InputError(f"given beside {behaviour_key}: a file holds one of the two", **where(other))
    if actions.ndim not in (2, 3):
        raise InputError(f"must be [N, T] or [N, T, A], not shape {list(actions.shape)}", **where("actions"))
    n, t = actions.shape[:2]
    _real(raw, behaviour_key, where)
    for key in ("rewards", behaviour_key):
        if raw[key].shape != (n, t):
            raise InputError(f"shape {list(raw[key].shape)} differs from actions' {[n, t]}", **where(key))
    if raw["obs"].shape[:2] != (n, t):
        raise InputError(f"shape {list(raw['obs'].shape)} does not start with actions' {[n, t]}", **where("obs"))
    if lengths.shape != (n,) or not np.issubdtype(lengths.dtype, np.integer):
        raise InputError(f"must be [N] integers, not shape {list(lengths.shape)} {lengths.dtype}", **where("lengths"))
    if n == 0 or lengths.min() < 1 or lengths.max() > t:
        raise InputError(f"every length must lie in 1..{t} (and N >= 1)", **where("lengths"))
    mask = np.arange(t)[None, :] < lengths[:, None]
    # Every check reads the values as the estimators will, narrowed to float32 and int32: a float64
    # 1e39 is infinite there, 1e-46 is 0, and an int64 action 2**32 + 1 would wrap to 1.
    if continuous:
        if not np.issubdtype(actions.dtype, np.floating):
            raise InputError(f"continuous actions must be floats, not {actions.dtype}", **where("actions"))
        actions = as_float32(actions)
        if not np.all(np.isfinite(actions[mask])):
            raise InputError("continuous actions must be finite (as float32)", **where("actions"))
    else:
        if not np.issubdtype(actions.dtype, np.integer):
            raise InputError(f"must be integers, not {actions.dtype}", **where("actions"))
        if actions.min() < 0 or actions.max() > np.iinfo(np.int32).max:
            raise InputError("must be action indices, 0 or more and within int32", **where("actions"))
        actions = actions.astype(np.int32)
    rewards = as_float32(rewards)
    if not np.all(np.isfinite(rewards[mask])):
        raise InputError("holds NaN or infinite rewards on steps taken (as float32)", **where("rewards"))
    if obs.dtype.kind == "f" and not np.all(np.isfinite(as_float32(obs)[mask])):
        raise InputError("holds NaN or infinite observations on steps taken (as float32)", **where("obs"))
    behaviour = as_float32(raw[behaviour_key])
    taken = behaviour[mask]
    if continuous and not np.all(np.isfinite(taken)):
        raise InputError(
            "must be finite (as float32) on every step taken (log pi_b of the logged action)", **where(behaviour_key)
        )
    if not continuous and not np.all((taken > 0) & (taken <= 1)):
        raise InputError(
            "must lie in (0, 1] (as float32) on every step taken (pi_b of the logged action)",
            **where("behaviour_probs"),
        )
    if lengths.max() > horizon:
        raise InputError(f"a trajectory is longer than the horizon {horizon}", **where("lengths"))
    if continuous:
        return LoggedData(
            obs,
            actions,
            rewards,
            None,
            lengths.astype(np.int32),
            str(raw["env"]),
            horizon,
            behaviour_log_probs=behaviour,
        )
    return LoggedData(obs, actions, rewards, behaviour, lengths.astype(np.int32), str(raw["env"]), horizon)
