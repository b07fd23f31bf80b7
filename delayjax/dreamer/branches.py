"""The pieces of the delay-aware filter (:mod:`delayjax.dreamer.delayed`): a branch's state, the
per-step inputs, the replay fields of the wrapper's records and array helpers (batch-major
``[B, T, ...]`` at the boundaries)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from delayjax.delays.wrapper import StepRecord


class Branch(NamedTuple):
    """A state of the filter: ``h`` ``[..., deter]``, the ``z`` sample ``[..., stoch, classes]``
    and the posterior and prior probabilities of ``z`` it was drawn from (unimix applied)."""

    deter: jax.Array
    stoch: jax.Array
    post: jax.Array
    prior: jax.Array


class StepInput(NamedTuple):
    """Per-step inputs of the filter: the observation's part of the posterior's first layer
    (``RSSM.posterior_input`` of its tokens, ``[..., hidden]``, computed before the filter's
    scan and shared by the branches), whether the step is observed (bool; else ``z`` comes from
    the prior) and the Gumbel noise of its ``z`` sample ``[..., stoch, classes]``, shared by
    the step's branches (common random numbers)."""

    post_in: jax.Array
    observed: jax.Array
    noise: jax.Array


class OpenInput(NamedTuple):
    """Per-step inputs of the open-loop prior: the posterior state (``deter``, ``stoch``) the
    next block starts from and the noise of the branches' imagined ``z``."""

    deter: jax.Array
    stoch: jax.Array
    noise: jax.Array


def stream_fields(record: StepRecord) -> dict:
    """The replay fields of the wrapper's released records, without the latent."""
    return dict(
        obs=record.obs,
        action=record.action.astype(jnp.float32),
        reward=record.reward.astype(jnp.float32),
        is_first=record.first,
        is_last=record.last,
        is_terminal=record.terminal,
        valid=record.valid,
        executed_age=record.executed_age.astype(jnp.int32),
        prev_age=record.prev_executed_age.astype(jnp.int32),
        action_buffer=record.action_buffer.astype(jnp.float32),
    )


def expand(cond: jax.Array, like: jax.Array) -> jax.Array:
    return cond.reshape(cond.shape + (1,) * (like.ndim - cond.ndim))


def where(cond: jax.Array, a: jax.Array, b: jax.Array) -> jax.Array:
    return jnp.where(expand(cond, a), a, b)


def swap_tree(tree):
    """``[B, T, ...] <-> [T, B, ...]`` on every leaf."""
    return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), tree)


def gumbel_noise(key: jax.Array, B: int, T: int, shape: tuple[int, ...]) -> jax.Array:
    """Gumbel noise ``[B, T, *shape]``: step ``t`` draws ``gumbel(split(key, T)[t], [B, ...])``,
    the draws of ``RSSM.observe`` with the same key."""
    keys = jax.random.split(key, T)
    noise = jax.vmap(lambda k: jax.random.gumbel(k, (B, *shape), jnp.float32))(keys)
    return jnp.swapaxes(noise, 0, 1)


def path_actions(issued: jax.Array, ages: jax.Array, resets: jax.Array, dmax_a: int) -> jax.Array:
    """The executed actions ``[B, T, A]`` of a path: ``issued[k + dmax_a - e_k]``, zeros for
    actions issued before the episode's start (the default action)."""
    T = ages.shape[1]
    k = jnp.arange(T)
    idx = k + dmax_a - ages
    last_reset = jax.lax.cummax(jnp.where(resets, k, -(2**30)), axis=1)
    acts = jnp.take_along_axis(issued, jnp.clip(idx, 0, issued.shape[1] - 1)[..., None], 1)
    return jnp.where((idx <= last_reset + dmax_a)[..., None], 0.0, acts)


__all__ = [
    "Branch",
    "OpenInput",
    "StepInput",
    "expand",
    "gumbel_noise",
    "path_actions",
    "stream_fields",
    "swap_tree",
    "where",
]
