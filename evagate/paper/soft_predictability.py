"""The soft EvA-RL objective on tabular MDPs, exactly (section 3.1, appendix A; Figs. 6 and 7).

With the linear predictor of Eq. 3 / Eq. 9 over k assessment start-states and a similarity
f(s, s') = phi(s)^T phi(s'), the predicted values are V_hat = M V with M = diag(F 1)^-1 F (Eq. 11),
the squared value-prediction error is zeta^2 = V^T Q V with Q = (I - M)^T diag(mu) (I - M)
(Eq. 12), and soft EvA-RL maximizes mu^T V - beta V^T Q V over policies (Eq. 13). Everything here
is a linear solve, so a softmax policy is trained by exact gradient ascent (jax.grad through the
solve), vmapped over trials and betas.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import optax


def discounted_values(transitions: jax.Array, rewards: jax.Array, policy: jax.Array, gamma: float) -> jax.Array:
    """V^pi = (I - gamma P_pi)^-1 r_pi: `[S, A, S]`, `[S, A]`, `[S, A]` -> `[S]` (rows of P may sum
    to less than 1: the missing mass terminates)."""
    p_pi = jnp.einsum("sa,sat->st", policy, transitions)
    r_pi = jnp.sum(policy * rewards, axis=1)
    return jnp.linalg.solve(jnp.eye(rewards.shape[0]) - gamma * p_pi, r_pi)


def predictor_matrix(phi: jax.Array, assessment_states: tuple[int, ...]) -> jax.Array:
    """M `[S, S]` with V_hat = M V (Eq. 9-11): row s weights the assessment states' values by
    f(s, s^i) / sum_j f(s, s^j), every other column 0. phi `[S, d]` with positive inner products."""
    index = jnp.asarray(assessment_states)
    similarity = phi @ phi[index].T  # f(s, s^i), [S, k]
    weights = similarity / jnp.sum(similarity, axis=1, keepdims=True)
    return jnp.zeros((phi.shape[0], phi.shape[0])).at[:, index].set(weights)


def predictability_quadratic(m: jax.Array, mu: jax.Array) -> jax.Array:
    """Q = (I - M)^T diag(mu) (I - M), so zeta^2 = V^T Q V (Eq. 12): `[S, S]`, `[S]` -> `[S, S]`."""
    residual = jnp.eye(m.shape[0]) - m
    return residual.T @ (mu[:, None] * residual)


@dataclass(frozen=True)
class PolicyQuality:
    j: jax.Array  # mu^T V
    j_hat: jax.Array  # mu^T M V
    zeta_squared: jax.Array  # V^T Q V


def policy_quality(transitions, rewards, mu, gamma: float, m: jax.Array, policy: jax.Array) -> PolicyQuality:
    values = discounted_values(transitions, rewards, policy, gamma)
    # zeta^2 = V^T Q V written as mu^T ((I - M) V)^2: the same number, but a sum of squares cannot
    # round below zero where V is (near) constant, as the quadratic form can.
    residual = values - m @ values
    return PolicyQuality(j=mu @ values, j_hat=mu @ (m @ values), zeta_squared=mu @ (residual * residual))


def soft_predictability_policy(
    transitions, rewards, mu, gamma: float, m: jax.Array, beta: jax.Array, steps: int = 2000, lr: float = 0.05
) -> jax.Array:
    """Softmax logits `[S, A]` maximizing Eq. 13 by exact gradient ascent (Adam) from uniform logits.

    Every beta starts from the same point, so differences across beta come from the objective."""
    num_states, num_actions = rewards.shape
    optimizer = optax.adam(lr)

    def negative_objective(logits):
        quality = policy_quality(transitions, rewards, mu, gamma, m, jax.nn.softmax(logits))
        return -(quality.j - beta * quality.zeta_squared)

    def step(carry, _):
        logits, state = carry
        updates, state = optimizer.update(jax.grad(negative_objective)(logits), state, logits)
        return (optax.apply_updates(logits, updates), state), None

    logits = jnp.zeros((num_states, num_actions))
    (logits, _), _ = jax.lax.scan(step, (logits, optimizer.init(logits)), None, length=steps)
    return logits


def relaxed_upper_bound(q: jax.Array, mu: jax.Array, zeta: jax.Array) -> jax.Array:
    """Appendix A.3, Eq. 18: epsilon sqrt(mu^T Q^+ mu) with epsilon = zeta.

    It is the maximum of mu^T V over {V^T Q V <= epsilon^2} only when mu is orthogonal to Q's
    null space. Constant value vectors are always in that null space (M 1 = 1: a predictor that
    averages values predicts a constant exactly) and mu^T 1 = 1, so the relaxed problem is
    unbounded (as section 3.1 says of the soft problem) and this number bounds nothing in general;
    the benchmark reports how often it fails."""
    # mu^T Q^+ mu from Q's eigendecomposition (Q is symmetric PSD): a sum of non-negative terms over
    # the eigenvalues above pinv's cut-off, where pinv's product rounded below zero on some CPUs.
    eigenvalues, vectors = jnp.linalg.eigh(q)
    cutoff = 10 * q.shape[0] * jnp.finfo(q.dtype).eps * jnp.max(jnp.abs(eigenvalues))
    kept = eigenvalues > cutoff
    projections = vectors.T @ mu
    return zeta * jnp.sqrt(jnp.sum(jnp.where(kept, projections**2 / jnp.where(kept, eigenvalues, 1.0), 0.0)))
