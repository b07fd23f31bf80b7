"""Checkpoints of a whole training state (any pytree of arrays) with orbax-checkpoint.

``Checkpoints(directory, keep=3)`` keeps the last ``keep`` states, each saved atomically under
``directory/<step>`` (orbax writes to a temporary directory and renames it when complete, so a
run killed mid-save leaves the previous checkpoint intact). ``save(step, state, config)``
stores the state and a JSON description of the run's configuration; ``restore(like)``
returns the latest state shaped like ``like`` (a state or ``jax.eval_shape`` of one).

PRNG key arrays (``jax.random.key``) are stored as their raw ``uint32`` data and re-wrapped on
restore. Each array's CRC-32 is stored beside it and checked on restore, so damage that the
storage layer does not notice (a flipped byte in an uncompressed chunk) cannot come back as a
silently different state. Errors are explicit: a missing directory or one without checkpoints,
a checkpoint whose tree does not match ``like``, and a configuration that differs from the saved
one (naming the fields that differ) each raise ``CheckpointError``; a checkpoint that cannot be
read (a file missing, truncated or corrupted) raises its subclass ``DamagedCheckpointError``,
naming the checkpoint, the part that failed and the other checkpoints there.
"""

from __future__ import annotations

import json
import pathlib
import zlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

__all__ = ["CheckpointError", "Checkpoints", "DamagedCheckpointError", "config_diff"]


class CheckpointError(ValueError):
    """A checkpoint cannot be used: missing, damaged, or from another configuration."""


class DamagedCheckpointError(CheckpointError):
    """A checkpoint's files cannot be read back: one is missing, truncated or corrupted.

    ``step`` is the checkpoint, ``others`` the other steps in its directory."""

    def __init__(self, message: str, step: int, others: list[int]) -> None:
        super().__init__(message)
        self.step = step
        self.others = others


def _reason(err: BaseException) -> str:
    """One line of an exception from the storage layer (orbax, TensorStore, zstd)."""
    lines = [x.strip() for x in str(err).splitlines() if x.strip()]
    text = lines[0] if lines else ""
    text = text if len(text) <= 160 else text[:157] + "..."
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def _crc(x: Any) -> int:
    return zlib.crc32(np.ascontiguousarray(np.asarray(x)).view(np.uint8).reshape(-1).data)


def _is_key(x: Any) -> bool:
    return hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def _unkey(tree: Any) -> Any:
    return jax.tree.map(lambda x: jax.random.key_data(x) if _is_key(x) else x, tree)


def _rekey(template: Any, tree: Any) -> Any:
    def one(t, x):
        if not _is_key(t):
            return x
        impl = getattr(t.dtype, "_impl", None)  # the key's PRNG implementation (threefry...)
        return (
            jax.random.wrap_key_data(x) if impl is None else jax.random.wrap_key_data(x, impl=impl)
        )

    return jax.tree.map(one, template, tree)


def _abstract(like: Any) -> Any:
    """Shapes and dtypes of ``like`` (keys as their data), with the shardings its leaves have:
    orbax then restores each array onto them, whatever the device count at saving."""

    def one(x):
        sharding = getattr(x, "sharding", None)
        if _is_key(x):
            data = jax.eval_shape(jax.random.key_data, x)
            return jax.ShapeDtypeStruct(data.shape, data.dtype, sharding=sharding)
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)

    return jax.tree.map(one, like)


# orbax cannot store zero-size arrays (mjx.Data has several), so the state is saved as a flat
# dict of its non-empty leaves in tree order; empty leaves are rebuilt from ``like``.
def _flat(tree: Any) -> dict:
    leaves = jax.tree.leaves(tree)
    return {f"leaf{i:05d}": x for i, x in enumerate(leaves) if x.size}


def _layout(flat: dict) -> dict:
    return {k: [list(x.shape), str(x.dtype)] for k, x in flat.items()}


def _unflat(like: Any, flat: dict) -> Any:
    leaves, treedef = jax.tree.flatten(like)
    out = [flat.get(f"leaf{i:05d}") for i in range(len(leaves))]
    out = [
        jnp.zeros(t.shape, t.dtype) if x is None else x for t, x in zip(leaves, out, strict=True)
    ]
    return jax.tree.unflatten(treedef, out)


def config_diff(saved: dict, current: dict) -> list[str]:
    """``"field: saved -> current"`` for every top-level field that differs."""
    keys = sorted(set(saved) | set(current))
    missing = "<absent>"
    return [
        f"{k}: {saved.get(k, missing)!r} -> {current.get(k, missing)!r}"
        for k in keys
        if saved.get(k, missing) != current.get(k, missing)
    ]


