"""Seeds across devices: the ``[seeds]`` axis of a vmapped loop state on a one-axis mesh.

The seeds of :class:`delayjax.training.Loop` are independent agents, so placing the seed axis of
every leaf (parameters, optimiser, replay, environments, keys, metrics) on a mesh axis lets XLA
partition the vmapped program with no traffic between devices: each device runs its seeds.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

#: The mesh axis the seed axis is laid on.
SEED_AXIS = "seeds"


def seed_mesh(seeds: int, devices: Sequence[jax.Device] | None = None) -> Mesh | None:
    """A one-axis mesh (``SEED_AXIS``) over the most of ``devices`` (default: the local ones)
    whose number divides ``seeds``; ``None`` where that is one device (nothing to spread)."""
    devices = list(jax.local_devices() if devices is None else devices)
    n = max(k for k in range(1, len(devices) + 1) if seeds % k == 0)
    if n == 1:
        return None
    return Mesh(np.asarray(devices[:n]), (SEED_AXIS,))


def check_seed_mesh(mesh: Mesh, seeds: int) -> NamedSharding:
    """The sharding of a ``[seeds, ...]`` leaf on ``mesh``, or ``ValueError`` naming why the
    mesh cannot hold the seeds."""
    if not isinstance(mesh, Mesh):
        raise ValueError(f"mesh must be a jax.sharding.Mesh, got {type(mesh).__name__}")
    if mesh.axis_names != (SEED_AXIS,):
        raise ValueError(f"mesh must have the one axis {SEED_AXIS!r}, got {mesh.axis_names}")
    if seeds < 2:
        raise ValueError(f"a seed mesh spreads the [seeds] axis: it needs seeds > 1, got {seeds}")
    if seeds % mesh.size:
        raise ValueError(
            f"{seeds} seed(s) do not split over the mesh's {mesh.size} devices; use a multiple "
            f"of {mesh.size} seeds or a mesh of a divisor of {seeds} devices (seed_mesh)"
        )
    return NamedSharding(mesh, PartitionSpec(SEED_AXIS))


__all__ = ["SEED_AXIS", "check_seed_mesh", "seed_mesh"]
