"""The loop state on a device mesh: seeds across devices, and one agent's data across devices.

A mesh has the axis ``SEED_AXIS`` (``"seeds"``), ``DATA_AXIS`` (``"data"``) or both, in that
order:

* **seeds**: the ``[seeds]`` axis of a vmapped loop state is split over the devices. The seeds
  are independent agents, so XLA partitions the vmapped program with no traffic between
  devices: each device runs its seeds.
* **data** (data parallelism for one agent): the env axis ``[num_envs]`` of everything the
  environments carry (env state, acting state, episode counters, the replay's
  ``[num_envs, capacity, ...]`` data) is split over the devices and the rest (parameters,
  optimiser, keys) is replicated. The replay is sharded by env groups
  (``LoopConfig.data_shards``, :mod:`delayjax.replay`), so each device samples its part of
  the batch from its own envs; the update's batch axis stays split and XLA's SPMD partitioner
  sums the gradient over the devices (an all-reduce): the gradient mean of the global batch.
  On one device the same ``data_shards`` gives the same update, up to the order of sums.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

#: The mesh axis the seed axis is laid on.
SEED_AXIS = "seeds"
#: The mesh axis one agent's env axis (and so its batch) is laid on.
DATA_AXIS = "data"

_AXES = ((SEED_AXIS,), (DATA_AXIS,), (SEED_AXIS, DATA_AXIS))
#: LoopState fields whose leaves lead with the env axis (after the seed axis).
_ENV_FIELDS = ("env", "act", "episode_return", "episode_length")


def seed_mesh(seeds: int, devices: Sequence[jax.Device] | None = None) -> Mesh | None:
    """A one-axis mesh (``SEED_AXIS``) over the most of ``devices`` (default: the local ones)
    whose number divides ``seeds``; ``None`` where that is one device (nothing to spread)."""
    devices = list(jax.local_devices() if devices is None else devices)
    n = _most_dividing(seeds, len(devices))
    if n == 1:
        return None
    return Mesh(np.asarray(devices[:n]), (SEED_AXIS,))


def data_mesh(data: int, seeds: int = 1, devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A mesh that splits one agent's data over ``data`` devices (``DATA_AXIS``) and, with
    ``seeds > 1``, the seeds over the most groups of ``data`` devices that divide them
    (``(SEED_AXIS, DATA_AXIS)``; one group: the data axis alone). ``devices`` default to the
    local ones; ``ValueError`` if there are fewer than ``data``."""
    devices = list(jax.local_devices() if devices is None else devices)
    if not isinstance(data, int) or data < 2:
        raise ValueError(f"a data mesh splits one agent over devices: data >= 2, got {data!r}")
    if data > len(devices):
        raise ValueError(f"data={data} needs {data} devices, but {len(devices)} are given")
    groups = _most_dividing(seeds, len(devices) // data)
    if groups == 1:
        return Mesh(np.asarray(devices[:data]), (DATA_AXIS,))
    grid = np.asarray(devices[: groups * data]).reshape(groups, data)
    return Mesh(grid, (SEED_AXIS, DATA_AXIS))


def loop_mesh(
    seeds: int, data_shards: int = 1, devices: Sequence[jax.Device] | None = None
) -> Mesh | None:
    """The mesh a loop of ``seeds`` agents whose replay samples in ``data_shards`` env groups
    spreads over on ``devices`` (default: the local ones): each agent's data over the most
    devices that divide ``data_shards`` (:func:`data_mesh`), and the seeds over what is left
    (:func:`seed_mesh`); ``None`` on one device. The computation is that of ``data_shards``
    whatever the device count, so a run moves between machines unchanged."""
    devices = list(jax.local_devices() if devices is None else devices)
    data = _most_dividing(data_shards, len(devices))
    if data == 1:
        return seed_mesh(seeds, devices)
    return data_mesh(data, seeds, devices)


def _most_dividing(count: int, most: int) -> int:
    return max(k for k in range(1, max(most, 1) + 1) if count % k == 0)


def check_seed_mesh(mesh: Mesh, seeds: int) -> NamedSharding:
    """The sharding of a ``[seeds, ...]`` leaf on a ``SEED_AXIS`` mesh, or ``ValueError``
    naming why the mesh cannot hold the seeds."""
    if not isinstance(mesh, Mesh):
        raise ValueError(f"mesh must be a jax.sharding.Mesh, got {type(mesh).__name__}")
    if mesh.axis_names != (SEED_AXIS,):
        raise ValueError(f"mesh must have the one axis {SEED_AXIS!r}, got {mesh.axis_names}")
    _check_seeds(mesh.size, seeds)
    return NamedSharding(mesh, PartitionSpec(SEED_AXIS))


def _check_seeds(devices: int, seeds: int) -> None:
    if seeds < 2:
        raise ValueError(f"a seed mesh spreads the [seeds] axis: it needs seeds > 1, got {seeds}")
    if seeds % devices:
        raise ValueError(
            f"{seeds} seed(s) do not split over the mesh's {devices} devices; use a multiple "
            f"of {devices} seeds or a mesh of a divisor of {seeds} devices (seed_mesh)"
        )


def check_mesh(mesh: Mesh, seeds: int, num_envs: int, data_shards: int) -> None:
    """``ValueError`` naming why ``mesh`` cannot hold a loop of ``seeds`` agents of
    ``num_envs`` envs whose replay samples in ``data_shards`` groups (module docstring)."""
    if not isinstance(mesh, Mesh):
        raise ValueError(f"mesh must be a jax.sharding.Mesh, got {type(mesh).__name__}")
    if mesh.axis_names not in _AXES:
        raise ValueError(
            f"mesh axes must be one of {', '.join(map(str, _AXES))}, got {mesh.axis_names}"
        )
    if SEED_AXIS in mesh.axis_names:
        _check_seeds(mesh.shape[SEED_AXIS], seeds)
    if DATA_AXIS in mesh.axis_names:
        n = mesh.shape[DATA_AXIS]
        if data_shards % n:
            raise ValueError(
                f"the mesh splits the data over {n} devices but LoopConfig.data_shards is "
                f"{data_shards}: the replay must sample in a multiple of {n} env groups "
                f"(set data_shards={n})"
            )
        if num_envs % n:
            raise ValueError(f"{num_envs} envs do not split over the mesh's {n} data devices")


def seed_sharding(mesh: Mesh, seeds: int) -> NamedSharding:
    """The sharding of a ``[seeds, ...]`` leaf (``seeds > 1``; else a per-agent one, e.g. the
    loop's metrics) on ``mesh``: split by seed where it has ``SEED_AXIS``, else replicated."""
    split = seeds > 1 and SEED_AXIS in mesh.axis_names
    return NamedSharding(mesh, PartitionSpec(SEED_AXIS) if split else PartitionSpec())


def state_sharding(mesh: Mesh, state: Any, seeds: int, num_envs: int) -> Any:
    """The ``NamedSharding`` of every leaf of a loop state (or its ``jax.eval_shape``) on
    ``mesh``: the seed axis (``seeds > 1``) on ``SEED_AXIS`` where the mesh has it, the env
    axis of the env-batched fields and of the replay's data on ``DATA_AXIS`` where it has
    that, every other axis replicated."""
    seed = (SEED_AXIS if SEED_AXIS in mesh.axis_names else None,) if seeds > 1 else ()
    data = DATA_AXIS if DATA_AXIS in mesh.axis_names else None

    def leaf(batched: bool):
        def spec(x) -> NamedSharding:
            lead = len(seed)
            env = batched and x.ndim > lead and x.shape[lead] == num_envs
            return NamedSharding(mesh, PartitionSpec(*seed, *((data,) if env else ())))

        return spec

    fields = {name: jax.tree.map(leaf(True), getattr(state, name)) for name in _ENV_FIELDS}
    rest = state.replace(**{name: None for name in _ENV_FIELDS}, replay=None)
    replay = state.replay.replace(
        data=jax.tree.map(leaf(True), state.replay.data),
        write=leaf(False)(state.replay.write),
        filled=leaf(False)(state.replay.filled),
    )
    return jax.tree.map(leaf(False), rest).replace(**fields, replay=replay)


__all__ = [
    "DATA_AXIS",
    "SEED_AXIS",
    "check_mesh",
    "check_seed_mesh",
    "data_mesh",
    "loop_mesh",
    "seed_mesh",
    "seed_sharding",
    "state_sharding",
]
