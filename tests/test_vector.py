"""``VectorEnv`` over ``LinearEnv``: auto-reset of the environments that ended, keys, options.

The DMC side (``make``: ``own_keys``, forwarded attributes) is tested in ``test_dmc_env.py``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from delayjax.envs import LinearEnv, VectorEnv

# Env 0 is pushed past the bound (a terminal) by a large action; env 1 stays inside it.
ENV = LinearEnv(action_size=2, episode_length=50, init_scale=0.1, terminal_bound=3.0)
PUSH = jnp.array([[5.0, 0.0], [0.1, 0.0]])


def test_only_the_finished_env_restarts_and_its_action_is_ignored():
    env = VectorEnv(ENV, 2)
    state = env.reset(jax.random.key(0))
    assert state.first.all() and not state.done.any()
    ended = env.step(state, PUSH)
    np.testing.assert_array_equal(ended.done, [True, False])
    np.testing.assert_array_equal(ended.truncated, [False, False])
    assert not ended.first.any()
    nxt = env.step(ended, PUSH)
    np.testing.assert_array_equal(nxt.first, [True, False])
    np.testing.assert_array_equal(nxt.inner.t, [0, 2])
    assert float(nxt.reward[0]) == 0.0 and not nxt.done.any()
    # Env 1 stepped as on its own; env 0 is a fresh episode whatever its action.
    one = jax.tree.map(lambda x: x[1], ended.inner)
    np.testing.assert_array_equal(nxt.obs[1], ENV.step(one, PUSH[1]).obs)
    other = env.step(ended, -PUSH)
    np.testing.assert_array_equal(other.obs[0], nxt.obs[0])
    assert not np.allclose(nxt.obs[0], state.obs[0]), "a new initial state, not the first one"


def test_streams_follow_the_key():
    env = VectorEnv(ENV, 3)

    def run(seed):
        state, obs = env.reset(jax.random.key(seed)), []
        for _ in range(4):
            state = env.step(state, jnp.tile(PUSH[:1], (3, 1)))
            obs.append(np.asarray(state.obs))
        return np.stack(obs)

    a, b = run(0), run(1)
    np.testing.assert_array_equal(run(0), a)
    assert not np.allclose(a, b)
    assert np.unique(a[1].round(6), axis=0).shape[0] == 3, "each env restarts from its own key"


def test_bad_options_fail_clearly():
    with pytest.raises(ValueError, match="own_keys=True needs auto_reset=True"):
        VectorEnv(ENV, 2, auto_reset=False, own_keys=True)
    with pytest.raises(TypeError, match="LinearState carries no key"):
        VectorEnv(ENV, 2, own_keys=True).reset(jax.random.key(0))
    with pytest.raises(ValueError, match="num_envs must be a positive int"):
        VectorEnv(ENV, 0)
    with pytest.raises(AttributeError, match="physics"):
        _ = VectorEnv(ENV, 2).physics
