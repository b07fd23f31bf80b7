"""The world model alone: its loss, one update and its gradient variance (no actor, no critic).

``experiments.fidelity`` trains every world-model variant this way on the same fixed data: the
loss is DreamerV3's world-model part of :meth:`Dreamer.loss` (reconstruction, reward, continue
and the two KL terms with free bits, scaled as in the recipe), the optimiser the agent's own
LaProp over the world-model modules only.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from delayjax.dreamer.agent import Dreamer
from delayjax.dreamer.gradvar import microbatch_grad_variance

#: The world model's modules (the keys of ``Dreamer.init_params`` it owns).
WORLD_MODEL = ("enc", "rssm", "dec", "rew", "con")


@struct.dataclass
class WorldModelState:
    """``params``: the world-model modules' parameters; ``opt_state``; ``updates`` (int32)."""

    params: dict
    opt_state: Any
    updates: jax.Array


def world_model_init(agent: Dreamer, key: jax.Array) -> WorldModelState:
    """Initial world-model parameters (those of ``agent.init_params(key)``) and optimiser."""
    full = agent.init_params(key)
    params = {m: full[m] for m in WORLD_MODEL}
    return WorldModelState(params, agent.optimizer.init(params), jnp.zeros((), jnp.int32))


def world_model_loss(
    agent: Dreamer, params: dict, batch: dict, key: jax.Array, delay: Any = None
) -> tuple[jax.Array, dict]:
    """The scaled world-model loss on windows ``[B, 1 + T]`` and its terms (means over real
    steps, float32 scalars): ``rec``, ``rew``, ``con``, ``dyn`` and ``rep`` (free bits applied,
    before scaling), ``dyn_raw`` (``KL(sg(post) || prior)`` without free bits, nats), ``loss``."""
    c = agent.config
    wm = agent.world_model_terms(params, batch, key, delay)
    mask = wm.mask
    mean = lambda x: (x * mask).sum() / jnp.maximum(mask.sum(), 1.0)  # noqa: E731
    terms = dict(
        rec=mean(wm.rec),
        rew=mean(wm.rew),
        con=mean(wm.con),
        dyn=mean(wm.kl.dyn),
        rep=mean(wm.kl.rep),
        dyn_raw=mean(jax.lax.stop_gradient(wm.kl.kl)),
    )
    total = (
        c.rec_scale * terms["rec"]
        + c.rew_scale * terms["rew"]
        + c.con_scale * terms["con"]
        + c.dyn_scale * terms["dyn"]
        + c.rep_scale * terms["rep"]
    )
    return total, dict(terms, loss=total)


def world_model_update(
    agent: Dreamer, state: WorldModelState, batch: dict, key: jax.Array, delay: Any = None
) -> tuple[WorldModelState, dict]:
    """One gradient step of the world model on ``batch`` (windows ``[B, 1 + T]``).

    Returns ``(state, metrics)``: the loss terms of :func:`world_model_loss` and ``grad_norm``.
    """
    grad_fn = jax.value_and_grad(
        lambda p: world_model_loss(agent, p, batch, key, delay), has_aux=True
    )
    (_, metrics), grads = grad_fn(state.params)
    updates, opt_state = agent.optimizer.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    new = WorldModelState(params, opt_state, state.updates + 1)
    return new, dict(metrics, grad_norm=optax.tree.norm(grads))


def world_model_loss_grad_variance(
    agent: Dreamer, params: dict, batch: dict, key: jax.Array, num_micro: int, delay: Any = None
) -> dict:
    """The paper's Fig. 6 statistic for the world-model loss alone: the spread of its gradient
    across ``num_micro`` micro-batches of ``batch`` (see
    :func:`delayjax.dreamer.gradvar.microbatch_grad_variance`), and beside it every term of
    :func:`world_model_loss` as its mean over the micro-batches (from the same passes, so no
    second graph is compiled; a micro-batch mean equals the batch mean up to how live steps
    spread across micro-batches)."""

    def loss(p: dict, b: dict, k: jax.Array) -> tuple[jax.Array, dict]:
        return world_model_loss(agent, p, b, k, delay)

    out = microbatch_grad_variance(loss, params, batch, key, num_micro, has_aux=True)
    terms = jax.tree.map(lambda v: jnp.mean(v, axis=0), out.pop("aux"))
    return dict(terms, **out)


__all__ = [
    "WORLD_MODEL",
    "WorldModelState",
    "world_model_init",
    "world_model_loss",
    "world_model_loss_grad_variance",
    "world_model_update",
]
