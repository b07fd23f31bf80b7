"""Cost of ``expected_latent`` with an RSSM-sized transition, over K, dmax_a and the model.

Run: ``pytest benchmarks/test_expected_latent.py --benchmark-only`` (on the accelerator; set
``DELAYJAX_BENCH_BATCH`` to shrink the batch on a CPU). One call imagines ``T = 16`` steps for a
batch of 1024 start states: ``deter`` (512, a GRU state) and ``stoch`` (32 x 32 categorical
probabilities re-derived from ``deter``), with 6-dimensional actions. The merge averages ``deter``
and re-derives ``stoch`` from it (Eq. 2-3). Each case records the node count (transitions per
batch element) and the paper's predicted ``T/K · (dmax_a + 1)^K``; cases whose branch states
exceed the memory budget are skipped with the reason.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import delayjax as dj
from delayjax import delays
from delayjax.expected import expected_latent_plan

BATCH = int(os.environ.get("DELAYJAX_BENCH_BATCH", "1024"))
HORIZON = 16
DETER, CLASSES, ACTIONS = 512, 32, 6
MEMORY_LIMIT = int(os.environ.get("DELAYJAX_BENCH_MEMORY", str(24 * 2**30)))
BYTES_PER_STATE = 4 * (DETER + CLASSES * CLASSES)

KS = (1, 2, 4, 6)
DMAXES = (2, 4, 8)
MODELS = ("paper", "exact", "collapsed")


def gru_rssm(key: jax.Array):
    """A GRU transition with a categorical prior head; returns ``(step, merge, state, issued)``."""
    k = jax.random.split(key, 6)
    dense = lambda kk, i, o: jax.random.normal(kk, (i, o)) / np.sqrt(i)  # noqa: E731
    w_in = dense(k[0], CLASSES * CLASSES + ACTIONS, DETER)
    w_gru = dense(k[1], 2 * DETER, 3 * DETER)
    w_hid = dense(k[2], DETER, DETER)
    w_out = dense(k[3], DETER, CLASSES * CLASSES)

    def prior(deter):
        logits = (jax.nn.silu(deter @ w_hid) @ w_out).reshape(CLASSES, CLASSES)
        return jax.nn.softmax(logits, -1).reshape(-1)

    def step(state, action):
        x = jax.nn.silu(jnp.concatenate([state["stoch"], action]) @ w_in)
        reset, cand, update = jnp.split(jnp.concatenate([x, state["deter"]]) @ w_gru, 3)
        cand = jnp.tanh(jax.nn.sigmoid(reset) * cand)
        update = jax.nn.sigmoid(update - 1.0)
        deter = update * cand + (1 - update) * state["deter"]
        return {"deter": deter, "stoch": prior(deter)}

    def merge(states, weights):
        deter = jnp.tensordot(weights, states["deter"], axes=1)
        return {"deter": deter, "stoch": prior(deter)}

    state = {
        "deter": jax.random.normal(k[4], (BATCH, DETER)) * 0.1,
        "stoch": jnp.full((BATCH, CLASSES * CLASSES), 1.0 / CLASSES),
    }
    return step, merge, state, k[5]


def cases():
    for model in MODELS:
        for dmax in DMAXES:
            for K in KS if model != "collapsed" else (1,):
                yield model, dmax, K


@pytest.mark.parametrize("model, dmax, K", list(cases()))
def test_expected_latent_cost(benchmark, model, dmax, K):
    plan = expected_latent_plan(dmax, horizon=HORIZON, K=K, model=model)
    need = plan.peak_states * BYTES_PER_STATE * BATCH
    benchmark.group = f"dmax_a={dmax}"
    benchmark.extra_info.update(
        model=model,
        dmax=dmax,
        K=K,
        nodes=plan.total_nodes,
        widest=plan.widest,
        predicted=HORIZON / K * (dmax + 1) ** K,
        state_gib=need / 2**30,
        batch=BATCH,
    )
    if need > MEMORY_LIMIT:
        pytest.skip(
            f"{model} dmax_a={dmax} K={K}: {plan.widest} branches at the widest step need "
            f"{need / 2**30:.1f} GiB of branch states (budget {MEMORY_LIMIT / 2**30:.1f} GiB)"
        )
    step, merge, state, key = gru_rssm(jax.random.key(0))
    issued = jax.random.normal(key, (BATCH, dmax + HORIZON, ACTIONS))
    pmf = delays.uniform(dmax)

    @jax.jit
    def call(state, issued):
        per_step, last, _ = dj.expected_latent(
            step,
            state,
            issued,
            pmf,
            horizon=HORIZON,
            K=K,
            model=model,
            merge=merge,
            memory_limit=MEMORY_LIMIT,
            for_gradients=False,
        )
        return per_step["deter"].sum() + last["stoch"].sum()

    call(state, issued).block_until_ready()
    benchmark.pedantic(
        lambda: call(state, issued).block_until_ready(), rounds=5, iterations=1, warmup_rounds=1
    )
