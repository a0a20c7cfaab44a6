"""Training hyper-parameters (`TrainConfig`), what a run is (`TrainSpec`), and what follows from
them alone: which policy's Xi_A an
episode's return is paired with, and the calibration ring's size."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evagate.envs.base import ActionSpace
from evagate.errors import InputError
from evagate.nets.gaussian import GaussianMLPPolicy
from evagate.nets.policy import CategoricalMLPPolicy


@dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters (PureJaxRL A2C defaults, the paper's D.1 sizes). Frozen: never mutated."""

    total_timesteps: int = 10_000_000
    num_envs: int = 64
    num_steps: int = 100
    lr: float = 5e-3  # benchmarks/results/minatar-lr.md: 1e-2 led at 2M steps but collapsed by 10M
    anneal_lr: bool = True  # PureJaxRL's ANNEAL_LR: linear decay to 0 (benchmarks/results/minatar-reference.md)
    max_grad_norm: float = 0.5
    gamma: float = 0.99
    gae_lambda: float = 0.95
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    # PureJaxRL standardizes each batch's advantages in its policy loss (its A2C is its PPO with one
    # epoch). Raw advantages collapsed SpaceInvaders at 8M steps (benchmarks/results/minatar-reference.md).
    # The penalty's deployment score always uses the raw advantages: it estimates grad V(s_D).
    normalize_advantages: bool = True
    hidden: int = 64
    layers: int = 2
    deployment_horizon: int = 200  # general trajectory length
    assessment_horizon: int = 10
    assessment_gamma: float = 1.0
    rollouts_per_state: int = 1  # M
    beta: float = 0.0
    co_learn: bool = True  # False: the predictor is frozen (given pre-trained parameters)
    # False: plain A2C with the predictor left out of the program (no assessment rollouts, no
    # pairing, no predictor MAE), as a reference zoo trains its runs. Needs beta 0 and co_learn False.
    track_predictor: bool = True
    predictor_lr: float = 1e-3
    predictor_batch: int = 256
    predictor_updates: int = 5  # N_pred
    # The predictor is fitted on every n-th update only (1: Algorithm 1's every update). A lever for
    # speed that changes the algorithm: benchmarks/results/predictor-every.md measures its return and MAE.
    predictor_every: int = 1
    buffer_policies: int = 32  # m: the predictor fits the data of the m newest policies
    episodes_per_policy: int = 64  # at most this many finished episodes are kept per update
    warmup_samples: int = 1024  # buffer entries before the predictor (and the penalty) start
    calibration_every: int = 5  # every n-th policy's data is held out from the fit, for calibration
    calibration_policies: int = 16
    predictor_heads: int = 4
    predictor_hidden: int = 16
    predictor_layers: int = 4
    # Episode starts per batch whose error e(s_D) enters the penalty, drawn uniformly without
    # replacement; their steps are up-weighted by starts / drawn, so the estimate stays unbiased
    # while the predictor runs on a fixed, small number of queries (its cost dominates otherwise).
    penalty_starts: int = 64
    # Long episodes (Brax's 1000 steps) would all end in the same update, and the buffer of the m
    # newest policies would hold their Monte Carlo returns only for m updates after each burst.
    # Staggering truncates each env's first episode after a uniform fraction of the horizon, so
    # episodes then end at an even rate; those first, shortened episodes train A2C but give no
    # (s_D, g(h_D)) pair and no penalty term, and are not in the reported return.
    stagger_episodes: bool = False
    # Which policy's Xi_A a finished episode's Monte Carlo return g(h_D) is paired with in the
    # predictor's buffer. "end": the policy of the update in which the episode ended (Algorithm 1,
    # exact when an episode lies within one update, as on MinAtar). "centre": the policy that acted
    # at the centre of the episode's discount weights (step sum_t t gamma^t / sum_t gamma^t: 99 of
    # Brax's 1000 at gamma 0.99). A 1000-step episode spans 100 updates of 10 steps, and its
    # discounted return was earned mostly by the policies of its first 100-200 steps: paired at the
    # end, the predictor learnt the returns of policies ~90 updates older than the Xi_A it was
    # given, and lagged an improving policy (benchmarks/results/brax-ablations.md: on Reacher,
    # |J_hat - J| 9.2 with "end", 4.0 with "centre").
    assessment_pairing: str = "end"
    # Population co-learning (see the module docstring). 0 copies: off, the paper's Algorithm 1.
    population_copies: int = 0
    population_every: int = 5  # updates between rounds of copies
    population_episodes: int = 16  # whole deployment episodes per copy and round
    population_slots: int = 64  # copies whose data the predictor keeps (a ring)
    population_snapshots: int = 16  # older policies a copy may start from (one pushed per round)
    max_temperature: float = 4.0  # a copy's temperature is log-uniform on [1, max_temperature]
    max_epsilon: float = 0.8  # its uniform-mixing weight uniform on [0, max_epsilon]
    max_noise: float = 0.5  # its parameter noise uniform on [0, max_noise] leaf standard deviations

    def __post_init__(self) -> None:
        check_fields(self)
        if not self.track_predictor and (self.beta > 0 or self.co_learn):
            raise InputError(
                "False (a run without a predictor) needs beta 0 and co_learn False", field="track_predictor"
            )
        if self.population_copies and not self.fits_predictor:
            raise InputError(
                "feed the co-learned predictor's fit: they need predictor_updates > 0", field="population_copies"
            )

    @property
    def fits_predictor(self) -> bool:
        """Whether the run fits its predictor: co-learning, with predictor updates."""
        return self.track_predictor and self.co_learn and self.predictor_updates > 0

    @property
    def keeps_predictor_data(self) -> bool:
        """Whether an update computes Xi_A, pairs its episodes and stores them: only where something
        reads them, the penalty (beta > 0), a fit (co-learning with predictor updates) or a frozen
        predictor's error. A2C at beta 0 with no predictor updates keeps none of it, as a run with
        `track_predictor` False does, and its bundle holds the policy alone."""
        return self.track_predictor and (self.beta > 0 or self.fits_predictor or not self.co_learn)

    @property
    def num_updates(self) -> int:
        return max(1, self.total_timesteps // (self.num_envs * self.num_steps))

    def to_json(self) -> dict[str, Any]:
        data = asdict(self)
        for name, default in _LATER_FIELDS.items():  # absent at their default: older runs still resume
            if data[name] == default:
                data.pop(name)
        return data


# What each field may hold, checked when a config is made (`check_fields`): counts, rates and
# fractions, so a run never starts on a value that would divide by zero or train to NaN.
_AT_LEAST_ONE = (
    "total_timesteps num_envs num_steps hidden layers deployment_horizon assessment_horizon rollouts_per_state "
    "predictor_batch predictor_heads predictor_hidden predictor_layers predictor_every buffer_policies "
    "episodes_per_policy calibration_every calibration_policies penalty_starts population_every "
    "population_episodes population_slots population_snapshots"
).split()
_AT_LEAST_ZERO = ("predictor_updates", "warmup_samples", "population_copies")
_RATES = ("lr", "predictor_lr", "max_grad_norm")  # finite, above 0, and finite in float32
_WEIGHTS = ("ent_coef", "vf_coef", "beta", "max_noise")  # finite, at least 0
_DISCOUNTS = ("gamma", "assessment_gamma")  # in (0, 1]
_FRACTIONS = ("gae_lambda", "max_epsilon")  # in [0, 1]
_FLAGS = ("anneal_lr", "normalize_advantages", "co_learn", "track_predictor", "stagger_episodes")


def check_fields(config: TrainConfig) -> None:
    """Each field's type and range -> `InputError` naming the field."""

    def refuse(name: str, what: str) -> None:
        raise InputError(f"must be {what}, not {getattr(config, name)!r}", field=name)

    for name in _AT_LEAST_ONE + list(_AT_LEAST_ZERO):
        value = getattr(config, name)
        if not isinstance(value, int) or isinstance(value, bool):
            refuse(name, "an integer")
        if value < (0 if name in _AT_LEAST_ZERO else 1):
            refuse(name, "at least 0" if name in _AT_LEAST_ZERO else "at least 1")
    for name in _RATES + _WEIGHTS + _DISCOUNTS + _FRACTIONS + ("max_temperature",):
        value = getattr(config, name)
        if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value):
            refuse(name, "a finite number")
        if name in _RATES and not 0 < value <= float(np.finfo(np.float32).max):  # training computes in float32
            refuse(name, "above 0 and finite in float32")
        if name in _WEIGHTS and value < 0:
            refuse(name, "at least 0")
        if name in _DISCOUNTS and not 0 < value <= 1:
            refuse(name, "in (0, 1]")
        if name in _FRACTIONS and not 0 <= value <= 1:
            refuse(name, "in [0, 1]")
    if config.max_temperature < 1:
        refuse("max_temperature", "at least 1")
    for name in _FLAGS:
        if not isinstance(getattr(config, name), bool):
            refuse(name, "true or false")
    if config.assessment_pairing not in PAIRINGS:
        refuse("assessment_pairing", f"one of {', '.join(PAIRINGS)}")


