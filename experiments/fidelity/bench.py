"""Train one world-model variant on the fixed data and measure what it knows about the present.

All seeds of a variant are trained at once (``jax.vmap`` over the seed axis ``S``); seed ``s``
gets the same initial parameters and the same batches in every variant, so that variants differ
only in their execution belief. Metrics, on the held-out episodes, per seed:

Two readings of every belief that imagines: ``mean`` carries ``z`` as its law along the
imagined steps (the expected latent's merged law, a path's prior probabilities) and ``sample``
draws it, as the actor sees it; both start from the held posterior's sample.

* ``present``: normalised squared error of the decoded belief about the current step ``t``
  (the posterior at the held observation carried to ``t`` by the variant's inference belief,
  :meth:`DelayedDreamer.perceive`) against the true ``o_t``, ``Σ_i ((ô_i - o_i) / s_i)² / D``
  with ``s_i`` the held-out std of dimension ``i``; overall and by observation age ``ω``; and
  the absolute error of the predicted reward ``r_{t-1}``.
* ``open_loop``: the same error ``d = 1..H`` steps after a held observation, from the variant's
  posterior there, the issued actions known in hindsight (replay windows of the held-out
  stream; windows crossing an episode start are left out).
* ``dyn`` / ``dyn_raw``: the dynamics loss with and without free bits (nats), the other loss
  terms (means over the micro-batches), and ``grad_var``: the world-model gradient variance
  across micro-batches (Fig. 6), both from one compiled pass.
* ``update_s``: seconds per update (all seeds), compilation excluded.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from delayjax.dreamer import world_model as wmod
from delayjax.dreamer.delayed import DelayedDreamer
from delayjax.dreamer.heads import is_image
from delayjax.dreamer.rssm import RSSMState
from delayjax.dreamer.transforms import symexp, twohot_decode
from experiments.fidelity import data as fdata
from experiments.fidelity.variants import Variant, reading


@dataclass(frozen=True)
class Budget:
    """Training and evaluation sizes: ``updates`` of ``batch`` windows of ``length`` steps in
    chunks of ``chunk`` (one jitted scan each); ``seeds``; held-out evaluation on
    ``eval_batches`` batches of windows and ``micro`` micro-batches for the gradient variance."""

    updates: int = 600
    batch: int = 16
    length: int = 32
    chunk: int = 100
    seeds: int = 3
    eval_batches: int = 4
    micro: int = 4

    def __post_init__(self) -> None:
        for name in ("updates", "batch", "length", "chunk", "seeds", "eval_batches"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"Budget.{name} must be a positive int, got {v!r}")
        if self.micro < 2 or self.batch % self.micro:
            raise ValueError(f"Budget.micro must be >= 2 and divide batch={self.batch}")


def obs_scale(episodes: fdata.Episodes) -> np.ndarray:
    """Per-dimension std ``s_i`` of the true observations of live steps (1 where constant)."""
    obs = np.asarray(episodes.true_obs, np.float64)[np.asarray(episodes.live)]
    obs = obs.reshape(obs.shape[0], -1)
    std = obs.std(0)
    return np.where(std > 1e-6, std, 1.0).astype(np.float32)


def _decode(agent: DelayedDreamer, params: dict, state: RSSMState) -> tuple[jax.Array, jax.Array]:
    """Observation ``[..., D]`` and reward ``[...]`` predicted from states ``[...]``."""
    lead = state.deter.shape[:-1]
    flat = jax.tree.map(lambda x: x.reshape(-1, *x.shape[len(lead) :]), state)
    flat = RSSMState(flat.deter.astype(jnp.float32), flat.stoch.astype(jnp.float32))
    obs = agent.modules["dec"].apply(params["dec"], flat.deter, flat.stoch)
    obs = obs if is_image(agent.obs_shape) else symexp(obs)
    logits = agent.modules["rew"].apply(params["rew"], agent.features(flat))
    rew = twohot_decode(jax.nn.softmax(logits), agent.bins)
    return obs.reshape(*lead, -1), rew.reshape(lead)


def as_target(agent: DelayedDreamer, obs: jax.Array) -> jax.Array:
    """True observations in the decoder's units: float vectors, pixels in [0, 1]."""
    if is_image(agent.obs_shape):
        return obs.astype(jnp.float32) / 255.0
    return obs.astype(jnp.float32)


