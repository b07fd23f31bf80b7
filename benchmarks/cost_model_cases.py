"""The cases of ``benchmarks/cost_model.py``: the H100 benchmarks' functions, abstract inputs.

- ``update-*``: one DreamerV3 update as ``test_train_step.py``'s ``update`` case (sample a
  16x65 window from a filled replay of 16 envs, loss, gradient, LaProp, slow critic, write-back),
  one update rather than its scan of 16; ``-x4`` is a scan of 4, to check the loop re-count.
- ``delayed-*``: one update of the delay-aware agent as ``test_delayed_update.py`` (size12m
  pixels, delays 8, 4, closed-loop prior, a replay of 4 envs); ``delayed-cpu-*`` at the sizes
  of its CPU table's command (size1m proprio, 8x32, bfloat16), beside the CPU-measured ratios.
- ``env-*``: one batched step of the MJX pixel env as ``test_env_throughput.py`` (its rollout
  scans 50 of these), float32.
- ``tree-*``: ``expected_latent`` with ``test_expected_latent.py``'s GRU transition, T = 16,
  batch 1024, float32 (the weights are arguments here, constants there).

Measured times (per update, per batched env step) are the H100 tables of 2026-12-15:
``results/dreamer.md``, ``results/delayed_update.md``, ``results/env_throughput.md``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from cost_model import PEAK_BF16, PEAK_F32, Case

BATCH, LENGTH = 16, 64
ACTIONS = 6  # walker
DELAYS = (8, 4)
PIXELS, PROPRIO = (64, 64, 3), (24,)


def _sds(shape: tuple[int, ...], dtype: Any) -> jax.ShapeDtypeStruct:
    return jax.ShapeDtypeStruct(shape, jnp.dtype(dtype))


def _replay(example: dict, num_envs: int, capacity: int) -> Any:
    """An abstract, full ``ReplayState`` of ``example``'s records."""
    from delayjax import replay as rb

    data = {n: _sds((num_envs, capacity, *s.shape), s.dtype) for n, s in example.items()}
    return rb.ReplayState(data=data, write=_sds((), jnp.int32), filled=_sds((), jnp.int32))


def _update(agent: Any, num_envs: int, updates: int) -> tuple[Callable, tuple[Any, ...]]:
    """``updates`` replay-sampled training steps of ``agent`` (one: no scan), abstract inputs."""
    from delayjax import replay as rb

    c = agent.config
    cfg = rb.ReplayConfig(4 * c.batch_length, num_envs, c.batch_length + 1)

    def one(train, replay, key):
        k_sample, k_train = jax.random.split(key)
        batch, (env_i, start) = rb.sample(replay, k_sample, c.batch_size, cfg)
        train, post, metrics = agent.train(train, batch, k_train)
        replay = rb.update(replay, (env_i, start + 1), agent.write_back(post))
        return train, replay, metrics["loss"]

    def run(train, replay, key):
        if updates == 1:
            return one(train, replay, key)

        def body(carry, k):
            t, r, loss = one(*carry, k)
            return (t, r), loss

        return jax.lax.scan(body, (train, replay), jax.random.split(key, updates))

    key = jax.eval_shape(lambda: jax.random.key(0))
    train = jax.eval_shape(agent.init, key)
    return run, (train, _replay(agent.example_record(), num_envs, cfg.capacity), key)


def dreamer_update(name: str, obs: tuple[int, ...], updates: int = 1):
    """``test_train_step.py``'s update, walker shapes, 16x64, bfloat16, 16 envs."""
    from delayjax.dreamer import Dreamer, preset

    config = preset(name, compute_dtype="bfloat16", batch_size=BATCH, batch_length=LENGTH)
    return _update(Dreamer(config, obs, ACTIONS), 16, updates)


def delayed_update(method: str, K: int, model: str, cpu: bool = False, remat: bool = False):
    """``test_delayed_update.py``'s update: size12m pixels at the preset's 16x64 bfloat16, or
    (``cpu``) its CPU table's size1m proprio at 8x32 (the preset's bfloat16, as its command
    runs); ``remat``: the tree recomputed in the backward pass."""
    from delayjax.dreamer import preset
    from delayjax.methods import delayed_dreamer

    config = preset("size1m", batch_size=8, batch_length=32) if cpu else preset("size12m")
    agent = delayed_dreamer(
        config, PROPRIO if cpu else PIXELS, ACTIONS, method=method, dmax_obs=DELAYS[0],
        dmax_action=DELAYS[1], K=K, model=model, prior="closed_loop", remat=remat,
    )  # fmt: skip
    return _update(agent, 4, 1)


def env_step(task: str, num_envs: int):
    """One step of ``envs.make(task, obs='pixels', num_envs=num_envs, action_repeat=1)``."""
    from delayjax import envs

    env = envs.make(task, obs="pixels", num_envs=num_envs, action_repeat=1)
    state = jax.eval_shape(env.reset, jax.eval_shape(lambda: jax.random.key(0)))
    return env.step, (state, _sds((num_envs, env.action_size), jnp.float32))


