"""Cost of one update of the delay-aware agent per method and merge period K (pytest-benchmark).

One jitted scan of ``UPDATES`` updates (sample a batch of windows from a filled replay of random
delayed records, loss, gradient, LaProp, slow critic, write-back), as ``test_train_step``'s
``update`` case, for ``dreamer``, ``extended``, ``latent`` and ``expected`` at several ``K``
and execution models, on the same sizes. ``extra_info`` carries the method, ``K``, the model
and the updates per call. Environment variables:

- ``DELAYJAX_BENCH_PRESET`` (``size12m`` pixels, ``size1m`` proprio (default), ``debug``),
- ``DELAYJAX_BENCH_DELAYS`` ``dmax_o,dmax_a`` (default ``8,4``, the paper's protocol),
- ``DELAYJAX_BENCH_BATCH`` (``BxT``, default the preset's), ``DELAYJAX_BENCH_DTYPE``,
- ``DELAYJAX_BENCH_SPACE`` ``obs_dim,actions`` of the proprio presets (default ``24,6``,
  walker's; cartpole's is ``5,1``).

Run: ``pytest benchmarks/test_delayed_update.py --benchmark-only``.
"""

from __future__ import annotations

import os
import time

import jax
import jax.numpy as jnp
import pytest

from delayjax import replay as rb
from delayjax.dreamer import DelayedDreamer, preset
from delayjax.methods import delayed_dreamer

PRESET = os.environ.get("DELAYJAX_BENCH_PRESET", "size1m")
DMAX_O, DMAX_A = (int(v) for v in os.environ.get("DELAYJAX_BENCH_DELAYS", "8,4").split(","))
_BATCH = os.environ.get("DELAYJAX_BENCH_BATCH")
DTYPE = os.environ.get("DELAYJAX_BENCH_DTYPE")
REMAT = os.environ.get("DELAYJAX_BENCH_REMAT", "0") == "1"  # expected_latent(remat=True)
UPDATES = 4
NUM_ENVS = 4
_SPACE = [int(v) for v in os.environ.get("DELAYJAX_BENCH_SPACE", "24,6").split(",")]  # walker
OBS = (64, 64, 3) if PRESET == "size12m" else (_SPACE[0],)
ACTIONS = _SPACE[1]

CASES = [
    ("dreamer", 1, "exact", "closed_loop"),
    ("extended", 1, "exact", "closed_loop"),
    ("latent", 1, "exact", "closed_loop"),
    ("expected", 1, "exact", "closed_loop"),
    ("expected", 2, "exact", "closed_loop"),
    ("expected", 4, "exact", "closed_loop"),
    ("expected", 2, "paper", "closed_loop"),
    ("expected", 4, "collapsed", "closed_loop"),
    ("expected", 2, "exact", "open_loop"),
    ("expected", 4, "exact", "open_loop"),
    ("expected", 2, "paper", "open_loop"),
]


def _agent(method: str, K: int, model: str, prior: str = "closed_loop") -> DelayedDreamer:
    overrides = {} if DTYPE is None else {"compute_dtype": DTYPE}
    if _BATCH:
        b, t = (int(v) for v in _BATCH.split("x"))
        overrides.update(batch_size=b, batch_length=t)
    return delayed_dreamer(
        preset(PRESET, **overrides),
        OBS,
        ACTIONS,
        method=method,
        dmax_obs=DMAX_O,
        dmax_action=DMAX_A,
        K=K,
        model=model,
        prior=prior,
        remat=REMAT,
    )


def _filled_replay(agent: DelayedDreamer, cfg: rb.ReplayConfig, key: jax.Array):
    spec = agent.example_record()

    def leaf(k, name, s):
        shape = (NUM_ENVS, cfg.capacity, *s.shape)
        if s.dtype == jnp.uint8:
            high = agent.config.classes if name == "stoch" else 256
            return jax.random.randint(k, shape, 0, high).astype(jnp.uint8)
        if s.dtype == jnp.bool_:
            if name == "valid":
                return jnp.ones(shape, bool)
            return jax.random.bernoulli(k, 0.01, shape)
        if jnp.issubdtype(s.dtype, jnp.integer):
            return jax.random.randint(k, shape, 0, DMAX_A + 1).astype(s.dtype)
        return jax.random.normal(k, shape).astype(s.dtype)

    keys = jax.random.split(key, len(spec) + 1)
    data = {n: leaf(k, n, s) for k, (n, s) in zip(keys, spec.items(), strict=False)}
    data.update(
        _age_chain(keys[-1], data["is_first"].shape), is_first=jnp.zeros_like(data["is_first"])
    )
    full = jnp.int32(cfg.capacity)
    return rb.ReplayState(data=data, write=full, filled=full)


def _age_chain(key: jax.Array, shape: tuple[int, int]) -> dict:
    """Executed ages ``[E, C]`` that some execution path explains (the expected belief refuses
    the others): ``e_t = min(d_t, e_{t-1} + 1)`` for uniform ``d_t``, and each step's
    ``prev_age`` the age before it. The replay then has no episode start (``is_first``), whose
    age law restarts; that costs the same."""
    draws = jax.random.randint(key, shape, 0, DMAX_A + 1)

    def step(prev, d):
        age = jnp.minimum(d, prev + 1)
        return age, (age, prev)

    _, (ages, prev) = jax.lax.scan(step, jnp.zeros(shape[0], jnp.int32), draws.T)
    return dict(executed_age=ages.T, prev_age=prev.T)


@pytest.mark.parametrize(("method", "K", "model", "prior"), CASES)
def test_delayed_update(benchmark, method, K, model, prior):
    agent = _agent(method, K, model, prior)
    c = agent.config
    cfg = rb.ReplayConfig(4 * c.batch_length, NUM_ENVS, c.batch_length + 1)

    def init(key):
        k_agent, k_replay = jax.random.split(key)
        return agent.init(k_agent), _filled_replay(agent, cfg, k_replay)

    carry = jax.jit(init)(jax.random.key(0))  # one program: distinct buffers to donate

    def run(carry, key):
        def one(c_, k):
            train, replay = c_
            k_sample, k_train = jax.random.split(k)
            batch, (env_i, start) = rb.sample(replay, k_sample, c.batch_size, cfg)
            train, post, metrics = agent.train(train, batch, k_train)
            replay = rb.update(replay, (env_i, start + 1), agent.write_back(post))
            return (train, replay), metrics["loss"]

        return jax.lax.scan(one, carry, jax.random.split(key, UPDATES))

    step = jax.jit(run, donate_argnums=0)
    start = time.perf_counter()
    carry, _ = jax.block_until_ready(step(carry, jax.random.key(1)))
    compile_s = time.perf_counter() - start
    state = {"carry": carry}

    def go():
        state["carry"], losses = step(state["carry"], jax.random.key(2))
        jax.block_until_ready(losses)

    benchmark.extra_info.update(
        method=method,
        K=K,
        model=model,
        prior=prior,
        preset=PRESET,
        delays=f"{DMAX_O},{DMAX_A}",
        space=f"{'x'.join(map(str, OBS))},{ACTIONS}",
        batch=f"{c.batch_size}x{c.batch_length}",
        dtype=c.compute_dtype,
        updates=UPDATES,
        remat=REMAT,
        compile_s=compile_s,
    )
    benchmark.pedantic(go, rounds=3, warmup_rounds=1)
