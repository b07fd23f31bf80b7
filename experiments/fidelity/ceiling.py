"""The physics ceiling of a fidelity cell: what perfect knowledge of the dynamics says each
belief about the execution path can gain (issue 39).

At every live decision ``t`` of recorded delayed episodes the true environment state at the held
observation's step ``τ = t - ω`` is restored and the true dynamics roll ``ω`` steps to ``t``
under each hypothesis about the executed actions (the executed age ``e_k`` of step ``k``; step
``k`` executes ``a_{k - e_k}``, default zeros before the episode began):

* ``executed``: the true executed actions, the bound (zero up to float rounding);
* ``issued``: every age 0, what ``dreamer`` trains with;
* ``still``: no motion, ``ô_t = o_τ`` (``dreamer``'s belief about the present);
* ``latent``: the most likely age path given the report ``e_{τ-1}``;
* ``mean_step``: the expected state with a merge at every step (``K = 1``): the environment
  state averaged over the step's ages (``expected_latent`` with ``K = 1`` on the true dynamics);
* ``all_paths``: the mean observation over every age path, the minimum-squared-error estimate
  from what the agent knows (large ``K``): enumerated (``expected_latent`` with the full tree)
  where the tree has at most ``enumerate_nodes`` nodes, else ``samples`` paths drawn from the
  chain, its error debiased by the Monte Carlo variance over ``samples`` (its own standard error
  stated).

The error is the fidelity benchmark's: ``Σ_i ((ô_i - o_i) / s_i)² / D`` over the proprioceptive
observation (whatever the cell's encoder sees: the ceiling is about the state), ``s_i`` the std
of live true observations. ``present``: at ``t`` (0 at ``ω = 0``); ``d_step[d]``: ``d`` steps
after ``τ`` for the decisions with ``ω >= d``. Intervals are over environments (each env's mean
over its decisions), paired where two hypotheses are compared.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from delayjax.delays import DelayedEnv
from delayjax.delays.execution import executed_age_transition
from delayjax.delays.paths import most_likely_ages
from delayjax.expected import expected_latent, expected_latent_plan
from experiments.fidelity.data import Behaviour
from experiments.fidelity.intervals import t_quantile

HYPOTHESES = ("executed", "issued", "still", "latent", "mean_step", "all_paths")
#: The comparisons a cell's beliefs make, as ``(better, worse)``: the gain of the first.
GAINS = (
    ("executed", "still"),
    ("all_paths", "still"),
    ("executed", "issued"),
    ("latent", "issued"),
    ("mean_step", "latent"),
    ("all_paths", "latent"),
    ("all_paths", "mean_step"),
    ("all_paths", "issued"),
)


@dataclass(frozen=True)
class CeilingConfig:
    """``samples``: Monte Carlo paths of ``all_paths`` when the tree has more than
    ``enumerate_nodes`` nodes per decision."""

    samples: int = 64
    enumerate_nodes: int = 400

    def __post_init__(self) -> None:
        if self.samples < 2:
            raise ValueError(f"ceiling samples must be >= 2, got {self.samples}")
        if self.enumerate_nodes < 1:
            raise ValueError(f"enumerate_nodes must be >= 1, got {self.enumerate_nodes}")


class Decision(NamedTuple):
    """What one decision needs, for one environment: the state at ``τ`` and the actions."""

    start: Any  # the environment state at τ
    issued: jax.Array  # [dmax_a + H, A]: a_{τ-dmax_a} .. a_{τ+H-1} (zeros before the episode)
    executed: jax.Array  # [H, A]: the true executed actions of steps τ .. τ+H-1
    report: jax.Array  # int32 e_{τ-1}


class Rings(NamedTuple):
    """Per environment, the last ``H + 1`` environment states (``[H + 1, ...]``, oldest first,
    the newest at ``t``), the last ``dmax_a + H`` issued actions and the last ``H`` executed
    ones (zeros before the episode began)."""

    states: Any
    issued: jax.Array
    executed: jax.Array


def observation(state) -> jax.Array:
    """The proprioceptive observation of an environment state (``obs_of``'s default)."""
    return state.obs


def scale_of(obs: np.ndarray) -> np.ndarray:
    """Per-dimension std ``[D]`` of observations ``[n, D]`` (1 where constant), as
    ``bench.obs_scale``."""
    std = np.asarray(obs, np.float64).reshape(obs.shape[0], -1).std(0)
    return np.where(std > 1e-6, std, 1.0)


def headline(result: dict) -> str:
    """One line: each hypothesis's present-state error and the gains of ``GAINS``."""
    h = result["hypotheses"]
    errs = ", ".join(f"{k} {h[k]['present'][0]:.4f}" for k in HYPOTHESES)
    gains = ", ".join(
        f"{k} {v['present'][0]:+.4f} ± {v['present'][1]:.4f}" for k, v in result["gains"].items()
    )
    return f"present: {errs}; gains: {gains}"


def _roll(step, state, actions: jax.Array):
    """States after each of ``actions`` ``[H, A]``: ``[H, ...]``."""

    def body(s, a):
        s = step(s, a)
        return s, s

    return jax.lax.scan(body, state, actions)[1]


def _executed_actions(issued: jax.Array, ages: jax.Array, dmax_a: int) -> jax.Array:
    """``[H, A]``: step ``k`` executes ``issued[k + dmax_a - e_k]``."""
    return issued[jnp.arange(ages.shape[-1]) + dmax_a - ages]


def predictions(
    step, obs_of, decision: Decision, pmf: jax.Array, H: int, key: jax.Array, config: CeilingConfig
) -> dict:
    """Each hypothesis's observations after ``1..H`` steps from ``decision.start``: a dict of
    ``[H, D]``, plus ``all_paths_var`` ``[H, D]``, the variance of the Monte Carlo mean
    ``all_paths`` (zero when enumerated)."""
    d = pmf.shape[0] - 1
    report = decision.report
    nodes = expected_latent_plan(d, horizon=H, K=H, model="exact").total_nodes
    enumerate_all = nodes <= config.enumerate_nodes
    # Every path hypothesis in one vmapped rollout (one copy of the dynamics to compile):
    # executed, issued, most likely, then the Monte Carlo paths.
    mode = most_likely_ages(pmf, H, model="exact", init_age=report)
    paths = [_executed_actions(decision.issued, mode, d)[None]]
    if not enumerate_all:
        ages = sample_paths(key, pmf, report, H, config.samples)  # [M, H]
        paths.append(jax.vmap(lambda a: _executed_actions(decision.issued, a, d))(ages))
    acts = jnp.concatenate([decision.executed[None], decision.issued[None, d:], *paths])
    rolled = jax.vmap(lambda a: obs_of(_roll(step, decision.start, a)))(acts)  # [3 (+M), H, D]
    here = obs_of(decision.start)
    out = {
        "executed": rolled[0],
        "issued": rolled[1],
        "still": jnp.broadcast_to(here, (H, *here.shape)),
        "latent": rolled[2],
    }
    kw = dict(horizon=H, model="exact", init_age=report, for_gradients=False)
    per_step, _, _ = expected_latent(step, decision.start, decision.issued, pmf, K=1, **kw)
    out["mean_step"] = obs_of(per_step)
    if enumerate_all:
        per_step, _, _ = expected_latent(step, decision.start, decision.issued, pmf, K=H, **kw)
        out["all_paths"] = obs_of(per_step)
        out["all_paths_var"] = jnp.zeros_like(out["all_paths"])
        return out
    out["all_paths"] = rolled[3:].mean(0)
    out["all_paths_var"] = rolled[3:].var(0, ddof=1) / config.samples  # [H, D] per dimension
    return out


def sample_paths(key: jax.Array, pmf: jax.Array, report: jax.Array, H: int, n: int) -> jax.Array:
    """``n`` age paths ``[n, H]`` of the exact chain from ``e_{-1} = report``."""
    logp = jnp.log(executed_age_transition(pmf))

    def body(prev, k):
        e = jax.random.categorical(k, logp[prev])
        return e, e

    def one(k):
        return jax.lax.scan(body, jnp.asarray(report, jnp.int32), jax.random.split(k, H))[1]

    return jax.vmap(one)(jax.random.split(key, n))


def record_ceiling(
    env: DelayedEnv,
    behaviour: Behaviour,
    key: jax.Array,
    num_envs: int,
    steps: int,
    pmf: jax.Array,
    config: CeilingConfig,
    obs_of=observation,
) -> dict:
    """The behaviour's delayed episodes (the keys of ``data.record``: the same episodes for the
    same key) with every hypothesis's predictions at each decision. Returns ``[E, L, ...]``
    arrays: ``pred`` (:func:`predictions`' dict of ``[H, D]``), ``truth`` ``[H, D]``
    (``o_{τ+1} .. o_{τ+H}``, the entries past ``t`` undefined), ``omega`` and ``live``. Jit it with
    ``env``, ``behaviour``, ``num_envs``, ``steps``, ``config`` and ``obs_of`` static."""
    H, d, A = env.dmax_obs, env.dmax_action, env.action_size
    pmf = jnp.asarray(pmf, jnp.float32)
    if H < 1:
        raise ValueError("the ceiling needs an observation delay bound dmax_o >= 1")
    step = env.env.step
    k_reset, k_u, k_run = jax.random.split(key, 3)
    state = jax.vmap(env.reset)(jax.random.split(k_reset, num_envs))
    u = behaviour.initial(k_u, (num_envs, A))

    def fresh(core_env):
        return Rings(
            states=jax.tree.map(lambda x: jnp.broadcast_to(x, (H + 1, *x.shape)), core_env),
            issued=jnp.zeros((d + H, A)),
            executed=jnp.zeros((H, A)),
        )

    rings = jax.vmap(fresh)(state.core.env)
    advance = jax.vmap(_advance_fn(fresh))

    def decide(rings: Rings, view, k):
        omega = view.age.astype(jnp.int32)
        at = H - omega  # ring index of τ
        start = jax.tree.map(lambda x: x[at], rings.states)
        issued = jnp.concatenate([rings.issued, jnp.zeros((H, A))])  # future steps: unused
        issued = jax.lax.dynamic_slice_in_dim(issued, H - omega, d + H)
        executed = jnp.concatenate([rings.executed, jnp.zeros((H, A))])
        executed = jax.lax.dynamic_slice_in_dim(executed, H - omega, H)
        decision = Decision(start, issued, executed, view.executed_age.astype(jnp.int32))
        pred = predictions(step, obs_of, decision, pmf, H, k, config)
        later = jax.tree.map(lambda x: jnp.concatenate([x[1:], x[-1:].repeat(H, 0)]), rings.states)
        truth = obs_of(jax.tree.map(lambda x: jax.lax.dynamic_slice_in_dim(x, at, H), later))
        return pred, truth, omega

    def body(carry, ks):
        k_behaviour, k_paths = ks
        state, u, rings = carry
        action = jnp.clip(u, -1.0, 1.0)
        pred, truth, omega = jax.vmap(decide)(rings, state.obs, jax.random.split(k_paths, num_envs))
        new = jax.vmap(env.step)(state, action)
        live = state.first | state.info.env_stepped
        rings = advance(
            rings, new.core.env, action, new.info.executed_action, new.info.env_stepped, new.first
        )
        out = dict(pred=pred, truth=truth, omega=omega, live=live)
        return (new, behaviour.next(u, k_behaviour), rings), out

    keys = jax.random.split(k_run, steps)  # data.record's: the same behaviour and episodes
    pkeys = jax.vmap(lambda k: jax.random.fold_in(k, 7))(keys)  # the Monte Carlo paths'
    _, out = jax.lax.scan(body, (state, u, rings), (keys, pkeys))
    return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), out)


