"""Small tabular MDPs whose values are exact: the ground truth that OPE and the penalty are tested
against, and the setting of the paper's Figs. 6 and 7.

Transitions `[S, A, S]` may sum to less than 1 per (s, a): the missing mass is the probability of
terminating. Episodes start from `start [S]` and last at most `horizon` steps; the exact values
are the finite-horizon ones, by backward recursion, so a trajectory cut at the horizon is exact
too (an infinite-horizon solve would not be when the dynamics can cycle forever).
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp


@flax.struct.dataclass
class TabularMDP:
    transitions: jax.Array  # [S, A, S], rows sum to 1 - P(terminate | s, a)
    rewards: jax.Array  # [S, A], the mean reward
    start: jax.Array  # [S]
    gamma: float = flax.struct.field(pytree_node=False, default=0.9)
    horizon: int = flax.struct.field(pytree_node=False, default=50)
    reward_noise: float = flax.struct.field(pytree_node=False, default=0.0)  # std of a Gaussian on each reward

    @property
    def num_states(self) -> int:
        return self.rewards.shape[0]

    @property
    def num_actions(self) -> int:
        return self.rewards.shape[1]


def random_mdp(
    key: jax.Array,
    num_states: int,
    num_actions: int,
    *,
    termination: float = 0.1,
    deterministic: bool = False,
    reward_noise: float = 0.0,
    gamma: float = 0.9,
    horizon: int = 50,
    start_state: int | None = None,
) -> TabularMDP:
    """Dirichlet transitions scaled by 1 - termination (or, `deterministic`, one fixed next state
    per (s, a) and no termination), uniform rewards in [-1, 1], uniform start unless `start_state`."""
    p_key, r_key, d_key = jax.random.split(key, 3)
    if deterministic:
        next_state = jax.random.randint(d_key, (num_states, num_actions), 0, num_states)
        transitions = jax.nn.one_hot(next_state, num_states)
    else:
        transitions = jax.random.dirichlet(p_key, jnp.ones(num_states), (num_states, num_actions)) * (1 - termination)
    rewards = jax.random.uniform(r_key, (num_states, num_actions), minval=-1.0, maxval=1.0)
    start = jnp.ones(num_states) / num_states if start_state is None else jax.nn.one_hot(start_state, num_states)
    return TabularMDP(transitions, rewards, start, gamma, horizon, reward_noise)


def finite_horizon_q(mdp: TabularMDP, policy: jax.Array) -> jax.Array:
    """Q_t(s, a) for t < horizon by backward recursion: policy `[S, A]` -> `[T, S, A]`."""

    def backward(next_values, _):
        q = mdp.rewards + mdp.gamma * mdp.transitions @ next_values  # [S, A]
        return jnp.sum(policy * q, axis=1), q

    _, q = jax.lax.scan(backward, jnp.zeros(mdp.num_states), None, length=mdp.horizon)
    return q[::-1]


def exact_value(mdp: TabularMDP, policy: jax.Array) -> jax.Array:
    """J = sum_s mu(s) V_0(s): policy `[S, A]` -> []."""
    return mdp.start @ jnp.sum(policy * finite_horizon_q(mdp, policy)[0], axis=1)


def sample_episodes(key: jax.Array, mdp: TabularMDP, policy: jax.Array, episodes: int) -> dict[str, jax.Array]:
    """Episodes under `policy [S, A]`, padded to the horizon: `states, actions [N, T]` int,
    `rewards, behaviour_probs [N, T]`, `mask [N, T]` bool (steps taken)."""
    terminal = mdp.num_states  # an absorbing index past the real states

    def episode(key):
        start_key, step_key = jax.random.split(key)
        first = jax.random.choice(start_key, mdp.num_states, p=mdp.start)

        def step(state, key):
            action_key, next_key, noise_key = jax.random.split(key, 3)
            alive = state != terminal
            safe = jnp.where(alive, state, 0)
            action = jax.random.choice(action_key, mdp.num_actions, p=policy[safe])
            reward = mdp.rewards[safe, action] + mdp.reward_noise * jax.random.normal(noise_key)
            p_next = mdp.transitions[safe, action]
            next_state = jax.random.choice(
                next_key,
                mdp.num_states + 1,
                p=jnp.concatenate([p_next, jnp.maximum(1.0 - jnp.sum(p_next, keepdims=True), 0.0)]),
            )
            out = (safe, action, jnp.where(alive, reward, 0.0), jnp.where(alive, policy[safe, action], 1.0), alive)
            return jnp.where(alive, next_state, terminal), out

        _, (states, actions, rewards, probs, alive) = jax.lax.scan(step, first, jax.random.split(step_key, mdp.horizon))
        return {"states": states, "actions": actions, "rewards": rewards, "behaviour_probs": probs, "mask": alive}

    return jax.vmap(episode)(jax.random.split(key, episodes))
