"""Every policy kind by the name a bundle stores (`policy_from_config`), and what is done to any
kind: its action fingerprint, and the perturbations reference populations are made of."""

from __future__ import annotations

from typing import Any, cast

import jax
import jax.numpy as jnp
import numpy as np

from evagate.nets.gaussian import GaussianMLPPolicy, MixedGaussianPolicy
from evagate.nets.layered import LayeredCategoricalPolicy, LayeredGaussianPolicy
from evagate.nets.onnx_policy import OnnxCategoricalPolicy, OnnxGaussianPolicy
from evagate.nets.policy import (
    CategoricalMLPPolicy,
    ConfigFieldError,
    MixedCategoricalPolicy,
    Policy,
    TabularPolicy,
    UniformBoxPolicy,
    UniformRandomPolicy,
)


def action_fingerprint(policy: Any, params: Any, obs: jax.Array) -> jax.Array | None:
    """What a white-box policy would do at observations `[k, obs]`, without acting: its action
    probabilities `[k, A]` (discrete), or its action mean and standard deviation `[k, 2A]`
    (Gaussian; the uniform box policy's are those of U[-1, 1]). None where the kind exposes no
    action distribution. Zero environment steps."""
    if hasattr(policy, "action_probs"):
        return jax.vmap(lambda o: policy.action_probs(params, o))(obs)
    if hasattr(policy, "action_moments"):
        return jnp.concatenate(policy.action_moments(params, obs), axis=-1)
    if isinstance(policy, UniformBoxPolicy):
        k = obs.shape[0]
        return jnp.concatenate(
            [jnp.zeros((k, policy.action_dim)), jnp.full((k, policy.action_dim), 1.0 / np.sqrt(3.0))], axis=-1
        )
    return None