# Fields added after runs were checkpointed with this config: absent from its JSON at their defaults.
_LATER_FIELDS = {
    "stagger_episodes": False,
    "assessment_pairing": "end",
    "population_copies": 0,
    "population_every": 5,
    "population_episodes": 16,
    "population_slots": 64,
    "population_snapshots": 16,
    "max_temperature": 4.0,
    "max_epsilon": 0.8,
    "max_noise": 0.5,
    "predictor_every": 1,
    "track_predictor": True,
}
PAIRINGS = ("end", "centre")


def pairing_age(config: TrainConfig) -> int:
    """The episode age up to which an episode takes the acting policy's Xi_A as its pair (see
    `TrainConfig.assessment_pairing`): the last step for "end", the discount weights' centre for "centre"."""
    if config.assessment_pairing not in PAIRINGS:
        raise ValueError(f"assessment_pairing must be one of {PAIRINGS}, not {config.assessment_pairing!r}")
    horizon = config.deployment_horizon
    if config.assessment_pairing == "end":
        return horizon
    weights = [config.gamma**t for t in range(horizon)]
    return round(sum(t * w for t, w in enumerate(weights)) / sum(weights))


def pairing_lag_updates(config: TrainConfig) -> int:
    """Updates after a policy's own by which every episode paired with it has ended: 0 for "end";
    for "centre", an episode paired at age `pairing_age` runs at most `horizon - 1 - pairing_age` more steps."""
    remaining = max(0, config.deployment_horizon - 1 - pairing_age(config))  # 0 for "end"
    return -(-remaining // config.num_steps)


def calibration_slots(config: TrainConfig) -> int:
    """The calibration ring's slots (updates in which held-out episodes ended). With "end" pairing a
    held-out policy's episodes all end in its own update: one slot each. With "centre" they end over
    the next `pairing_lag_updates`; the ring (advancing only in updates where a held-out episode
    ended) spans at least the updates of `calibration_policies` held-out policies plus that lag, so
    it holds the newest `calibration_policies` policies whose episodes have all ended, whole."""
    if config.assessment_pairing == "end":
        return config.calibration_policies
    return config.calibration_policies * config.calibration_every + pairing_lag_updates(config) + 1


def policy_for(action_space: ActionSpace, obs_shape: tuple[int, ...], config: TrainConfig):
    """The actor-critic kind for an action space: categorical (MinAtar) or Gaussian (Brax)."""
    if action_space.kind == "discrete":
        assert action_space.n is not None  # a discrete action space has its number of actions
        return CategoricalMLPPolicy(
            observation_shape=obs_shape, num_actions=action_space.n, hidden=config.hidden, layers=config.layers
        )
    (action_dim,) = action_space.shape
    return GaussianMLPPolicy(
        observation_shape=obs_shape, action_dim=action_dim, hidden=config.hidden, layers=config.layers
    )


@dataclass(frozen=True)
class TrainSpec:
    """What a training run is: the suite-derived config, seeds, and predictor mode."""

    config: TrainConfig
    seed: int = 0
    num_seeds: int = 1
    checkpoint_every: int = 50  # updates between checkpoints (the chunk size)
    frozen_predictor: Path | None = None
    # A sweep: one cell per (beta, seed), all vmapped together. `config.beta` must then be the
    # largest of them (the penalty's computation is compiled in once, and scaled per cell).
    betas: tuple[float, ...] = ()

    def to_json(self) -> dict[str, Any]:
        data = {
            "config": self.config.to_json(),
            "seed": self.seed,
            "num_seeds": self.num_seeds,
            "checkpoint_every": self.checkpoint_every,
            "frozen_predictor": str(self.frozen_predictor) if self.frozen_predictor else None,
        }
        if self.betas:  # absent for one beta, so runs from before sweeps existed still resume
            data["betas"] = list(self.betas)
        return data

    @property
    def seeds(self) -> list[int]:
        return [self.seed + i for i in range(self.num_seeds)]

    @property
    def cells(self) -> list[dict[str, Any]]:
        """What each vmapped run is: `{"seed": s}`, or `{"beta": b, "seed": s}` in a sweep."""
        if not self.betas:
            return [{"seed": seed} for seed in self.seeds]
        return [{"beta": beta, "seed": seed} for beta in self.betas for seed in self.seeds]

    def cell_bundle(self, out: Path, cell: dict[str, Any]) -> Path:
        if "beta" in cell:
            return out / f"beta{cell['beta']:g}" / f"seed-{cell['seed']}.ckpt"
        return out / f"seed-{cell['seed']}.ckpt"
