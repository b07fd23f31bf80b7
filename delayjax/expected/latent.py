"""The public entry point ``expected_latent``: argument checks, the batch, reset alignment and the
dispatch to the tree expansion or the collapsed filter."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from delayjax._checks import boolean, concrete
from delayjax.delays.distributions import validate_pmf
from delayjax.expected.branches import Step, Steps, age_law_before_start
from delayjax.expected.collapsed import collapse
from delayjax.expected.merge import Adapt, Merge, split_merged, weighted_mean
from delayjax.expected.plan import (
    DEFAULT_MEMORY_LIMIT,
    ExpectedModel,
    check_memory,
    expected_latent_plan,
)
from delayjax.expected.tree import expand_tree


def _check_init_age(init_age: Any, dmax: int, batch: int | None) -> jax.Array:
    age = jnp.asarray(init_age)
    allowed = [()] if batch is None else [(), (batch,)]
    if age.shape not in allowed:
        raise ValueError(
            f"init_age must have shape {' or '.join(map(str, allowed))}, got {age.shape}"
        )
    if not jnp.issubdtype(age.dtype, jnp.integer):
        raise ValueError(f"init_age must be an integer age, got dtype {age.dtype}")
    if (value := concrete(age)) is not None and (value.min() < 0 or value.max() > dmax):
        raise ValueError(f"init_age must be in 0..{dmax} (dmax_a), got {value.tolist()}")
    return age.astype(jnp.int32)


def _raise_on_contradiction(bad: np.ndarray, reports: np.ndarray) -> None:
    """Host check of the flags ``[..., T]`` of ``expected_latent`` (a ``jax.debug.callback``:
    under ``jit`` the error reaches the caller as a runtime error with this message)."""
    bad = np.asarray(bad)
    if not bad.any():
        return
    where = tuple(int(i) for i in np.argwhere(bad)[0])
    raise ValueError(
        f"expected_latent: the report at step {where[-1]} (index {where}), e = "
        f"{int(np.asarray(reports)[where])}, contradicts every execution path: it has "
        "probability zero under the pmf and the earlier reports and resets. Reports must be "
        "the executed ages (e_k <= e_{k-1} + 1, 0 at an episode start) and the pmf must give "
        "them positive probability (e.g. a Dirichlet prior on the estimate)."
    )


def _state_bytes(state: Any, batched: bool) -> int:
    """Bytes of one (unbatched) state."""
    total = 0
    for leaf in jax.tree.leaves(state):
        if jax.dtypes.issubdtype(getattr(leaf, "dtype", None), jax.dtypes.prng_key):
            leaf = jax.eval_shape(jax.random.key_data, leaf)  # a key's bytes: its raw data
        shape = np.shape(leaf)[1:] if batched else np.shape(leaf)
        total += int(np.prod(shape)) * np.dtype(jnp.result_type(leaf)).itemsize
    return total


def _check_steps(name: str, value: Any, batch: int | None, horizon: int, kind: str) -> jax.Array:
    arr = jnp.asarray(value)
    want = (horizon,) if batch is None else (batch, horizon)
    if arr.shape != want:
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    if kind == "bool" and arr.dtype != jnp.bool_:
        raise ValueError(f"{name} must be boolean, got dtype {arr.dtype}")
    if kind == "int" and not jnp.issubdtype(arr.dtype, jnp.integer):
        raise ValueError(f"{name} must be integer ages (-1: unknown), got dtype {arr.dtype}")
    return arr


def expected_latent(
    step: Step,
    state: Any,
    issued: jax.Array,
    pmf: jax.Array,
    *,
    horizon: int,
    K: int,
    model: ExpectedModel = "exact",
    merge: Merge | None = None,
    init_age: jax.Array | int | None = None,
    inputs: Any = None,
    resets: jax.Array | None = None,
    reports: jax.Array | None = None,
    reset_state: Any = None,
    memory_limit: int = DEFAULT_MEMORY_LIMIT,
    for_gradients: bool = True,
    adapt: Adapt | None = None,
    remat: bool = False,
) -> tuple[Any, Any, jax.Array]:
    """The expected state after each of ``horizon`` imagination steps under random execution.

    Args:
      step: transition ``step(state, action) -> state`` on one (unbatched) state pytree, or
        ``step(state, action, x)`` when ``inputs`` are given; it may close over parameters
        (``jax.grad`` flows through it).
      state: start state pytree; leaves ``[...]``, or ``[B, ...]`` when ``issued`` is batched.
      issued: ``[dmax_a + horizon, A]`` or ``[B, dmax_a + horizon, A]`` issued actions, oldest
        first: step ``k`` executes ``issued[k + dmax_a - e]`` when the executed age is ``e``.
      pmf: ``[dmax_a + 1]`` action-delay pmf (e.g. ``delays.stats.pmf`` of the online estimate).
      horizon: ``T >= 1`` steps.
      K: merge period; ``K >= T`` expands the full tree. ``collapsed`` uses it only with
        ``reports`` (the period at which a known report restarts it).
      model: ``"exact"`` (default: this project's extension, the exact law of the executed age
        under per-message delays, as ``DelayedDreamer`` and ``experiments.train`` use),
        ``"paper"`` (Eq. 4, 7-8 as published) or ``"collapsed"`` (see the module docstring).
      merge: ``merge(states, weights) -> state`` (``merge(states, weights, x)`` with ``inputs``)
        rebuilding a state from branches ``[n, ...]`` and their probabilities ``[n]`` (summing
        to one; padding branches get weight 0); default ``weighted_mean``. It may return
        ``Merged(state, extra)``: ``extra`` is stacked per step beside the states.
      init_age: executed age at the step before step 0, in ``0..dmax_a`` (int, or ``[B]`` when
        batched); ``None``: stationary. Checked when concrete; a traced value must be in range.
      inputs: optional per-step inputs (observation tokens, keys...), a pytree of ``[T, ...]``
        (``[B, T, ...]`` batched) leaves; step ``k``'s slice goes to ``step`` and ``merge``.
      resets: optional bool ``[T]`` (``[B, T]``): step ``k`` starts an episode. The tree restarts
        there: every branch steps from ``reset_state`` (default: zeros), the actions issued
        before (``issued[<= k + dmax_a]``) are the default zeros, and the age law restarts as a
        point mass at 0 for the step itself (``delays.executed_age_from_start``). The blocks are
        aligned so that one starts at the first reset (the block before it is shortened); a
        later reset in the same horizon starts a new block early.
      reports: optional int ``[T]`` (``[B, T]``): ``e_{k-1}`` when known (the executor's report,
        e.g. a replay record's ``prev_age``), ``-1`` if not; a block that starts at a known
        report starts its age law there instead of from the carried marginal.
      reset_state: the state an episode starts from (one unbatched state), with ``resets``.
      memory_limit: bytes of branch states allowed; checked before tracing. The estimate counts
        the states reverse-mode differentiation keeps (``for_gradients=True``, the training use)
        or those alive at once in a forward pass (``False``). A ``jax.vmap`` applied on top hides
        the batch from it: pass the batch in ``issued`` instead.
      for_gradients: which of the two estimates ``memory_limit`` applies to.
      adapt: optional ``adapt(children, probs) -> bool scalar`` (``paper``/``exact`` only; e.g.
        ``spread_below``), called at every step of a block but its last, after the step's
        branches ``[n, ...]`` and probabilities ``[n]`` are formed and merged (the step's output
        is unchanged). Where it is true (traced, per batch element), every branch's state is
        replaced by the step's merged state, keeping the branches' ages and probabilities: the
        rest of the block expands from the merged state with the carried path probabilities,
        which later known reports still condition. It changes the
        result, not the cost: the branch count is that of ``K`` and nothing is saved under
        ``jit``.
      remat: recompute each block's branches (each step's, for ``collapsed``) in the backward
        pass instead of keeping them (``jax.checkpoint``): reverse mode then keeps only the
        states carried between blocks, and ``memory_limit`` applies to those alive at once.
        Values and gradients are those without it; it trades a second forward pass of the tree
        for its saved states' bytes.

    Returns:
      ``(per_step, last, branch_counts)``: the expected states stacked ``[T, ...]`` (``[B, T, ...]``
      if batched; ``Merged(states, extras)`` when ``merge`` returns ``Merged``), the last state
      (``[...]`` / ``[B, ...]``), and int32 ``[T]`` branches alive after each step without
      resets.

    Raises:
      ValueError: for a bad configuration, mismatched shapes, or a tree over ``memory_limit``.
    """
    pmf = jnp.asarray(pmf)
    if pmf.ndim != 1:
        raise ValueError(f"pmf must be [dmax_a + 1], got shape {pmf.shape}")
    if (value := concrete(pmf)) is not None:
        validate_pmf(value)
    if adapt is not None and model == "collapsed":
        raise ValueError(
            "adapt is not supported with model 'collapsed': it already merges every step"
        )
    if adapt is not None and not callable(adapt):
        raise ValueError(f"adapt must be callable (children, probs) -> bool, got {adapt!r}")
    dmax = pmf.shape[0] - 1
    plan = expected_latent_plan(dmax, horizon=horizon, K=K, model=model)
    issued = jnp.asarray(issued)
    if issued.ndim not in (2, 3) or issued.shape[-2] != dmax + horizon:
        raise ValueError(
            f"issued must be [dmax_a + horizon, A] = [{dmax + horizon}, A] (or batched "
            f"[B, {dmax + horizon}, A]) for dmax_a={dmax}, horizon={horizon}; got {issued.shape}"
        )
    batched = issued.ndim == 3
    batch = issued.shape[0] if batched else None
    if batched:
        bad = [
            x.shape for x in jax.tree.leaves(state) if x.ndim == 0 or x.shape[0] != issued.shape[0]
        ]
        if bad:
            raise ValueError(
                f"batched issued [B={issued.shape[0]}, ...] needs state leaves [B, ...]; got {bad}"
            )
    lead = (horizon,) if batch is None else (batch, horizon)
    bad = [x.shape for x in jax.tree.leaves(inputs) if tuple(x.shape[: len(lead)]) != lead]
    if bad:
        raise ValueError(f"inputs leaves must lead with {lead} ([B, T] or [T]); got {bad}")
    if resets is not None:
        resets = _check_steps("resets", resets, batch, horizon, "bool")
    if reports is not None:
        reports = _check_steps("reports", reports, batch, horizon, "int").astype(jnp.int32)
    length = min(K, horizon)
    shifted = resets is not None and model != "collapsed" and length > 1
    check = plan
    if shifted:  # one more (partly padding) block for the alignment to the first reset
        check = expected_latent_plan(dmax, horizon=horizon + length - 1, K=length, model=model)
    keep = for_gradients and not boolean(remat, "remat")
    check_memory(check, _state_bytes(state, batched) * (batch or 1), memory_limit, keep)
    if init_age is not None:
        init_age = _check_init_age(init_age, dmax, batch)
    merge = weighted_mean if merge is None else merge
    if reset_state is None:
        single = jax.tree.map(lambda x: x[0], state) if batched else state
        reset_state = jax.tree.map(jnp.zeros_like, single)

    def one(s, acts, age, x, rst, rep):
        law0 = age_law_before_start(pmf, age)
        t = jnp.arange(horizon, dtype=jnp.int32)
        rst = jnp.zeros(horizon, bool) if rst is None else rst
        rep = jnp.full(horizon, -1, jnp.int32) if rep is None else rep
        if model == "collapsed":
            steps = Steps(t, x, rst, rep)
            return collapse(step, merge, s, acts, pmf, plan, law0, steps, reset_state, remat)
        if not shifted:
            steps = Steps(t, x, rst, rep)
            static = resets is None
            return expand_tree(
                step, merge, s, acts, pmf, plan, law0, steps, reset_state, static, adapt, remat
            )
        # Shift so that a block starts at the first reset; padding steps in front (t < 0) and
        # behind (t >= T) are dropped.
        first = jnp.where(rst.any(), jnp.argmax(rst), 0).astype(jnp.int32)
        pad = (-first) % length
        grid = jnp.arange(horizon + length - 1, dtype=jnp.int32) - pad
        idx = jnp.clip(grid, 0, horizon - 1)
        real = (grid >= 0) & (grid < horizon)
        steps = Steps(
            grid,
            jax.tree.map(lambda v: v[idx], x),
            rst[idx] & real,
            jnp.where(real, rep[idx], -1),
        )
        outs = expand_tree(
            step, merge, s, acts, pmf, plan, law0, steps, reset_state, False, adapt, remat
        )
        return jax.tree.map(lambda v: jax.lax.dynamic_slice_in_dim(v, pad, horizon), outs)

    if batched:
        axis = lambda v: None if v is None or jnp.ndim(v) == 0 else 0  # noqa: E731
        in_axes = (0, 0, axis(init_age), None if inputs is None else 0, axis(resets), axis(reports))
        per_step, bad = jax.vmap(one, in_axes=in_axes)(
            state, issued, init_age, inputs, resets, reports
        )
        pick = lambda v: v[:, -1]  # noqa: E731
    else:
        per_step, bad = one(state, issued, init_age, inputs, resets, reports)
        pick = lambda v: v[-1]  # noqa: E731
    if reports is not None:
        jax.debug.callback(_raise_on_contradiction, bad, reports)
    last = jax.tree.map(pick, split_merged(per_step)[0])
    return per_step, last, jnp.asarray(plan.branch_counts, jnp.int32)
