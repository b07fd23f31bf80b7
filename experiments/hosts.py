"""Where a grid's cells run: device slots on one host, and the hosts' share of the cells.

* ``--devices`` (:func:`device_slots`): the accelerators a host lends the grid, in slots of
  ``--devices-per-cell`` each. A cell runs with its slot as its only visible devices
  (``CUDA_VISIBLE_DEVICES``), one cell a slot at a time, so cells never
  share a card; a cell given several devices spreads its seeds (or its data,
  ``--data-parallel``) over them by the loop's mesh.
* ``--distributed`` (:func:`host_share`): several hosts run one grid. ``jax.distributed``
  (its coordinator, or a cluster's environment that JAX reads itself: SLURM, Open MPI, a TPU
  pod) gives each grid process its index among them, and host ``i`` of ``n`` runs the cells
  ``i, i + n, i + 2n, ...``. The cells are independent runs, so the hosts never talk again;
  with the grid's root on a shared filesystem the report reads them all, as from one host.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypeVar

T = TypeVar("T")


def device_slots(devices: str, per_cell: int = 1) -> list[str]:
    """The ``CUDA_VISIBLE_DEVICES`` value of each slot: ``devices`` is a count ``N`` (devices
    ``0..N-1``) or a comma list of device ids, split in order into slots of ``per_cell``.
    ``ValueError`` names what cannot be split."""
    text = devices.strip()
    try:
        ids = list(range(int(text))) if text.isdigit() else [int(d) for d in text.split(",")]
    except ValueError:
        raise ValueError(
            f"--devices must be a count (4) or a comma list of device ids (0,1,2,3), "
            f"got {devices!r}"
        ) from None
    if not ids or min(ids) < 0 or len(set(ids)) != len(ids):
        raise ValueError(f"--devices needs distinct device ids >= 0, got {devices!r}")
    if per_cell < 1 or len(ids) % per_cell:
        raise ValueError(
            f"--devices-per-cell {per_cell} must be >= 1 and divide the {len(ids)} devices"
        )
    slots = [ids[i : i + per_cell] for i in range(0, len(ids), per_cell)]
    return [",".join(map(str, slot)) for slot in slots]


def host_share(cells: Sequence[T], index: int, count: int) -> list[T]:
    """Host ``index`` of ``count``'s cells: every ``count``-th from its index."""
    if not 0 <= index < count:
        raise ValueError(f"host index {index} is not in 0..{count - 1}")
    return list(cells[index::count])


def distributed_host(
    coordinator: str | None, num_hosts: int | None, host_id: int | None
) -> tuple[int, int]:
    """``(index, count)`` of this grid process among the hosts, from
    ``jax.distributed.initialize`` (arguments left ``None`` are read from the cluster's
    environment). The grid process itself computes nothing, so its JAX keeps to the CPU and
    leaves the accelerators to the cells."""
    import jax

    jax.config.update("jax_platforms", "cpu")
    jax.distributed.initialize(
        coordinator_address=coordinator, num_processes=num_hosts, process_id=host_id
    )
    return jax.process_index(), jax.process_count()


__all__ = ["device_slots", "distributed_host", "host_share"]
