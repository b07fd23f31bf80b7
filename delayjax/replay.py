r"""Functional replay buffer for DreamerV3: a state pytree and pure ``init/add/sample/update``.

Layout: every leaf of ``ReplayState.data`` has shape ``[num_envs, capacity, *leaf_shape]``
(env-major, then time, as in flashbax), with the dtype of the example step kept (uint8 pixels
stay uint8). All environments step together, so one write head serves them all: ``add`` writes
one time step for every env at slot ``write % capacity``. Sampled batches are batch-major,
``[batch_size, sequence_length, *leaf_shape]`` (``[B, L, ...]``).

Times. ``write`` counts the steps added so far (per env), so step ``t`` (0-based, the ``t``-th
``add``) lives in slot ``t % capacity`` until step ``t + capacity`` overwrites it. ``write`` is
int32: a buffer takes at most ``2**31 - 1`` adds. ``filled = min(write, capacity)`` steps are
stored per env, the times ``write - filled .. write - 1``.

Valid window starts (the sampling invariant). A window of ``L`` steps starting at time ``s``
holds times ``s .. s + L - 1``; it is valid iff every one of them is stored::

    write - filled <= s    and    s + L <= write,

so there are ``filled - L + 1`` valid starts per env. Such a window never crosses the write head
(its newest step is older than ``write``) and holds no overwritten step, also when its slots
wrap around the end of the ring. ``sample`` draws the env and the start uniformly over these.

Shards (data parallelism). With ``ReplayConfig.shards = S > 1`` the envs form ``S`` contiguous
groups of ``num_envs / S``, and each group draws ``batch_size / S`` of the windows from its own
envs with its own key (batch rows group-major). Laid out with its env axis split over ``S``
devices (or a divisor of ``S``), the buffer is then sampled and written back without moving a
window between devices. Each window is still uniform over envs and starts; the batch is
stratified over the groups.

Episode boundaries are not special: a window may span the end of one episode and the start of
the next. The stored per-step flags (``is_first``, the continue flag) mark the boundary, and the
world model resets its state where ``is_first`` is set, as DreamerV3's replay does.

Replay context (DreamerV3): training writes the latents it computed back into the sampled
windows with ``update``, so that a later window starts from a stored latent.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from delayjax._checks import concrete, positive_int

__all__ = [
    "ReplayConfig",
    "ReplayState",
    "add",
    "can_sample",
    "describe",
    "init",
    "memory_bytes",
    "sample",
    "update",
]

_GIB = 2**30


@dataclass(frozen=True)
class ReplayConfig:
    """Static sizes of a replay buffer (hashable: pass it as a static argument to ``jit``).

    Attributes:
        capacity: time steps stored per environment (the ring length).
        num_envs: environments that step together; every ``add`` writes one step for each.
        sequence_length: ``L``, the number of consecutive time steps in a sampled window.
        shards: groups of envs that sample apart (module docstring); must divide ``num_envs``.
    """

    capacity: int
    num_envs: int
    sequence_length: int
    shards: int = 1

    def __post_init__(self):
        for name in ("capacity", "num_envs", "sequence_length", "shards"):
            positive_int(getattr(self, name), f"ReplayConfig.{name}")
        if self.num_envs % self.shards:
            raise ValueError(
                f"ReplayConfig.shards ({self.shards}) must divide num_envs ({self.num_envs}): "
                "every shard holds the same number of envs"
            )
        if self.sequence_length > self.capacity:
            raise ValueError(
                f"ReplayConfig.sequence_length ({self.sequence_length}) must be <= capacity "
                f"({self.capacity}): a window must fit in the stored steps"
            )


@struct.dataclass
class ReplayState:
    """Replay contents and write head.

    Attributes:
        data: pytree of the example step's structure; leaves ``[num_envs, capacity, ...]``.
        write: int32 ``[]``, steps added so far = the time of the next step written; it goes to
            slot ``write % capacity``.
        filled: int32 ``[]``, steps stored per env, ``min(write, capacity)``.
    """

    data: Any
    write: jax.Array
    filled: jax.Array


def _specs(example_step) -> Any:
    """Shape and dtype of every leaf of one env's step (arrays, scalars or ShapeDtypeStructs)."""

    def spec(x):
        if isinstance(x, jax.ShapeDtypeStruct):
            return x
        return jax.ShapeDtypeStruct(tuple(np.shape(x)), jnp.result_type(x))

    return jax.tree.map(spec, example_step)


