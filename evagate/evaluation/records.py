"""Typed records of measured policies: what `fit`, `calibrate` and a zoo read by name.

- `PolicyRecord`: one policy's measurement (`evagate.evaluation.fit.policy_record`, or a zoo
  member's stored `.npz`): assessment behaviour, action fingerprint, a deployment sample and an
  independent draw of the suite's query states.
- `CalibrationEntry`: one calibration policy as a bundle's JSON stores it, validated on read
  (finite numbers, limits on every size); `to_json` is what is written.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

# The most numbers a calibration entry may hold per array: a record is read on every gate and
# must not be a memory bomb.
MAX_ENTRY_VALUES = 65_536


@dataclass(frozen=True)
class PolicyRecord:
    """One policy's measurement for fitting or calibration.

    - assessment_returns `[k]`: mean discounted return from each assessment start state;
    - start_obs `[k, *obs]`: the observations at those states;
    - fingerprint `[k, F]` or None: the policy's action distribution there (white-box predictors);
    - query_obs `[S, *obs]` and deployment_returns `[S, R]`: S deployment start states, R rollouts each;
    - gate_query_obs `[N, *obs]`: an independent draw of the suite's query states, where J_hat is
      computed as `assess` computes it;
    """

    checkpoint: str
    sha256: str
    assessment_returns: np.ndarray
    fingerprint: np.ndarray | None
    start_obs: np.ndarray
    query_obs: np.ndarray
    gate_query_obs: np.ndarray
    deployment_returns: np.ndarray

    def __post_init__(self) -> None:
        """Raises ValueError when the arrays do not describe one policy (a damaged measurement file)."""
        returns = np.asarray(self.deployment_returns)
        if returns.ndim == 1:  # one rollout per state
            object.__setattr__(self, "deployment_returns", returns[:, None])
        if self.deployment_returns.ndim != 2 or self.deployment_returns.shape[0] != len(self.query_obs):
            raise ValueError(f"deployment returns {returns.shape} for {len(self.query_obs)} deployment states")
        if np.ndim(self.assessment_returns) != 1 or len(self.assessment_returns) != len(self.start_obs):
            raise ValueError(
                f"assessment returns {np.shape(self.assessment_returns)} for {len(self.start_obs)} start states"
            )

    @property
    def value(self) -> float:
        """The Monte Carlo J of the deployment sample."""
        return float(self.deployment_returns.mean())

    @property
    def state_values(self) -> np.ndarray:
        """Each deployment state's mean return over its R rollouts `[S]` (float64)."""
        return np.asarray(self.deployment_returns, np.float64).mean(axis=1)

    @property
    def value_se(self) -> float:
        """The standard error of J over the deployment states (0 for a single state)."""
        per_state = self.state_values
        return float(per_state.std(ddof=1) / np.sqrt(len(per_state))) if len(per_state) > 1 else 0.0

    @property
    def episodes(self) -> int:
        return int(self.deployment_returns.size)

    def with_assessment(
        self, start_obs: np.ndarray, assessment_returns: np.ndarray, fingerprint: np.ndarray | None
    ) -> PolicyRecord:
        """The same policy and deployment sample, measured with another assessment."""
        return dataclasses.replace(
            self, start_obs=start_obs, assessment_returns=assessment_returns, fingerprint=fingerprint
        )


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

    @property
    def gate_estimate(self) -> float:
        """J_hat as the gate computes it where the entry has it, else on the sample's own states."""
        return self.predicted if self.gate_j_hat is None else self.gate_j_hat

    def to_json(self) -> dict[str, Any]:
        return self.model_dump(mode="json", exclude_none=True)
