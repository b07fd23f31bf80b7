"""Dynamics diagnostics of a trained agent on one replayed batch (paper Fig. 5 and 6).

* ``prediction_errors``: how well the world model, with the method's execution belief, predicts
  the latent of the undelayed ground truth. The reference is the posterior filtered with the
  *executed* actions (the executor's reports in the replay); predictions start from it and run
  1 and ``d`` steps open loop with the issued actions under the method's inference belief
  (``agent.predict``: the issued actions for dreamer/extended and plain DreamerV3, the most
  likely path for latent, the expected latent for expected), with ``z`` carried as its law.
  Errors: the KL from the reference posterior to the predicted ``z`` law (nats, summed over
  latents) and the relative squared error of ``h``, averaged over valid steps whose horizon
  crosses no episode start.
* ``world_model_grad_variance``: the trace of the covariance of the world-model gradient across
  ``M`` micro-batches of the batch (:func:`delayjax.dreamer.gradvar.microbatch_grad_variance`).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from delayjax.dreamer.beliefs import age_window, take_age
from delayjax.dreamer.categorical import categorical_kl, unimix
from delayjax.dreamer.gradvar import microbatch_grad_variance
from delayjax.dreamer.rssm import RSSMState
from delayjax.dreamer.state import TrainState

#: A DreamerV3 agent (``Dreamer`` or ``DelayedDreamer``; the agents import this module).
Dreamer = Any

WORLD_MODEL = ("enc", "rssm", "dec", "rew", "con")


def _with_delay_fields(agent: Dreamer, batch: dict) -> dict:
    """Plain DreamerV3 batches get the fields of a delay-free stream."""
    if "executed_age" in batch:
        return batch
    shape = batch["reward"].shape
    return dict(
        batch,
        valid=jnp.ones(shape, bool),
        executed_age=jnp.zeros(shape, jnp.int32),
        prev_age=jnp.zeros(shape, jnp.int32),
        action_buffer=jnp.zeros((*shape, 0, agent.action_size)),
    )


def prediction_errors(
    agent: Dreamer, params: dict, batch: dict, key: jax.Array, pmf: jax.Array, steps: int
) -> dict:
    """One- and ``steps``-step prediction errors (module docstring) on windows ``[B, 1 + T]``.

    ``steps`` must be at most ``T``. Returns float32 scalars ``pred_kl_1``, ``pred_kl_d``,
    ``pred_h_1``, ``pred_h_d``.
    """
    batch = _with_delay_fields(agent, batch)
    c, rssm, p = agent.config, agent.rssm, params["rssm"]
    dmax_a = getattr(agent, "dmax_action", 0)  # the undelayed Dreamer has none
    B, T = batch["reward"].shape[0], batch["reward"].shape[1] - 1
    if not 1 <= steps <= T:
        raise ValueError(f"prediction horizon must be in 1..{T} (the window), got {steps}")
    start = RSSMState(
        batch["deter"][:, 0].astype(c.compute_dtype),
        jax.nn.one_hot(batch["stoch"][:, 0], c.classes, dtype=c.compute_dtype),
    )
    rest = jax.tree.map(lambda x: x[:, 1:], batch)
    tokens = agent.apply_flat("enc", params["enc"], rest["obs"])
    windows = age_window(batch["action_buffer"][:, :-1], batch["action"][:, :-1], dmax_a)
    executed = take_age(windows, batch["executed_age"][:, :-1])
    _, post, logits = rssm.observe(p, start, tokens, executed, rest["is_first"], key)
    states = jax.tree.map(lambda s, x: jnp.concatenate([s[:, None], x], 1), start, post)
    ref = unimix(logits, c.unimix)  # [B, T, ...] reference z law of window steps 1..T

    def predict(d: int):
        n = T - d + 1  # starts j = 0..T-d
        j = np.arange(n)
        s0 = jax.tree.map(lambda x: x[:, j].reshape(B * n, *x.shape[2:]), states)
        s0 = RSSMState(s0.deter, s0.stoch.astype(jnp.float32))
        before = batch["action_buffer"][:, j]
        before = before[:, :, before.shape[2] - dmax_a :]
        later = batch["action"][:, j[:, None] + np.arange(d)]
        issued = jnp.concatenate([before, later], 2).reshape(B * n, dmax_a + d, -1)
        report = batch["prev_age"][:, j].reshape(B * n)
        k = jax.random.fold_in(key, d)  # unused: z is carried as its law
        ahead = agent.predict(p, s0, issued, report, k, pmf, d, laws=True)
        last = jax.tree.map(lambda x: x[:, -1], ahead)
        target = j + d - 1  # index into the [B, T] reference
        q = ref[:, target].reshape(B * n, *ref.shape[2:])
        h = post.deter[:, target].reshape(B * n, -1).astype(jnp.float32)
        kl = categorical_kl(jnp.log(q), jnp.log(last.stoch.astype(jnp.float32)))
        herr = jnp.sum((last.deter.astype(jnp.float32) - h) ** 2, -1) / jnp.maximum(
            jnp.sum(h**2, -1), 1e-8
        )
        first = rest["is_first"]
        crosses = jnp.stack([first[:, j + i] for i in range(d)], -1).any(-1)
        valid = batch["valid"][:, j] & rest["valid"][:, j + d - 1] & ~crosses
        w = valid.reshape(B * n).astype(jnp.float32)
        denom = jnp.maximum(w.sum(), 1.0)
        return (kl * w).sum() / denom, (herr * w).sum() / denom

    kl1, h1 = predict(1)
    kld, hd = predict(steps)
    return dict(pred_kl_1=kl1, pred_kl_d=kld, pred_h_1=h1, pred_h_d=hd)


def world_model_grad_variance(
    agent: Dreamer, state: TrainState, batch: dict, key: jax.Array, num_micro: int
) -> dict:
    """Gradient variance of the world model's parameters across ``num_micro`` micro-batches."""
    delay = agent.delay_input(state)

    def loss(params: dict, b: dict, k: jax.Array) -> jax.Array:
        return agent.loss(params, state.slow_critic, state.retnorm, b, k, delay)[0]

    out = microbatch_grad_variance(
        loss, state.params, batch, key, num_micro, select=lambda g: {m: g[m] for m in WORLD_MODEL}
    )
    return {k: v for k, v in out.items() if k != "aux"}


def diagnostics(
    agent: Dreamer, state: TrainState, batch: dict, key: jax.Array, steps: int, num_micro: int
) -> dict[str, Any]:
    """Both diagnostics on one batch (jittable; ``steps`` and ``num_micro`` static)."""
    k_pred, k_var = jax.random.split(key)
    pmf = agent.delay_input(state)
    if pmf is None:
        pmf = jnp.ones(1)
    out = prediction_errors(agent, state.params, batch, k_pred, pmf, steps)
    out.update(world_model_grad_variance(agent, state, batch, k_var, num_micro))
    return out


__all__ = ["WORLD_MODEL", "diagnostics", "prediction_errors", "world_model_grad_variance"]
