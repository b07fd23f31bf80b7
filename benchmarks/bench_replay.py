"""A replay full of random records, for the update benchmarks (no environment needed)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from delayjax import replay as rb


def filled_replay(agent, config: rb.ReplayConfig, key: jax.Array) -> rb.ReplayState:
    """``config.capacity`` steps of random records for each of ``config.num_envs`` envs, shaped
    after ``agent.example_record()`` (categorical latents drawn among the agent's classes)."""
    spec = agent.example_record()

    def leaf(k, s):
        shape = (config.num_envs, config.capacity, *s.shape)
        if s.dtype == jnp.uint8:
            high = agent.config.classes if s.shape == (agent.config.stoch,) else 256
            return jax.random.randint(k, shape, 0, high).astype(jnp.uint8)
        if s.dtype == jnp.bool_:
            return jax.random.bernoulli(k, 0.01, shape)
        return jax.random.normal(k, shape).astype(s.dtype)

    keys = dict(zip(spec, jax.random.split(key, len(spec)), strict=True))
    full = jnp.int32(config.capacity)
    return rb.ReplayState({n: leaf(keys[n], s) for n, s in spec.items()}, full, full)


def update_scan(agent, config: rb.ReplayConfig, batch: int, updates: int):
    """``run(carry, key) -> (carry, losses [updates])``: ``updates`` DreamerV3 updates in one
    ``lax.scan``, each sampling ``batch`` windows from the replay of ``carry = (train, replay)``,
    training on them and writing the posteriors back (in ``config.shards`` env groups)."""

    def one(carry, key):
        train, replay = carry
        k_sample, k_train = jax.random.split(key)
        windows, (env, start) = rb.sample(replay, k_sample, batch, config)
        train, post, metrics = agent.train(train, windows, k_train)
        replay = rb.update(replay, (env, start + 1), agent.write_back(post), shards=config.shards)
        return (train, replay), metrics["loss"]

    def run(carry, key):
        return jax.lax.scan(one, carry, jax.random.split(key, updates))

    return run