TREE_BATCH, HORIZON, DETER, CLASSES = 1024, 16, 512, 32


def _gru(w: dict, state: dict, action: jax.Array) -> dict:
    """``test_expected_latent.py``'s GRU transition with a categorical prior head."""
    x = jax.nn.silu(jnp.concatenate([state["stoch"], action]) @ w["in"])
    reset, cand, update = jnp.split(jnp.concatenate([x, state["deter"]]) @ w["gru"], 3)
    cand = jnp.tanh(jax.nn.sigmoid(reset) * cand)
    update = jax.nn.sigmoid(update - 1.0)
    deter = update * cand + (1 - update) * state["deter"]
    return {"deter": deter, "stoch": _prior(w, deter)}


def _prior(w: dict, deter: jax.Array) -> jax.Array:
    logits = (jax.nn.silu(deter @ w["hid"]) @ w["out"]).reshape(CLASSES, CLASSES)
    return jax.nn.softmax(logits, -1).reshape(-1)


def expected_tree(model: str, dmax: int, K: int):
    """``expected_latent`` of ``test_expected_latent.py`` (batch 1024, 24 GiB budget)."""
    import delayjax as dj
    from delayjax import delays

    pmf = np.asarray(delays.uniform(dmax))

    def merge(w, states, weights):
        deter = jnp.tensordot(weights, states["deter"], axes=1)
        return {"deter": deter, "stoch": _prior(w, deter)}

    def call(w, state, issued):
        per_step, last, _ = dj.expected_latent(
            functools.partial(_gru, w), state, issued, pmf, horizon=HORIZON, K=K, model=model,
            merge=functools.partial(merge, w), memory_limit=24 * 2**30, for_gradients=False,
        )  # fmt: skip
        return per_step["deter"].sum() + last["stoch"].sum()

    stoch = CLASSES * CLASSES
    w = {
        "in": _sds((stoch + ACTIONS, DETER), jnp.float32),
        "gru": _sds((2 * DETER, 3 * DETER), jnp.float32),
        "hid": _sds((DETER, DETER), jnp.float32),
        "out": _sds((DETER, stoch), jnp.float32),
    }
    state = {
        "deter": _sds((TREE_BATCH, DETER), jnp.float32),
        "stoch": _sds((TREE_BATCH, stoch), jnp.float32),
    }
    return call, (w, state, _sds((TREE_BATCH, dmax + HORIZON, ACTIONS), jnp.float32))


def _case(name: str, build: Callable, peak: float = PEAK_BF16, **kw: Any) -> Case:
    return Case(name, build, peak, **kw)


FINGER_4096 = 4096 / 244_400  # env_throughput.md: 244,400 env steps / s at 4096 envs
CASES = [
    _case("update-size12m-pixels", lambda: dreamer_update("size12m", PIXELS), measured_s=1 / 28.0),
    _case("update-size1m-proprio", lambda: dreamer_update("size1m", PROPRIO), measured_s=1 / 59.5),
    _case(
        "update-size1m-proprio-x4",
        lambda: dreamer_update("size1m", PROPRIO, 4),
        measured_s=4 / 59.5,
        note="a scan of 4 updates",
    ),
    _case("delayed-dreamer", lambda: delayed_update("dreamer", 1, "exact"), measured_s=36.0e-3),
    _case("delayed-expected-K2-exact", lambda: delayed_update("expected", 2, "exact")),
    _case("delayed-expected-K4-exact", lambda: delayed_update("expected", 4, "exact")),
    _case("delayed-expected-K4-collapsed", lambda: delayed_update("expected", 4, "collapsed")),
    *(
        _case(
            f"delayed-expected-K{K}-{m}-remat",
            functools.partial(delayed_update, "expected", K, m, remat=True),
        )
        for K, m in ((2, "exact"), (4, "exact"), (4, "collapsed"))
    ),
    *(
        _case(f"delayed-cpu-{m}", functools.partial(delayed_update, *args, cpu=True))
        for m, args in (
            ("dreamer", ("dreamer", 1, "exact")),
            ("expected-K2-exact", ("expected", 2, "exact")),
            ("expected-K4-exact", ("expected", 4, "exact")),
            ("expected-K4-collapsed", ("expected", 4, "collapsed")),
        )
    ),
    *(
        _case(
            f"env-{task}-pixels-{n}",
            functools.partial(env_step, task, n),
            PEAK_F32,
            measured_s=FINGER_4096 if (task, n) == ("finger_spin", 4096) else None,
        )
        for task in ("finger_spin", "walker_walk")
        for n in (1, 64, 1024, 4096)
    ),
    *(
        _case(f"tree-{m}-d4-K{K}", functools.partial(expected_tree, m, 4, K), PEAK_F32)
        for m, K in (("exact", 1), ("exact", 2), ("exact", 4), ("collapsed", 1))
    ),
]