def present_errors(agent, params, episodes, ages, pmf, key, scale, executed, laws) -> dict:
    """Present-state errors ``[E, L]`` (module docstring) of one parameter set; ``ages``
    ``[E, L, dmax_o + 1]`` from :func:`data.recent_ages`; ``laws``: the ``mean`` reading."""
    E, L = episodes.shape
    xs = (episodes.view, episodes.first, episodes.action, ages, jax.random.split(key, L))
    xs = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1) if x.ndim >= 2 else x, xs[:-1]) + xs[-1:]

    def body(carry, x):
        view, first, action, recent, k = x
        state, carry = agent.perceive(
            params, carry, view, first, k, pmf, recent if executed else None, laws
        )
        obs, rew = _decode(agent, params, state)
        return agent.issue(carry, action), (obs, rew)

    _, (obs, rew) = jax.lax.scan(body, agent.act_initial(E), xs)
    obs, rew = jnp.swapaxes(obs, 0, 1), jnp.swapaxes(rew, 0, 1)
    err = jnp.mean(jnp.square((obs - as_target(agent, episodes.true_obs)) / scale), -1)
    return dict(obs=err, reward=jnp.abs(rew - episodes.true_reward))


def open_loop_errors(agent, params, batch, key, pmf, scale, horizon, executed, laws):
    """Normalised errors ``[horizon]`` ``d = 1..horizon`` steps after each record of windows
    ``[B, 1 + T]`` (module docstring) and the count of predictions averaged per ``d``."""
    B, T = batch["valid"].shape[0], batch["valid"].shape[1] - 1
    d, N = agent.dmax_action, agent.buffer_size
    k_obs, k_pred = jax.random.split(key)
    post = agent.world_model_terms(params, batch, k_obs, pmf).post  # records 1..T
    r = np.arange(1, T - horizon + 1)  # start records
    n = r.size
    i = np.arange(horizon)
    start = jax.tree.map(lambda x: x[:, r - 1].reshape(B * n, *x.shape[2:]), post)
    before = batch["action_buffer"][:, r][:, :, N - d :]
    later = batch["action"][:, r[:, None] + i]
    issued = jnp.concatenate([before, later], 2).reshape(B * n, d + horizon, -1)
    report = batch["prev_age"][:, r].reshape(B * n)
    ages = batch["executed_age"][:, r[:, None] + i].reshape(B * n, horizon) if executed else None
    states = agent.predict(params["rssm"], start, issued, report, k_pred, pmf, horizon, ages, laws)
    obs, _ = _decode(agent, params, states)  # [B * n, horizon, D]
    target = as_target(agent, batch["obs"][:, r[:, None] + 1 + i]).reshape(B * n, horizon, -1)
    err = jnp.mean(jnp.square((obs - target) / scale), -1)
    future = r[:, None] + 1 + i  # [n, horizon]
    new_episode = jnp.cumsum(batch["is_first"][:, future], -1) > 0
    ok = batch["valid"][:, r][:, :, None] & batch["valid"][:, future] & ~new_episode
    w = ok.reshape(B * n, horizon).astype(jnp.float32)
    return (err * w).sum(0) / jnp.maximum(w.sum(0), 1.0), w.sum(0)


def by_age(err: np.ndarray, age: np.ndarray, live: np.ndarray, dmax_obs: int) -> np.ndarray:
    """Mean of ``err`` over live steps by observation age ``0..dmax_o`` (NaN where none)."""
    out = np.full(dmax_obs + 1, np.nan)
    for w in range(dmax_obs + 1):
        sel = live & (age == w)
        if sel.any():
            out[w] = err[sel].mean()
    return out


def trainer(agent: DelayedDreamer, train: fdata.Episodes, budget: Budget, key: jax.Array):
    """``(states, chunk)``: the seed-stacked world-model states ``[S, ...]`` initialised from
    ``key`` and the jitted ``chunk(states, k) -> (states, metrics)`` of ``budget.chunk`` updates
    (``lax.scan``); seed ``s`` draws the same windows in every variant."""
    c, S, pmf = agent.config, budget.seeds, agent.delay_input(None)
    lo = agent.dmax_obs
    states = jax.vmap(partial(wmod.world_model_init, agent))(jax.random.split(key, S))

    def batch_of(k: jax.Array, stream: dict) -> dict:
        b = fdata.windows(stream, k, budget.batch, budget.length, lo)
        return fdata.with_latent(b, c.deter, c.stoch, c.compute_dtype)

    def one_update(states, k):
        ks = jax.random.split(k, S)  # the same windows for seed s in every variant
        batches = jax.vmap(lambda kk: batch_of(jax.random.fold_in(kk, 0), train.stream))(ks)
        upd = partial(wmod.world_model_update, agent, delay=pmf)
        return jax.vmap(lambda s, b, kk: upd(s, b, jax.random.fold_in(kk, 1)))(states, batches, ks)

    @jax.jit
    def chunk(states, k):
        states, metrics = jax.lax.scan(one_update, states, jax.random.split(k, budget.chunk))
        return states, jax.tree.map(lambda x: x[-1], metrics)

    return states, chunk