def _step_bytes(example_step) -> int:
    leaves = jax.tree.leaves(_specs(example_step))
    return sum(math.prod(x.shape) * np.dtype(x.dtype).itemsize for x in leaves)


def memory_bytes(config: ReplayConfig, example_step) -> int:
    """Bytes ``init`` allocates for ``data``: ``num_envs * capacity * (bytes of one step)``."""
    return config.num_envs * config.capacity * _step_bytes(example_step)


def _fmt_size(num_bytes: int) -> str:
    return f"{num_bytes / _GIB:.3g} GiB ({num_bytes:,} bytes)"


def describe(config: ReplayConfig, example_step) -> str:
    """One line a host can print: sizes, leaves and total memory of the buffer.

    Example: ``replay: 1,000,000 steps x 16 envs x 12,290 B/step (image: uint8[64,64,3], ...)
    = 183 GiB``.
    """
    leaves, _ = jax.tree_util.tree_flatten_with_path(_specs(example_step))
    parts = []
    for path, x in leaves:
        name = ".".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path) or "step"
        shape = ",".join(str(d) for d in x.shape)
        parts.append(f"{name}: {np.dtype(x.dtype).name}[{shape}]")
    total = memory_bytes(config, example_step)
    return (
        f"replay: {config.capacity:,} steps x {config.num_envs:,} envs x "
        f"{_step_bytes(example_step):,} B/step ({', '.join(parts)}) = {total / _GIB:.3g} GiB"
    )


def init(config: ReplayConfig, example_step, max_bytes: int | None = None) -> ReplayState:
    """An empty buffer shaped after one env's step.

    Args:
        config: the buffer's sizes.
        example_step: one time step for one env (a pytree of arrays, scalars or
            ``jax.ShapeDtypeStruct``); only shapes and dtypes are read.
        max_bytes: refuse to allocate more than this many bytes (``None``: no limit).

    Returns:
        A ``ReplayState`` whose ``data`` leaves are zeros of shape
        ``[num_envs, capacity, *leaf_shape]`` and the leaf's dtype; ``write = filled = 0``.

    Raises:
        ValueError: if ``memory_bytes(config, example_step)`` exceeds ``max_bytes`` (checked
            before anything is allocated).
    """
    need = memory_bytes(config, example_step)
    if max_bytes is not None and need > max_bytes:
        raise ValueError(
            f"replay buffer needs {_fmt_size(need)} but max_bytes allows {_fmt_size(max_bytes)}: "
            f"{describe(config, example_step)}"
        )
    prefix = (config.num_envs, config.capacity)
    data = jax.tree.map(lambda x: jnp.zeros(prefix + x.shape, x.dtype), _specs(example_step))
    return ReplayState(data=data, write=jnp.int32(0), filled=jnp.int32(0))


def _check_leaves(where: str, values, stored, prefix: tuple[int, ...], lead: int) -> None:
    """Trace-time contract: same tree, ``values`` leaf = ``prefix + stored.shape[lead:]``."""
    if jax.tree.structure(values) != jax.tree.structure(stored):
        raise ValueError(
            f"{where}: tree structure {jax.tree.structure(values)} does not match the stored "
            f"{jax.tree.structure(stored)}"
        )
    paths, _ = jax.tree_util.tree_flatten_with_path(values)
    for (path, v), s in zip(paths, jax.tree.leaves(stored), strict=True):
        want = prefix + s.shape[lead:]
        if v.shape != want or v.dtype != s.dtype:
            raise ValueError(
                f"{where}: leaf {jax.tree_util.keystr(path) or '<root>'} is "
                f"{v.dtype}{list(v.shape)}, expected {s.dtype}{list(want)}"
            )


