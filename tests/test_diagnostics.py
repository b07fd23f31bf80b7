"""Dynamics diagnostics: the prediction errors against filters computed directly, and the
gradient variance of the world model."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from delayjax.delays import constant
from delayjax.dreamer import Dreamer, preset
from delayjax.dreamer.beliefs import age_window, take_age
from delayjax.dreamer.categorical import categorical_kl, unimix
from delayjax.dreamer.diagnostics import diagnostics, prediction_errors
from delayjax.dreamer.rssm import RSSMState
from delayjax.methods import delayed_dreamer
from tests.test_delayed_agent import _batch

CFG = preset("debug", batch_length=6, imag_length=3)
OBS = (7,)


def _reference_kl(agent, params, batch, actions, key, predict_with=None):
    """Mean ``KL(q_k || p_k)`` of the plain filter driven by ``actions`` ``[B, T, A]``; with
    ``predict_with``, ``p_k`` is the prior of the filter's state ``k - 1`` stepped with those
    actions instead."""
    c, rssm = agent.config, agent.rssm
    start = RSSMState(
        batch["deter"][:, 0], jax.nn.one_hot(batch["stoch"][:, 0], c.classes, dtype=jnp.float32)
    )
    tokens = agent.apply_flat("enc", params["enc"], batch["obs"][:, 1:])
    _, post, logits = rssm.observe(
        params["rssm"], start, tokens, actions, batch["is_first"][:, 1:], key
    )
    deter = post.deter
    if predict_with is not None:
        before = jax.tree.map(lambda s, x: jnp.concatenate([s[:, None], x[:, :-1]], 1), start, post)
        deter = rssm.core(params["rssm"], before.deter, before.stoch, predict_with)
    prior = rssm.prior(params["rssm"], deter)
    q, p = unimix(logits, c.unimix), unimix(prior, c.unimix)
    return categorical_kl(jnp.log(q), jnp.log(p)).mean()


def test_one_step_error_of_plain_dreamer_is_its_own_kl():
    agent = Dreamer(CFG, OBS, 2)
    state = agent.init(jax.random.PRNGKey(0))
    batch = _batch(agent, 3, 1 + CFG.batch_length, seed=4, first=False)
    key = jax.random.PRNGKey(1)
    out = prediction_errors(agent, state.params, batch, key, jnp.ones(1), steps=3)
    want = _reference_kl(agent, state.params, batch, batch["action"][:, :-1], key)
    np.testing.assert_allclose(out["pred_kl_1"], want, rtol=1e-5)
    # one step of the executed action from the filter's state is the filter's own h (up to
    # rounding); d steps open loop lose the observations in between
    assert float(out["pred_h_1"]) < 1e-6 < float(out["pred_h_d"])


def test_with_a_constant_action_delay_the_most_likely_path_is_the_executed_one():
    """Constant delay 2: every executed age is 2, the latent method's path is exact, and its
    one-step error is the KL of the filter driven by the executed actions."""
    agent = delayed_dreamer(CFG, OBS, 2, method="latent", dmax_obs=1, dmax_action=2)
    state = agent.init(jax.random.PRNGKey(2))
    batch = _batch(agent, 3, 1 + CFG.batch_length, seed=5, dmax_a=2, first=False)
    batch["executed_age"] = jnp.full_like(batch["executed_age"], 2)
    batch["prev_age"] = jnp.full_like(batch["prev_age"], 2)
    key = jax.random.PRNGKey(3)
    pmf = constant(2)
    out = prediction_errors(agent, state.params, batch, key, pmf, steps=2)
    window = age_window(batch["action_buffer"][:, :-1], batch["action"][:, :-1], 2)
    executed = take_age(window, jnp.full(window.shape[:2], 2))
    np.testing.assert_allclose(executed, batch["action_buffer"][:, :-1, -2])
    want = _reference_kl(agent, state.params, batch, executed, key)
    np.testing.assert_allclose(out["pred_kl_1"], want, rtol=1e-5)
    # The issued-action belief predicts with a_{k-1} instead.
    issued = delayed_dreamer(CFG, OBS, 2, method="dreamer", dmax_obs=1, dmax_action=2)
    other = prediction_errors(issued, state.params, batch, key, pmf, steps=2)
    want = _reference_kl(
        issued, state.params, batch, executed, key, predict_with=batch["action"][:, :-1]
    )
    np.testing.assert_allclose(other["pred_kl_1"], want, rtol=1e-5)
    assert float(other["pred_kl_1"]) != float(out["pred_kl_1"])


def test_diagnostics_are_finite_and_the_gradient_variance_positive():
    agent = delayed_dreamer(CFG, OBS, 2, method="expected", dmax_obs=2, dmax_action=2, K=2)
    state = agent.init(jax.random.PRNGKey(4))
    batch = _batch(agent, 4, 1 + CFG.batch_length, seed=6, dmax_a=2)
    out = jax.jit(lambda s, b, k: diagnostics(agent, s, b, k, 2, 2))(
        state, batch, jax.random.PRNGKey(5)
    )
    for name, value in out.items():
        assert np.isfinite(value), name
    assert float(out["grad_var"]) > 0 and float(out["pred_kl_d"]) > 0
