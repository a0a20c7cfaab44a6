"""EvA-RL training: A2C with the predictability penalty and a co-learned predictor (section 3.2,
appendices C and D.1), in PureJaxRL's pattern: `make_train(config, ...)` returns pure functions,
`train(key)` runs the whole thing and can be jitted and vmapped over seeds (on XLA:CPU that
batches the orthogonal initializer's QR, which deadlocked on 2 cores: `training` initialises seeds
one at a time and vmaps `update`); `init` + `update`
are the same computation in pieces, so a driver can checkpoint between updates and resume.

One update (iteration t of Algorithm 1):
1. Assessment rollouts of the current policy from the k stored start-states (set 1: Xi_A for the
   predictor and the errors; set 2, independent, for the chain-rule scores of Eq. 7).
2. A2C batch: `num_envs x num_steps` steps with automatic resets and the deployment time limit.
   Each env carries its episode's start state s_D ~ mu_D, its age and its discounted return, so a
   finished episode yields one Monte Carlo pair (s_D, g(h_D)) for the predictor's buffer, with the
   Xi_A of the policy it is paired with (`TrainConfig.assessment_pairing`).
3. If the buffer holds enough data: N_pred predictor updates on batches drawn from the data of
   the m newest policies (Eq. 44), then the policy update with the penalty (Eq. 45); else plain A2C.

Population co-learning (`TrainConfig.population_copies` > 0): the m newest policies of one run are
near-copies of each other, so a predictor fitted on them learns little about how assessment returns
move J across policies, and gives every candidate the run's J. Every `population_every` updates,
`population_copies` perturbed copies of the current policy or of an older snapshot (logit/std
temperature, epsilon-mixing with the uniform policy, parameter noise) are assessed and rolled out
for whole deployment episodes; their (Xi_A, s_D, g(h_D)) triples join the predictor's fit in a
buffer of their own. They never enter the policy gradient, the penalty or the in-run calibration.

The penalty's error e(s_D) = V(s_D) - psi(s_D; Xi_A) uses the critic's V(s_D) for the episode
start of each step (the Monte Carlo return of an episode is only known when it ends, after its
earlier steps' log-probabilities are gone); see `losses.deployment_penalty_score`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from evagate.envs.base import ActionSpace, EnvAdapter
from evagate.nets.policy import CategoricalMLPPolicy, GaussianMLPPolicy, noisy_params, perturbed_action
from evagate.nets.predictor import TransformerPredictor
from evagate.train.losses import (
    a2c_loss,
    deployment_penalty_score,
    gae_advantages,
    predictability_penalty,
    predictor_loss,
    score_surrogate,
)

sg = jax.lax.stop_gradient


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
    predictor_lr: float = 1e-3
    predictor_batch: int = 256
    predictor_updates: int = 5  # N_pred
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

    @property
    def num_updates(self) -> int:
        return max(1, self.total_timesteps // (self.num_envs * self.num_steps))

    def to_json(self) -> dict[str, Any]:
        data = asdict(self)
        for name, default in _LATER_FIELDS.items():  # absent at their default: older runs still resume
            if data[name] == default:
                data.pop(name)
        return data


# Fields added after runs were checkpointed with this config: absent from its JSON at their defaults.
_LATER_FIELDS = {"stagger_episodes": False, "assessment_pairing": "end", "population_copies": 0,
                 "population_every": 5, "population_episodes": 16, "population_slots": 64,
                 "population_snapshots": 16, "max_temperature": 4.0, "max_epsilon": 0.8, "max_noise": 0.5}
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
        return CategoricalMLPPolicy(observation_shape=obs_shape, num_actions=action_space.n, hidden=config.hidden,
                                    layers=config.layers)
    (action_dim,) = action_space.shape
    return GaussianMLPPolicy(observation_shape=obs_shape, action_dim=action_dim, hidden=config.hidden,
                             layers=config.layers)


# --- population co-learning: perturbed copies of a policy ----------------------------------


class Perturbation(NamedTuple):
    """How a copy departs from its base policy (all scalars `[]`)."""

    snapshot: jax.Array  # int32: -1 the current policy, else the snapshot slot
    temperature: jax.Array  # logits divided by it, or the Gaussian's std multiplied by it
    epsilon: jax.Array  # probability of acting uniformly at random
    noise: jax.Array  # parameter noise, in leaf standard deviations


def draw_perturbation(key: jax.Array, config: TrainConfig, snapshot_count: jax.Array) -> Perturbation:
    """The current policy or (half the time, once there are snapshots) a uniformly chosen older
    one, with one of: nothing, a temperature, epsilon-mixing or parameter noise."""
    base_key, slot_key, kind_key, size_key = jax.random.split(key, 4)
    filled = jnp.minimum(snapshot_count, config.population_snapshots - 1)  # the newest slot holds the current policy
    older = jax.random.bernoulli(base_key, 0.5) & (filled > 0)
    slot = jnp.where(older, jax.random.randint(slot_key, (), 0, jnp.maximum(filled, 1)), -1)
    kind = jax.random.randint(kind_key, (), 0, 4)  # 0 none, 1 temperature, 2 epsilon, 3 noise
    u = jax.random.uniform(size_key)
    temperature = jnp.where(kind == 1, jnp.exp(u * jnp.log(config.max_temperature)), 1.0)
    epsilon = jnp.where(kind == 2, u * config.max_epsilon, 0.0)
    noise = jnp.where(kind == 3, u * config.max_noise, 0.0)
    return Perturbation(slot.astype(jnp.int32), temperature, epsilon, noise)


class Buffer(struct.PyTreeNode):
    """Ring buffer over updates: per slot, the episodes that finished in one update, each with the
    Xi_A of the policy it is paired with (`TrainConfig.assessment_pairing`)."""

    query_obs: jax.Array  # [m, Q, *obs] s_D
    returns: jax.Array  # [m, Q] g(h_D)
    valid: jax.Array  # [m, Q] bool
    assess_returns: jax.Array  # [m, Q, k] the paired policy's g(h_A^i), averaged over M
    policy_index: jax.Array  # [m, Q] update of the paired policy, -1 when empty
    cursor: jax.Array  # [] next slot to write

    @classmethod
    def empty(cls, slots: int, per_slot: int, obs_shape: tuple[int, ...], k: int) -> Buffer:
        return cls(
            query_obs=jnp.zeros((slots, per_slot, *obs_shape), jnp.float32),
            returns=jnp.zeros((slots, per_slot), jnp.float32),
            valid=jnp.zeros((slots, per_slot), bool),
            assess_returns=jnp.zeros((slots, per_slot, k), jnp.float32),
            policy_index=jnp.full((slots, per_slot), -1, jnp.int32),
            cursor=jnp.int32(0),
        )

    def add(self, query_obs, returns, valid, assess_returns, policy_index) -> Buffer:
        i = self.cursor
        return self.replace(
            query_obs=self.query_obs.at[i].set(query_obs),
            returns=self.returns.at[i].set(returns),
            valid=self.valid.at[i].set(valid),
            assess_returns=self.assess_returns.at[i].set(assess_returns),
            policy_index=self.policy_index.at[i].set(jnp.where(valid, policy_index, -1)),
            cursor=(i + 1) % self.returns.shape[0],
        )


class Episodes(struct.PyTreeNode):
    """Per-env bookkeeping of the episode in progress."""

    start_obs: jax.Array  # [N, *obs] s_D of the current episode
    age: jax.Array  # [N] steps since its start
    discounted: jax.Array  # [N] sum gamma^t r_t so far
    undiscounted: jax.Array  # [N] sum r_t so far (the episodic return that is reported)
    counted: jax.Array  # [N] bool: a whole episode from s_D (False for a staggered first episode)
    pair_xi: jax.Array  # [N, k] Xi_A of the policy this episode's return is paired with
    pair_policy: jax.Array  # [N] that policy's update


class RunnerState(struct.PyTreeNode):
    policy_params: Any
    policy_opt: Any
    predictor_params: Any
    predictor_opt: Any
    env_state: Any
    obs: jax.Array
    episodes: Episodes
    buffer: Buffer
    calibration: Buffer
    key: jax.Array
    update: jax.Array  # [] int32
    # Population co-learning only (None otherwise, so a run without it checkpoints as before):
    population: Buffer | None = None  # [slots, episodes] the copies' triples
    snapshots: Any = None  # policy params stacked [population_snapshots, ...]
    snapshot_count: jax.Array | None = None  # [] int32 snapshots pushed so far


class Transition(NamedTuple):
    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    done: jax.Array
    value: jax.Array
    age: jax.Array  # steps since this step's episode started
    start_step: jax.Array  # batch step at which this episode started, -1 if before the batch
    finished_return: jax.Array  # g(h_D) so far: the episode's return where `done`
    finished_undiscounted: jax.Array
    finished_start: jax.Array  # s_D of this step's episode
    counted: jax.Array  # this step's episode runs from s_D for the whole horizon (see stagger_episodes)
    pair_xi: jax.Array  # [k] Xi_A paired with this step's episode (see assessment_pairing)
    pair_policy: jax.Array


@dataclass(frozen=True)
class TrainFns:
    config: TrainConfig
    policy: CategoricalMLPPolicy | GaussianMLPPolicy
    predictor: TransformerPredictor
    init: Callable[[jax.Array], RunnerState]
    update: Callable[..., tuple[RunnerState, dict[str, jax.Array]]]  # (state[, beta]) -> (state, metrics)
    train: Callable[[jax.Array], tuple[RunnerState, dict[str, jax.Array]]]
    start_obs: jax.Array = field(repr=False)  # [k, *obs] assessment start observations
    # Population co-learning: state -> state, before each update where `is_population_update`.
    population_round: Callable[[RunnerState], RunnerState] | None = None


POPULATION_STREAM = 0x50C0  # folded into the update's key for the population round's randomness


def is_population_update(config: TrainConfig, update_index: Any) -> Any:
    """Whether a population round precedes the update with this index."""
    return (update_index % config.population_every) == 0


def fit_pool(buffer: Buffer, population: Buffer | None) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """The predictor's fit data, flattened: query observations, returns, validity and Xi_A of the
    buffer's entries, then of the population's when there is one."""
    obs_shape, k = buffer.query_obs.shape[2:], buffer.assess_returns.shape[-1]
    parts = [buffer] if population is None else [buffer, population]
    return (jnp.concatenate([b.query_obs.reshape((-1, *obs_shape)) for b in parts]),
            jnp.concatenate([b.returns.reshape(-1) for b in parts]),
            jnp.concatenate([b.valid.reshape(-1) for b in parts]),
            jnp.concatenate([b.assess_returns.reshape((-1, k)) for b in parts]))


def make_train(
    config: TrainConfig,
    deployment: EnvAdapter,
    assessment: EnvAdapter,
    start_states: Any,
    frozen_predictor_params: Any = None,
) -> TrainFns:
    """Build `init(key)`, `update(state)` and `train(key)` for one seed (vmap them for several)."""
    if not config.co_learn and frozen_predictor_params is None:
        raise ValueError("a frozen predictor needs its pre-trained parameters")
    obs_shape = deployment.observation_shape
    k = jax.tree_util.tree_leaves(start_states)[0].shape[0]
    policy = policy_for(deployment.action_space, obs_shape, config)
    predictor = TransformerPredictor(num_states=k, observation_shape=obs_shape, num_heads=config.predictor_heads,
                                     hidden_dim=config.predictor_hidden, num_layers=config.predictor_layers)
    env_params = deployment.with_time_limit(deployment.default_params(), config.deployment_horizon)
    assess_params = assessment.default_params()
    start_obs = jax.vmap(lambda s: assessment.reset_to(s, assess_params)[0])(start_states).astype(jnp.float32)
    n, t_steps, m_rollouts, h_a = config.num_envs, config.num_steps, config.rollouts_per_state, config.assessment_horizon
    pair_until = pairing_age(config)

    def schedule(count):
        if not config.anneal_lr:
            return config.lr
        return config.lr * (1.0 - count / config.num_updates)

    policy_tx = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(schedule, eps=1e-5))
    predictor_tx = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.predictor_lr))

    def init(key: jax.Array) -> RunnerState:
        policy_key, predictor_key, env_key, key = jax.random.split(key, 4)
        policy_params = policy.init(policy_key)
        predictor_params = (
            frozen_predictor_params if frozen_predictor_params is not None else predictor.init(predictor_key)
        )
        obs, env_state = jax.vmap(lambda kk: deployment.reset(kk, env_params))(jax.random.split(env_key, n))
        obs = obs.astype(jnp.float32)
        policy_params = policy.observe(policy_params, obs)  # the normalizer starts from the first states
        slots = config.buffer_policies
        if config.stagger_episodes:  # the first episode is cut after horizon - age steps
            age = jax.random.randint(jax.random.fold_in(env_key, 1), (n,), 0, config.deployment_horizon)
            counted = age == 0
        else:
            age, counted = jnp.zeros(n, jnp.int32), jnp.ones(n, bool)
        return RunnerState(
            policy_params=policy_params,
            policy_opt=policy_tx.init(policy_params),
            predictor_params=predictor_params,
            predictor_opt=predictor_tx.init(predictor_params),
            env_state=env_state,
            obs=obs,
            episodes=Episodes(obs, age, jnp.zeros(n), jnp.zeros(n), counted, jnp.zeros((n, k)),
                              jnp.full((n,), -1, jnp.int32)),
            buffer=Buffer.empty(slots, config.episodes_per_policy, obs_shape, k),
            calibration=Buffer.empty(calibration_slots(config), config.episodes_per_policy, obs_shape, k),
            key=key,
            update=jnp.int32(0),
            **population_fields(policy_params),
        )

    def population_fields(policy_params) -> dict[str, Any]:
        if not config.population_copies:
            return {}
        return dict(
            population=Buffer.empty(config.population_slots, config.population_episodes, obs_shape, k),
            snapshots=jax.tree_util.tree_map(
                lambda leaf: jnp.zeros((config.population_snapshots, *leaf.shape), leaf.dtype), policy_params),
            snapshot_count=jnp.int32(0),
        )

    def assessment_rollouts(params, key, act=None):
        """[k, M, H_A] obs, actions, rewards, alive of the current policy (or of `act(obs, key)`)
        from the stored states."""
        act = act or (lambda obs, act_key: policy.action(params, obs, act_key))

        def one(stored, rollout_key):
            obs, state = assessment.reset_to(stored, assess_params)

            def step(carry, step_key):
                obs, state, alive = carry
                act_key, env_key = jax.random.split(step_key)
                obs = obs.astype(jnp.float32)
                action = act(obs, act_key)
                out = assessment.step(env_key, state, action, assess_params)
                done = jnp.logical_or(out.terminated, out.truncated)
                return (out.obs, out.state, alive * (1.0 - done)), (obs, action, out.reward, alive)

            init_carry = (obs, state, jnp.float32(1.0))
            return jax.lax.scan(step, init_carry, jax.random.split(rollout_key, h_a))[1]

        keys = jax.random.split(key, (k, m_rollouts))
        return jax.vmap(lambda s, ks: jax.vmap(lambda kk: one(s, kk))(ks))(start_states, keys)

    def mean_assessment_returns(rollouts) -> jax.Array:
        _, _, rewards, alive = rollouts
        discounts = config.assessment_gamma ** jnp.arange(h_a)
        return jnp.sum(rewards * alive * discounts, axis=-1).mean(axis=1)  # [k]

    def env_step(carry, step_key):
        params, xi_returns, update_index, env_state, obs, episodes, start_step, step_index = carry
        act_key, env_key, reset_key = jax.random.split(step_key, 3)
        action, value = policy.sample(params, obs, act_key)
        out = jax.vmap(lambda kk, s, a: deployment.step(kk, s, a, env_params))(
            jax.random.split(env_key, n), env_state, action
        )
        done = jnp.logical_or(out.terminated, out.truncated)
        if config.stagger_episodes:  # a staggered first episode ends at the horizon of its age
            done = done | (episodes.age + 1 >= config.deployment_horizon)
        reward = out.reward.astype(jnp.float32)
        pairs_now = episodes.age <= pair_until  # this step's policy becomes the episode's pair
        pair_xi = jnp.where(pairs_now[:, None], xi_returns, episodes.pair_xi)
        pair_policy = jnp.where(pairs_now, update_index, episodes.pair_policy)
        discounted = episodes.discounted + (config.gamma ** episodes.age) * reward
        undiscounted = episodes.undiscounted + reward
        reset_obs, reset_state = jax.vmap(lambda kk: deployment.reset(kk, env_params))(jax.random.split(reset_key, n))

        def pick(reset_leaf, step_leaf):
            return jnp.where(done.reshape(done.shape + (1,) * (step_leaf.ndim - 1)), reset_leaf, step_leaf)

        next_state = jax.tree_util.tree_map(pick, reset_state, out.state)
        next_obs = pick(reset_obs.astype(jnp.float32), out.obs.astype(jnp.float32))
        transition = Transition(
            obs=obs, action=action, reward=reward, done=done, value=value,
            age=episodes.age, start_step=start_step,
            finished_return=discounted, finished_undiscounted=undiscounted, finished_start=episodes.start_obs,
            counted=episodes.counted, pair_xi=pair_xi, pair_policy=pair_policy,
        )
        next_episodes = Episodes(
            start_obs=pick(next_obs, episodes.start_obs),
            age=jnp.where(done, 0, episodes.age + 1),
            discounted=jnp.where(done, 0.0, discounted),
            undiscounted=jnp.where(done, 0.0, undiscounted),
            counted=episodes.counted | done,
            pair_xi=pair_xi,  # a new episode takes its pair at its first step
            pair_policy=pair_policy,
        )
        next_start_step = jnp.where(done, step_index + 1, start_step)
        next_carry = (params, xi_returns, update_index, next_state, next_obs, next_episodes, next_start_step,
                      step_index + 1)
        return next_carry, transition

    def deployment_episodes(act, key):
        """Whole episodes of `act(obs, key)` from mu_D, `population_episodes` of them side by side:
        -> start observations `[E, *obs]` and discounted returns `[E]` (the time limit ends each)."""
        e = config.population_episodes
        reset_key, key = jax.random.split(key)
        obs, env_state = jax.vmap(lambda kk: deployment.reset(kk, env_params))(jax.random.split(reset_key, e))
        obs = obs.astype(jnp.float32)

        def step(carry, step_key):
            obs, env_state, alive, discount, total = carry
            act_key, env_key = jax.random.split(step_key)
            action = jax.vmap(act)(obs, jax.random.split(act_key, e))
            out = jax.vmap(lambda kk, st, a: deployment.step(kk, st, a, env_params))(
                jax.random.split(env_key, e), env_state, action)
            total = total + alive * discount * out.reward.astype(jnp.float32)
            alive = alive * (1.0 - jnp.logical_or(out.terminated, out.truncated))
            return (out.obs.astype(jnp.float32), out.state, alive, discount * config.gamma, total), None

        init_carry = (obs, env_state, jnp.ones(e), jnp.float32(1.0), jnp.zeros(e))
        (_, _, _, _, total), _ = jax.lax.scan(step, init_carry, jax.random.split(key, config.deployment_horizon))
        return obs, total

    def population_round(state: RunnerState) -> RunnerState:
        """Push the current policy as a snapshot, then assess and roll out the round's copies
        into the population buffer (see the module docstring). Run before the update of every
        `population_every`-th update index (`is_population_update`); the index is the caller's,
        so that under a vmap over seeds the round stays a branch taken, not a select computed always."""
        key = jax.random.fold_in(state.key, POPULATION_STREAM)
        slot = state.snapshot_count % config.population_snapshots
        snapshots = jax.tree_util.tree_map(lambda ring, leaf: ring.at[slot].set(leaf), state.snapshots,
                                           state.policy_params)
        population = state.population
        for copy_key in jax.random.split(key, config.population_copies):
            draw_key, noise_key, assess_key, episode_key = jax.random.split(copy_key, 4)
            # The snapshot pushed this round is the current policy: draw among the older ones.
            perturbation = draw_perturbation(draw_key, config, state.snapshot_count)
            older = jax.tree_util.tree_map(lambda ring: ring[(slot - 1 - perturbation.snapshot)
                                                             % config.population_snapshots], snapshots)
            base = jax.tree_util.tree_map(lambda current, old: jnp.where(perturbation.snapshot < 0, current, old),
                                          state.policy_params, older)
            copy_params = noisy_params(base, perturbation.noise, noise_key)
            act = lambda obs, act_key: perturbed_action(policy, copy_params, obs, act_key, perturbation.temperature,
                                                        perturbation.epsilon)
            xi = mean_assessment_returns(assessment_rollouts(copy_params, assess_key, act))  # [k]
            query_obs, returns = deployment_episodes(act, episode_key)
            e = config.population_episodes
            population = population.add(query_obs, returns, jnp.ones(e, bool), jnp.broadcast_to(xi, (e, k)),
                                        jnp.full((e,), state.update, jnp.int32))
        return state.replace(population=population, snapshots=snapshots, snapshot_count=state.snapshot_count + 1)

    def psi_and_grad(predictor_params, assess_returns, query_obs):
        """V_hat and dV_hat/dg(h_A) for each query `[S, *obs]` -> `[S]`, `[S, k]`."""
        value_and_grad = jax.value_and_grad(lambda g, q: predictor.value(predictor_params, start_obs, g, q))
        return jax.vmap(value_and_grad, in_axes=(None, 0))(assess_returns, query_obs)

    def update(state: RunnerState, beta: jax.Array | float | None = None) -> tuple[RunnerState, dict[str, jax.Array]]:
        """One update. `beta` (traced, for a sweep vmapped over beta) replaces `config.beta`; the
        penalty's computation is compiled in when `config.beta > 0`, so a sweep sets it to its largest
        beta, and a cell with beta 0 adds a penalty of exactly 0."""
        beta_value = config.beta if beta is None else beta
        key, assess_key, score_key, step_key, pred_key, draw_key = jax.random.split(state.key, 6)
        params = state.policy_params

        # 1. Assessment behaviour Xi_A (set 1) and, independently, trajectories for the scores (set 2).
        xi_returns = mean_assessment_returns(assessment_rollouts(params, assess_key))  # [k]
        score_rollouts = assessment_rollouts(params, score_key) if config.beta > 0 else None

        # 2. The A2C batch.
        episodes_at_start = state.episodes
        carry = (params, xi_returns, state.update, state.env_state, state.obs, state.episodes,
                 jnp.full((n,), -1, jnp.int32), jnp.int32(0))
        carry, batch = jax.lax.scan(env_step, carry, jax.random.split(step_key, t_steps))
        _, _, _, env_state, last_obs, episodes, _, _ = carry
        last_value = policy.value(params, last_obs)
        advantages, targets = jax.vmap(
            lambda r, v, d, lv: gae_advantages(r, v, d, lv, config.gamma, config.gae_lambda), in_axes=(1, 1, 1, 0),
            out_axes=1,
        )(batch.reward, batch.value, batch.done, last_value)  # [T, N]

        # Finished episodes: Monte Carlo pairs (s_D, g(h_D)) for the predictor, and the reported return.
        q = config.episodes_per_policy
        done_flat = (batch.done & batch.counted).reshape(-1)
        finished = jnp.nonzero(done_flat, size=q, fill_value=0)[0]
        finished_valid = jnp.arange(q) < done_flat.sum()
        finished_obs = batch.finished_start.reshape((-1, *obs_shape))[finished]
        finished_returns = batch.finished_return.reshape(-1)[finished]
        finished_xi = batch.pair_xi.reshape((-1, k))[finished]  # [Q, k]
        finished_policy = batch.pair_policy.reshape(-1)[finished]  # [Q]
        episodes_done = done_flat.sum()
        episodic_return = jnp.sum(batch.finished_undiscounted * done_flat.reshape(batch.done.shape)) / jnp.maximum(
            episodes_done, 1)

        predicted_finished = predictor.batch_values(
            state.predictor_params, jnp.broadcast_to(start_obs, (q, *start_obs.shape)), finished_xi, finished_obs)
        predictor_mae = jnp.sum(jnp.abs(finished_returns - predicted_finished) * finished_valid) / jnp.maximum(
            finished_valid.sum(), 1
        )

        # Every n-th policy's data is held out from the fit: it calibrates the final predictor. A ring
        # advances in an update that holds its kind of entry, and the fit's also in any update that is
        # not held out (so with "end" pairing, the m slots are the m newest fitted policies).
        is_held = lambda policy: (policy % config.calibration_every) == config.calibration_every - 1
        held_entry = is_held(finished_policy)
        fit_valid, held_valid = finished_valid & ~held_entry, finished_valid & held_entry
        entries = lambda valid: (finished_obs, finished_returns, valid, finished_xi, finished_policy)
        buffer = jax.lax.cond(fit_valid.any() | ~is_held(state.update), lambda b: b.add(*entries(fit_valid)),
                              lambda b: b, state.buffer)
        calibration = jax.lax.cond(held_valid.any(), lambda c: c.add(*entries(held_valid)), lambda c: c,
                                   state.calibration)
        ready = buffer.valid.sum() >= config.warmup_samples
        population = state.population

        # 3a. Predictor updates (Eq. 44) on the m newest policies' data (and the copies').
        fit_data = fit_pool(buffer, population)

        def predictor_step(carry, step_key):
            p_params, p_opt = carry
            pool_query, pool_returns, pool_valid, pool_xi = fit_data
            weights = pool_valid / jnp.maximum(pool_valid.sum(), 1)
            index = jax.random.choice(step_key, weights.shape[0], (config.predictor_batch,), p=weights)
            query, target, xi = pool_query[index], pool_returns[index], pool_xi[index]
            loss, grads = jax.value_and_grad(
                lambda pp: predictor_loss(
                    predictor.batch_values(pp, jnp.broadcast_to(start_obs, (config.predictor_batch, *start_obs.shape)),
                                           xi, query), target)
            )(p_params)
            updates, p_opt = predictor_tx.update(grads, p_opt, p_params)
            return (optax.apply_updates(p_params, updates), p_opt), loss

        def fit_predictor(carry):
            return jax.lax.scan(predictor_step, carry, jax.random.split(pred_key, config.predictor_updates))

        def skip_predictor(carry):
            return carry, jnp.zeros(config.predictor_updates)

        do_fit = ready & config.co_learn
        (predictor_params, predictor_opt), pred_losses = jax.lax.cond(
            do_fit, fit_predictor, skip_predictor, (state.predictor_params, state.predictor_opt)
        )

        # 3b. The penalty's inputs, with the updated predictor (Eq. 45 uses phi_{t+1}).
        # A frozen, pre-trained predictor gives evaluation feedback from the first update (Fig. 2).
        penalty_on = (ready | (not config.co_learn)) if config.beta > 0 else jnp.bool_(False)
        if beta is not None:
            penalty_on = penalty_on & (beta > 0)
        if config.beta > 0:
            errors, discounts, step_weights, weights, starts_drawn, starts_total = penalty_inputs(
                params, predictor_params, xi_returns, batch, episodes_at_start, draw_key
            )
        # 3c. The policy update.
        def policy_objective(p):
            log_probs, entropies, values = policy.evaluate(p, batch.obs, batch.action)  # [T, N] each
            flat = lambda x: x.reshape((t_steps * n, *x.shape[2:]))
            policy_advantages = flat(advantages)
            if config.normalize_advantages:
                policy_advantages = (policy_advantages - policy_advantages.mean()) / (policy_advantages.std() + 1e-8)
            loss, parts = a2c_loss(flat(log_probs), flat(entropies), flat(values), policy_advantages, flat(targets),
                                   config.vf_coef, config.ent_coef)
            if config.beta > 0:
                deploy = deployment_penalty_score(flat(log_probs), flat(advantages), flat(errors), flat(discounts),
                                                  flat(step_weights))
                s_obs, s_act, s_rew, s_alive = score_rollouts
                s_logp = policy.evaluate(p, s_obs, s_act)[0]
                scores = jax.vmap(jax.vmap(lambda lp, r, a: score_surrogate(lp, r, a, config.assessment_gamma)))(
                    s_logp, s_rew, s_alive
                ).mean(axis=1)  # [k]
                penalty = predictability_penalty(deploy, scores, weights, beta_value)
                loss = loss + jnp.where(penalty_on, penalty, 0.0)
                parts = dict(parts, penalty=penalty)
            return loss, parts

        (loss, parts), grads = jax.value_and_grad(policy_objective, has_aux=True)(params)
        updates, policy_opt = policy_tx.update(grads, state.policy_opt, params)
        # The normalizer carries no gradient (its Adam update is 0); it moves by the batch instead.
        new_params = policy.observe(optax.apply_updates(params, updates), batch.obs)

        metrics = {
            "update": state.update,
            "env_steps": (state.update + 1) * n * t_steps,
            "episodic_return": episodic_return,
            "episodes": episodes_done,
            "predictor_mae": predictor_mae,
            "predictor_loss": pred_losses.mean(),
            "predictor_active": do_fit,
            "buffer_pairs": buffer.valid.sum(),  # against warmup_samples: why a predictor has not started
            "penalty_active": penalty_on,
            "loss": loss,
            **parts,
        }
        if config.beta > 0:
            metrics.update(penalty_starts=starts_drawn, episode_starts=starts_total)
        new_state = state.replace(
            policy_params=new_params, policy_opt=policy_opt, predictor_params=predictor_params,
            predictor_opt=predictor_opt, env_state=env_state, obs=last_obs, episodes=episodes, buffer=buffer,
            calibration=calibration, key=key, update=state.update + 1,
        )
        return new_state, metrics

    def penalty_inputs(params, predictor_params, xi_returns, batch, episodes_at_start, key):
        """Per-step errors e(s_D) of each step's episode start, gamma^age, a weight per step (0 where
        the episode's start was not drawn, starts / drawn where it was), and the chain-rule weights
        c E_{s_D}[e dpsi/dg(h_A^i)] `[k]` (see `losses.predictability_penalty`).

        Candidates are the N episodes in progress when the batch began (their start states were
        carried in) and the episodes that start inside it, at step s >= 1 of an env whose step s - 1
        was done. `penalty_starts` of them are drawn uniformly; both estimates are means over them."""
        first = jnp.zeros((t_steps, n), bool).at[1:].set(batch.done[:-1]).reshape(-1)  # [T * N]
        valid = jnp.concatenate([episodes_at_start.counted, first])  # [N + T * N] candidates
        candidate_obs = lambda i: jnp.where(
            (i < n).reshape((-1,) + (1,) * len(obs_shape)),
            episodes_at_start.start_obs[jnp.minimum(i, n - 1)],
            batch.obs.reshape((-1, *obs_shape))[jnp.maximum(i - n, 0)],
        )
        drawn_count = config.penalty_starts
        priority = jnp.where(valid, jax.random.uniform(key, valid.shape), -1.0)
        _, drawn = jax.lax.top_k(priority, drawn_count)  # uniform without replacement among valid
        drawn_valid = valid[drawn]
        drawn_obs = candidate_obs(drawn)
        drawn_value = policy.value(params, drawn_obs)
        drawn_psi, drawn_grad = psi_and_grad(predictor_params, xi_returns, drawn_obs)
        drawn_error = jnp.where(drawn_valid, drawn_value - drawn_psi, 0.0)  # [P]
        num_valid = valid.sum()
        num_drawn = drawn_valid.sum()
        # Scatter back to the candidates, then to each step through its episode's candidate.
        candidate_error = jnp.zeros(valid.shape).at[drawn].set(drawn_error)
        candidate_drawn = jnp.zeros(valid.shape, bool).at[drawn].set(drawn_valid)
        env_index = jnp.broadcast_to(jnp.arange(n), (t_steps, n))
        step_candidate = jnp.where(batch.start_step >= 0, n + batch.start_step * n + env_index, env_index)
        step_weight = candidate_drawn[step_candidate] * (num_valid / jnp.maximum(num_drawn, 1))
        errors = candidate_error[step_candidate]
        discounts = config.gamma ** batch.age.astype(jnp.float32)
        # Starts during the batch (including those at step 0) per batch step: the rate c.
        count = first.sum() + jnp.sum(episodes_at_start.age == 0)
        rate = count / (t_steps * n)
        weights = rate * jnp.sum(drawn_error[:, None] * drawn_grad, 0) / jnp.maximum(num_drawn, 1)  # [k]
        return errors, discounts, step_weight.astype(jnp.float32), sg(weights), num_drawn, num_valid

    def train(key: jax.Array) -> tuple[RunnerState, dict[str, jax.Array]]:
        def one(state, index):
            if config.population_copies:
                state = jax.lax.cond(is_population_update(config, index), population_round, lambda st: st, state)
            return update(state)

        return jax.lax.scan(one, init(key), jnp.arange(config.num_updates))

    return TrainFns(config, policy, predictor, init, update, train, start_obs,
                    population_round if config.population_copies else None)