def add(state: ReplayState, step) -> ReplayState:
    """Write one time step for every env at slot ``write % capacity``; jittable.

    Args:
        state: the buffer.
        step: pytree of the stored structure with leaves ``[num_envs, *leaf_shape]`` and the
            stored dtypes (checked at trace time).

    Returns:
        The buffer with the step stored, ``write + 1`` and ``filled`` raised up to capacity.
    """
    num_envs, capacity = jax.tree.leaves(state.data)[0].shape[:2]
    _check_leaves("replay.add", step, state.data, (num_envs,), 2)
    slot = state.write % capacity
    data = jax.tree.map(
        lambda x, v: jax.lax.dynamic_update_index_in_dim(x, v, slot, axis=1), state.data, step
    )
    return state.replace(
        data=data,
        write=state.write + 1,
        filled=jnp.minimum(state.filled + 1, capacity).astype(jnp.int32),
    )


def can_sample(state: ReplayState, config: ReplayConfig) -> jax.Array:
    """Bool ``[]``: at least ``sequence_length`` steps are stored (traced; use in ``lax.cond``)."""
    return state.filled >= config.sequence_length


def _window_times(start: jax.Array, length: int) -> jax.Array:
    return start[:, None] + jnp.arange(length, dtype=jnp.int32)


def sample(state: ReplayState, key: jax.Array, batch_size: int, config: ReplayConfig):
    """Draw ``batch_size`` windows of ``L = config.sequence_length`` consecutive steps.

    The env is uniform over ``num_envs`` and, independently, the start time ``s`` is uniform over
    the ``filled - L + 1`` valid starts ``write - filled <= s <= write - L`` (module docstring),
    so a window never holds an overwritten or unwritten step; with ``config.shards > 1``, per
    shard (module docstring; ``batch_size`` must split over them). Jittable with ``batch_size``
    and ``config`` static; the gather is one vectorised index per leaf (and shard).

    Behaviour before ``L`` steps are stored: if ``state.filled`` is concrete (outside ``jit``)
    this raises ``ValueError``. Under ``jit`` it cannot be checked; the windows then start at the
    oldest stored step and include unwritten (zero) slots, so gate the call with
    ``can_sample``.

    Args:
        state: the buffer.
        key: PRNG key.
        batch_size: ``B``, windows to draw (with replacement).
        config: the buffer's sizes.

    Returns:
        ``(batch, indices)``: ``batch`` has the stored structure with leaves
        ``[B, L, *leaf_shape]``; ``indices = (env [B], start [B])``, both int32, where ``start``
        is the absolute time of the window's first step (its slot is ``start % capacity``).
        Pass ``indices`` to ``update`` to write back into the same windows.
    """
    L = config.sequence_length
    filled = concrete(state.filled)  # None when traced (under jit or vmap): cannot check here
    if filled is not None and int(filled) < L:
        raise ValueError(
            f"replay.sample: {int(filled)} steps stored per env, need sequence_length={L}; "
            "check can_sample(state, config) before sampling"
        )
    S = config.shards
    if S == 1:
        return _draw(state.data, state.write, state.filled, key, batch_size, config)
    if batch_size % S:
        raise ValueError(
            f"replay.sample: batch_size {batch_size} does not split over the replay's {S} "
            f"shards; use a multiple of {S}"
        )
    per = config.num_envs // S
    draw = lambda data, k: _draw(data, state.write, state.filled, k, batch_size // S, config)  # noqa: E731
    batch, (env, start) = jax.vmap(draw)(_grouped(state.data, S), jax.random.split(key, S))
    env = env + per * jnp.arange(S, dtype=jnp.int32)[:, None]  # group-local -> global env
    return _flat(batch), (env.reshape(-1), start.reshape(-1))


def _grouped(tree, shards: int):
    """Leaves ``[S * n, ...] -> [S, n, ...]``."""
    return jax.tree.map(lambda x: x.reshape(shards, x.shape[0] // shards, *x.shape[1:]), tree)


def _flat(tree):
    """Leaves ``[S, n, ...] -> [S * n, ...]``."""
    return jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), tree)


def _draw(data, write, filled, key, batch_size: int, config: ReplayConfig):
    """``sample`` over the envs of ``data`` (``[envs, capacity, ...]`` leaves)."""
    L = config.sequence_length
    num_envs = jax.tree.leaves(data)[0].shape[0]
    key_env, key_start = jax.random.split(key)
    env = jax.random.randint(key_env, (batch_size,), 0, num_envs, dtype=jnp.int32)
    num_starts = jnp.maximum(filled - L + 1, 1)
    offset = jax.random.randint(key_start, (batch_size,), 0, num_starts, dtype=jnp.int32)
    start = write - filled + offset
    slots = _window_times(start, L) % config.capacity  # [B, L]
    batch = jax.tree.map(lambda x: x[env[:, None], slots], data)
    return batch, (env, start)


def update(state: ReplayState, indices, values: Mapping[str, Any], shards: int = 1) -> ReplayState:
    """Write per-step values back into sampled windows (DreamerV3's replay context); jittable.

    For each key of ``values``, ``state.data[key]`` (an array or a pytree) gets, at env
    ``env[b]`` and time ``start[b] + l``, the value ``values[key][b, l]``. Steps no longer stored
    (overwritten by ``add`` calls since ``sample``) are skipped, so a stale write-back never
    lands on newer data. Where sampled windows overlap, the same step gets one of the written
    values (which one is unspecified). Keys not in ``values`` are untouched.

    Args:
        state: the buffer; ``state.data`` must be a mapping.
        indices: ``(env [B], start [B])`` as returned by ``sample``.
        values: dict from existing data keys to pytrees of the stored structure under that key,
            leaves ``[B, L, *leaf_shape]`` with the stored dtype (checked at trace time). ``L``
            is read from the values (normally ``config.sequence_length``).
        shards: the ``config.shards`` of the ``sample`` that drew ``indices``: each shard's
            rows are written into its own envs only (module docstring).

    Returns:
        The buffer with the values written; ``write`` and ``filled`` unchanged.

    Raises:
        ValueError: unknown key, or a shape/dtype mismatch (at trace time).
    """
    if not isinstance(state.data, Mapping):
        raise ValueError(f"replay.update needs dict data, got {type(state.data).__name__}")
    unknown = sorted(set(values) - set(state.data))
    if unknown:
        raise ValueError(
            f"replay.update: keys {unknown} are not in the buffer (has {sorted(state.data)})"
        )
    env, start = indices
    if not values:
        return state
    first = jax.tree.leaves(values)[0]
    batch_size, L = first.shape[:2]
    if env.shape != (batch_size,) or start.shape != (batch_size,):
        raise ValueError(
            f"replay.update: indices have shapes {env.shape}, {start.shape}; values have "
            f"batch size {batch_size}"
        )
    num_envs, capacity = jax.tree.leaves(state.data)[0].shape[:2]
    positive_int(shards, "shards", numpy=False)
    if num_envs % shards or batch_size % shards:
        raise ValueError(
            f"replay.update: {shards} shards must divide the {num_envs} envs and the batch "
            f"size {batch_size}"
        )
    times = _window_times(start, L)  # [B, L]
    stored = (times >= state.write - state.filled) & (times < state.write)
    # Skipped steps get an out-of-range slot, which mode="drop" discards.
    slots = jnp.where(stored, times % capacity, capacity)
    if shards == 1:
        write = lambda x, v: _write(x, v, env, slots)  # noqa: E731
    else:  # each shard's rows into its own envs, by group-local index
        local = env.reshape(shards, -1) - num_envs // shards * jnp.arange(shards)[:, None]
        group_slots = slots.reshape(shards, -1, L)

        def write(x, v):
            x, v = _grouped(x, shards), _grouped(v, shards)
            return _flat(jax.vmap(_write)(x, v, local, group_slots))

    data = dict(state.data)
    for name, value in values.items():
        _check_leaves(f"replay.update[{name!r}]", value, data[name], (batch_size, L), 2)
        data[name] = jax.tree.map(write, data[name], value)
    return state.replace(data=data if type(state.data) is dict else type(state.data)(data))


def _write(x: jax.Array, v: jax.Array, env: jax.Array, slots: jax.Array) -> jax.Array:
    """``x[env[b], slots[b, l]] = v[b, l]``, out-of-range slots dropped."""
    return x.at[env[:, None], slots].set(v, mode="drop")