def _advance_fn(fresh):
    """The rings after one step: shifted by the new state and actions where the environment
    stepped, restarted where a new episode begins, kept otherwise (the drain)."""

    def advance(r: Rings, core_env, issued_a, executed_a, stepped, first):
        shifted = Rings(
            states=jax.tree.map(lambda h, x: jnp.concatenate([h[1:], x[None]]), r.states, core_env),
            issued=jnp.concatenate([r.issued[1:], issued_a[None]]),
            executed=jnp.concatenate([r.executed[1:], executed_a[None]]),
        )
        restarted = fresh(core_env)
        pick = lambda a, b, c: jnp.where(first, a, jnp.where(stepped, b, c))  # noqa: E731
        return jax.tree.map(pick, restarted, shifted, r)

    return advance


def interval(x: np.ndarray) -> tuple[float, float]:
    """Mean and 95% t half-width over the first axis (units: environments)."""
    x = np.asarray(x, np.float64)
    n = x.shape[0]
    half = t_quantile(n - 1) * x.std(ddof=1, axis=0) / np.sqrt(n) if n > 1 else np.inf
    return float(x.mean()), float(half)


def summarize(out: dict, scale: np.ndarray) -> dict:
    """Errors of :func:`record_ceiling`'s output (module docstring), with ``scale`` ``[D]``:
    per hypothesis ``present`` and ``d_step`` (``d = 1..H``) as ``[mean, half-width]`` over
    environments, per-environment means, the paired ``gains`` of ``GAINS`` (present and
    ``d = H``), and ``all_paths_mc_se``: the standard error of the Monte Carlo mean's error."""
    omega = np.asarray(out["omega"])
    live = np.asarray(out["live"])
    E, _ = omega.shape
    H = np.asarray(out["truth"]).shape[2]
    truth = np.asarray(out["truth"], np.float64)
    s2 = np.asarray(scale, np.float64) ** 2
    var = np.asarray(out["pred"]["all_paths_var"], np.float64)
    debias = (var / s2).mean(-1)  # [E, L, H]: E||mean_M - o||² exceeds ||mean - o||² by this
    per_env, res = {}, {}
    for h in HYPOTHESES:
        pred = np.asarray(out["pred"][h], np.float64)
        err = ((pred - truth) ** 2 / s2).mean(-1)  # [E, L, H]: after d = 1..H steps from τ
        if h == "all_paths":
            err = err - debias
        level = np.clip(omega - 1, 0, H - 1)
        present = np.where(omega > 0, np.take_along_axis(err, level[..., None], -1)[..., 0], 0.0)
        d_ok = live[..., None] & (np.arange(1, H + 1) <= omega[..., None])  # [E, L, H]
        env_present = (present * live).sum(1) / np.maximum(live.sum(1), 1)
        env_d = (err * d_ok).sum(1) / np.maximum(d_ok.sum(1), 1)  # [E, H]
        per_env[h] = dict(present=env_present, d_step=env_d)
        res[h] = dict(
            present=interval(env_present),
            d_step=[interval(env_d[:, j]) for j in range(H)],
        )
    gains = {}
    for a, b in GAINS:
        gains[f"{a}-vs-{b}"] = dict(
            present=interval(per_env[b]["present"] - per_env[a]["present"]),
            d_step_H=interval(per_env[b]["d_step"][:, -1] - per_env[a]["d_step"][:, -1]),
        )
    # Delta method: Var ||m - o||²_s ≈ 4 Σ_i (m_i - o_i)² Var(m_i) / s_i⁴ / D² per decision,
    # independent across decisions; the standard error of the present error's mean over them.
    pred = np.asarray(out["pred"]["all_paths"], np.float64)
    dev = 4.0 * ((pred - truth) ** 2 * var / s2**2).sum(-1) / s2.size**2  # [E, L, H]
    level = np.clip(omega - 1, 0, H - 1)
    dev = np.where(omega > 0, np.take_along_axis(dev, level[..., None], -1)[..., 0], 0.0)
    n = max(int(live.sum()), 1)
    return dict(
        hypotheses=res,
        gains=gains,
        per_env={h: {k: v.tolist() for k, v in d.items()} for h, d in per_env.items()},
        decisions=int(live.sum()),
        envs=int(E),
        all_paths_mc_se=float(np.sqrt(dev[live].sum()) / n),
    )