def run_variant(
    variant: Variant,
    agent: DelayedDreamer,
    train: fdata.Episodes,
    test: fdata.Episodes,
    budget: Budget,
    key: jax.Array,
    progress=None,
    readings: tuple[str, ...] | None = None,
) -> dict:
    """Trains ``variant`` (all seeds) and returns its metrics as plain lists, per seed
    (``readings``: the inference readings to evaluate, default ``variant.readings``)."""
    k_init, k_data, k_eval = jax.random.split(key, 3)
    states, chunk = trainer(agent, train, budget, k_init)
    n_chunks = -(-budget.updates // budget.chunk)
    times, curve = [], []
    for i in range(n_chunks):
        t0 = time.perf_counter()
        states, metrics = chunk(states, jax.random.fold_in(k_data, i))
        jax.block_until_ready(states)
        times.append(time.perf_counter() - t0)
        curve.append(float(np.mean(metrics["loss"])))
        if progress:
            progress(f"{variant.name}: update {(i + 1) * budget.chunk} loss {curve[-1]:.3f}")
    if not np.all(np.isfinite(curve)):
        raise FloatingPointError(f"{variant.name}: the world-model loss is not finite: {curve}")
    steady = times[1:] or times
    out = dict(
        variant=variant.name,
        updates=n_chunks * budget.chunk,
        update_s=float(np.mean(steady)) / budget.chunk,
        compile_s=max(times[0] - float(np.mean(steady)), 0.0) if len(times) > 1 else None,
        loss_curve=curve,
    )
    out.update(evaluate(variant, agent, states.params, test, budget, k_eval, readings))
    return out


def evaluate(variant, agent, params, test: fdata.Episodes, budget: Budget, key, readings=None):
    """The held-out metrics (module docstring) of seed-stacked ``params`` ``[S, ...]``."""
    pmf, H = agent.delay_input(None), max(agent.dmax_obs, 1)
    scale = jnp.asarray(obs_scale(test))
    ages = fdata.recent_ages(test.true_age, agent.dmax_obs + 1)
    k_present, k_win, k_loss = jax.random.split(key, 3)
    c = agent.config
    size = (budget.batch, budget.length, agent.dmax_obs)
    wins = [
        fdata.with_latent(
            fdata.windows(test.stream, jax.random.fold_in(k_win, j), *size),
            c.deter,
            c.stoch,
            c.compute_dtype,
        )
        for j in range(budget.eval_batches)
    ]
    live, age = np.asarray(test.live), np.asarray(test.view.age)
    out: dict = {}
    for how in readings or variant.readings:
        reader = reading(agent, how)
        present = jax.jit(
            jax.vmap(
                lambda p, r=reader, m=how == "mean": present_errors(
                    r, p, test, ages, pmf, k_present, scale, variant.executed, m
                )
            )
        )(params)
        opened = jax.jit(
            jax.vmap(
                lambda p, b, r=reader, m=how == "mean": open_loop_errors(
                    r, p, b, k_win, pmf, scale, H, variant.executed, m
                ),
                in_axes=(0, None),
            )
        )
        errs = [opened(params, b) for b in wins]
        num = sum(np.asarray(e) * np.asarray(w) for e, w in errs)
        den = sum(np.asarray(w) for _, w in errs)
        obs_err, rew_err = np.asarray(present["obs"]), np.asarray(present["reward"])
        out[how] = dict(
            present=[float(e[live].mean()) for e in obs_err],
            present_reward=[float(e[live].mean()) for e in rew_err],
            present_by_age=[by_age(e, age, live, agent.dmax_obs).tolist() for e in obs_err],
            open_loop=(num / np.maximum(den, 1.0)).tolist(),
        )

    @jax.jit
    def losses(p, b, k):  # the loss terms and the gradient variance from one graph
        return wmod.world_model_loss_grad_variance(agent, p, b, k, budget.micro, pmf)

    per_batch = [
        jax.vmap(losses, in_axes=(0, None, None))(params, b, jax.random.fold_in(k_loss, j))
        for j, b in enumerate(wins)
    ]
    for name in per_batch[0]:
        out[name] = np.mean([np.asarray(m[name]) for m in per_batch], 0).tolist()
    return out


__all__ = ["Budget", "by_age", "evaluate", "obs_scale", "open_loop_errors", "present_errors",
           "run_variant", "trainer"]  # fmt: skip