class Checkpoints:
    """The last ``keep`` checkpoints of one run in ``directory`` (see the module docstring)."""

    def __init__(self, directory: str | pathlib.Path, keep: int = 3, create: bool = True) -> None:
        if keep < 1:
            raise ValueError(f"keep must be >= 1, got {keep}")
        self.directory = pathlib.Path(directory).absolute()
        if not create and not self.directory.is_dir():
            raise CheckpointError(f"checkpoint directory {self.directory} does not exist")
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=create, enable_async_checkpointing=False
        )
        self._manager = ocp.CheckpointManager(self.directory, options=options)

    @property
    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def save(self, step: int, state: Any, config: dict, meta: dict | None = None) -> None:
        """Saves ``state`` and ``config`` (JSON-serialisable) as checkpoint ``step``, with
        ``meta`` (JSON, not compared on restore: what the caller needs to know to restore);
        blocks until written, so the caller may donate ``state`` afterwards."""
        flat = jax.device_get(_flat(_unkey(state)))
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(flat),
            config=ocp.args.JsonSave(config),
            layout=ocp.args.JsonSave(_layout(flat)),
            meta=ocp.args.JsonSave(meta or {}),
            checksums=ocp.args.JsonSave({k: _crc(x) for k, x in flat.items()}),
        )
        self._manager.save(step, args=args, force=True)
        self._manager.wait_until_finished()

    def config(self, step: int | None = None) -> dict:
        return self._metadata(self._step(step))[0]

    @property
    def steps(self) -> list[int]:
        """The steps of the checkpoints in the directory, oldest first."""
        return sorted(self._manager.all_steps())

    def path(self, step: int) -> pathlib.Path:
        return self.directory / str(step)

    def reload(self) -> None:
        """Reads the directory's steps again (after a checkpoint was moved away)."""
        self._manager.reload()

    def _damaged(self, step: int, what: str) -> DamagedCheckpointError:
        """The error for checkpoint ``step``, ``what`` saying how it is damaged."""
        others = [s for s in self.steps if s != step]
        return DamagedCheckpointError(
            f"checkpoint {self.path(step)} is damaged: {what}; other checkpoints there: "
            f"{others or 'none'}",
            step,
            others,
        )

    def _read(self, step: int, what: str, **items: Any) -> dict:
        """Orbax's restore of ``items`` of checkpoint ``step``; any failure to read them is a
        :class:`DamagedCheckpointError` naming ``what`` was being read."""
        missing = [k for k in items if not (self.path(step) / k).is_dir()]
        try:
            if missing:
                raise FileNotFoundError(f"its folder {missing[0]}/ is missing")
            return self._manager.restore(step, args=ocp.args.Composite(**items))
        except Exception as err:  # orbax, TensorStore and zstd raise many types; all are damage
            raise self._damaged(step, f"its {what} cannot be read ({_reason(err)})") from err

    def meta(self, step: int | None = None) -> dict:
        """The ``meta`` saved with checkpoint ``step`` (default: the latest; ``{}`` if none)."""
        step = self._step(step)
        if not (self.path(step) / "meta").exists():
            return {}
        return dict(self._read(step, "meta", meta=ocp.args.JsonRestore())["meta"])

    def _metadata(self, step: int) -> tuple[dict, dict]:
        """The saved configuration and array layout of checkpoint ``step`` (one read)."""
        args = dict(config=ocp.args.JsonRestore(), layout=ocp.args.JsonRestore())
        restored = self._read(step, "configuration and layout", **args)
        return dict(restored["config"]), dict(restored["layout"])

    def restore(self, like: Any, config: dict | None = None, step: int | None = None) -> Any:
        """The state of checkpoint ``step`` (default: the latest), shaped like ``like``.

        If ``config`` is given it must equal the saved configuration. Raises
        :class:`DamagedCheckpointError` if the checkpoint cannot be read back intact."""
        step = self._step(step)
        saved_config, saved = self._metadata(step)
        if config is not None:
            diff = config_diff(saved_config, json.loads(json.dumps(config)))
            if diff:
                raise CheckpointError(
                    f"checkpoint {self.path(step)} was written with another configuration; "
                    "differing fields (saved -> now): " + "; ".join(diff)
                )
        abstract = _abstract(like)
        want = _layout(_flat(abstract))
        if saved != want:
            differ = sorted(k for k in set(saved) | set(want) if saved.get(k) != want.get(k))
            raise CheckpointError(
                f"checkpoint {self.path(step)} cannot be restored into this state: "
                f"{len(saved)} stored arrays against {len(want)} expected, {len(differ)} differ "
                f"in shape or dtype (first: {differ[0]} stored {saved.get(differ[0])}, "
                f"expected {want.get(differ[0])})"
            )
        items = dict(state=ocp.args.StandardRestore(_flat(abstract)))
        if (self.path(step) / "checksums").exists():  # absent in checkpoints saved before checksums
            items["checksums"] = ocp.args.JsonRestore()
        restored = self._read(step, "arrays", **items)
        flat = restored["state"]
        bad = [k for k, c in (restored.get("checksums") or {}).items() if _crc(flat[k]) != c]
        if bad:
            raise self._damaged(
                step,
                f"{len(bad)} of its {len(flat)} arrays read back with other contents than were "
                f"saved (first: {bad[0]}, CRC-32 mismatch)",
            )
        return _rekey(like, _unflat(abstract, flat))

    def _step(self, step: int | None) -> int:
        if step is None:
            step = self.latest_step
            if step is None:
                raise CheckpointError(f"no checkpoint in {self.directory}")
        elif step not in self._manager.all_steps():
            raise CheckpointError(f"no checkpoint {step} in {self.directory} (has {self.steps})")
        return step

    def close(self) -> None:
        self._manager.close()