def defined_action(policy: Any, params: Any, obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The policy's action at one observation `[*obs]`, and whether it was defined (a bool `[]`):
    the action distribution it was drawn from is finite where the kind exposes one
    (`action_fingerprint`), and so is a continuous action. Sampling and argmax pick an action from
    NaN logits too, so a policy whose outputs overflow in some states would otherwise be judged on
    actions it never chose. A kind that draws its action and its distribution from one costly call
    (the ONNX kinds' host callback) provides `defined_action` itself, and so may a plugin kind."""
    own = getattr(policy, "defined_action", None)
    if own is not None:
        return cast(tuple[jax.Array, jax.Array], own(params, obs, key))
    action = policy.action(params, obs, key)
    checks = []
    if jnp.issubdtype(action.dtype, jnp.floating):
        checks.append(jnp.all(jnp.isfinite(action)))
    distribution = action_fingerprint(policy, params, obs[None])
    if distribution is not None:
        checks.append(jnp.all(jnp.isfinite(distribution)))
    return action, jnp.all(jnp.stack(checks)) if checks else jnp.asarray(True)


# --- perturbations of a policy (reference populations, population co-learning) ---------------


def noisy_params(params: Any, sigma: jax.Array | float, key: jax.Array) -> Any:
    """Each array plus Gaussian noise of `sigma` times its own standard deviation; an observation
    normaliser's statistics (`obs_norm`) are left as they are."""

    def add(path, leaf, leaf_key):
        if any(getattr(entry, "key", None) == "obs_norm" for entry in path):
            return leaf
        scale = jnp.where(jnp.std(leaf) > 0, jnp.std(leaf), 1e-2)
        return leaf + sigma * scale * jax.random.normal(leaf_key, leaf.shape, leaf.dtype)

    leaves, tree = jax.tree_util.tree_flatten_with_path(params)
    keys = jax.random.split(key, len(leaves))
    return jax.tree_util.tree_unflatten(
        tree, [add(path, leaf, k) for (path, leaf), k in zip(leaves, keys, strict=False)]
    )


def perturbed_action(
    policy: Any, params: Any, obs: jax.Array, key: jax.Array, temperature: jax.Array, epsilon: jax.Array
) -> jax.Array:
    """One action `obs [*obs]` of the policy made `temperature` times more random and mixed with
    the uniform policy by `epsilon`."""
    pick_key, act_key = jax.random.split(key)
    if isinstance(policy, CategoricalMLPPolicy):
        logits = policy.logits_and_value(params, obs)[0]
        probs = (1.0 - epsilon) * jax.nn.softmax(logits / temperature) + epsilon / policy.num_actions
        return jax.random.categorical(act_key, jnp.log(probs))
    mean, log_std, _ = policy.distribution_and_value(params, obs)
    gauss_key, uniform_key = jax.random.split(act_key)
    gaussian = mean + temperature * jnp.exp(log_std) * jax.random.normal(gauss_key, mean.shape)
    uniform = jax.random.uniform(uniform_key, mean.shape, minval=-1.0, maxval=1.0)
    return jnp.where(jax.random.bernoulli(pick_key, epsilon), uniform, gaussian)


# The uniform policies hold no parameters; saved as bundles they are the floor every gate must refuse.
POLICY_KINDS = {
    "tabular": TabularPolicy,
    "categorical-mlp": CategoricalMLPPolicy,
    "gaussian-mlp": GaussianMLPPolicy,
    "categorical-mlp-mix": MixedCategoricalPolicy,
    "gaussian-mlp-mix": MixedGaussianPolicy,
    "uniform-random": UniformRandomPolicy,
    "uniform-box": UniformBoxPolicy,
    "layered-categorical": LayeredCategoricalPolicy,
    "layered-gaussian": LayeredGaussianPolicy,
    "onnx-categorical": OnnxCategoricalPolicy,
    "onnx-gaussian": OnnxGaussianPolicy,
}


PLUGIN_KINDS = "evagate.policy_kinds"  # the entry-point group of kinds other packages provide


class KindNotInstalled(KeyError):
    """A bundle names a plugin kind (`DISTRIBUTION/NAME`) that no installed package provides."""

    def __init__(self, kind: str):
        self.kind = kind
        self.distribution = kind.partition("/")[0]
        super().__init__(kind)


class KindFailedToLoad(RuntimeError):
    """An installed plugin kind's module raised while it was imported."""


def plugin_kind(kind: str) -> Any:
    """The class an installed package declares for `kind` in the `evagate.policy_kinds` entry-point
    group. Plugin kinds are named `DISTRIBUTION/NAME`, so a bundle says which package it needs; the
    bundle holds only that name, the config and the arrays, never code."""
    import importlib.metadata

    for entry in importlib.metadata.entry_points(group=PLUGIN_KINDS):
        if entry.name == kind:
            try:
                return entry.load()
            except Exception as exc:  # the plugin's own code failed on import
                raise KindFailedToLoad(
                    f"the {PLUGIN_KINDS} entry point '{entry.value}' failed to load: {exc}"
                ) from None
    raise KindNotInstalled(kind)


def check_config_fields(network: Any) -> None:
    """Each field of a built-in kind holds the type it declares (an int, not a float, a bool or
    NaN; a finite float; a tuple of ints): the dataclass itself checks nothing, and a wrong type
    fails later inside a computation with a message that names no field."""
    import dataclasses
    import math
    import typing

    if not dataclasses.is_dataclass(network):
        return
    hints = typing.get_type_hints(type(network))
    is_int = lambda value: isinstance(value, int) and not isinstance(value, bool)  # noqa: E731
    for field in dataclasses.fields(network):
        value, hint = getattr(network, field.name), hints.get(field.name)
        if hint is int:
            ok, wanted = is_int(value), "an integer"
        elif hint is float:
            ok = (is_int(value) or isinstance(value, float)) and math.isfinite(value)
            wanted = "a finite number"
        elif hint is bool:
            ok, wanted = isinstance(value, bool), "true or false"
        elif hint is str:
            ok, wanted = isinstance(value, str), "a string"
        elif typing.get_origin(hint) is tuple and typing.get_args(hint)[:1] == (int,):
            ok, wanted = isinstance(value, tuple) and all(map(is_int, value)), "a list of integers"
        else:
            continue
        if not ok:
            raise ConfigFieldError(field.name, f"must be {wanted}, not {value!r:.40}")


def policy_from_config(kind: str, config: dict[str, Any]) -> Policy:
    """Rebuild a policy from its metadata. Raises KeyError / TypeError / ValueError on an unknown
    kind or config (`KindNotInstalled` for a plugin kind whose package is missing)."""
    if "weights_in_params" in config:  # a compiled kernel's form (`shared_kernel_form`), never stored
        raise TypeError("weights_in_params is not a field a bundle may set")
    if kind in POLICY_KINDS:
        policy = POLICY_KINDS[kind](**config)
        check_config_fields(policy)
        return policy
    if "/" in kind:
        return plugin_kind(kind)(**config)
    raise KeyError(kind)
