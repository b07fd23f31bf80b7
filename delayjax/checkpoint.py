"""Checkpoints of a whole training state (any pytree of arrays) with orbax-checkpoint.

``Checkpoints(directory, keep=3)`` keeps the last ``keep`` states, each saved atomically under
``directory/<step>`` (orbax writes to a temporary directory and renames it when complete, so a
run killed mid-save leaves the previous checkpoint intact). ``save(step, state, config)``
stores the state and a JSON description of the run's configuration; ``restore(like)``
returns the latest state shaped like ``like`` (a state or ``jax.eval_shape`` of one).

PRNG key arrays (``jax.random.key``) are stored as their raw ``uint32`` data and re-wrapped on
restore. Errors are explicit: a missing directory or one without checkpoints, a checkpoint whose
tree does not match ``like``, and a configuration that differs from the saved one (naming the
fields that differ) each raise ``CheckpointError``.
"""

from __future__ import annotations

import json
import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp

__all__ = ["CheckpointError", "Checkpoints", "config_diff"]


class CheckpointError(ValueError):
    """A checkpoint cannot be used: missing, corrupt, or from another configuration."""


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
    def one(x):
        if _is_key(x):
            data = jax.eval_shape(jax.random.key_data, x)
            return jax.ShapeDtypeStruct(data.shape, data.dtype)
        return jax.ShapeDtypeStruct(x.shape, x.dtype)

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
        flat = _flat(_unkey(state))
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(flat),
            config=ocp.args.JsonSave(config),
            layout=ocp.args.JsonSave(_layout(flat)),
            meta=ocp.args.JsonSave(meta or {}),
        )
        self._manager.save(step, args=args, force=True)
        self._manager.wait_until_finished()

    def config(self, step: int | None = None) -> dict:
        return self._metadata(self._step(step))[0]

    def meta(self, step: int | None = None) -> dict:
        """The ``meta`` saved with checkpoint ``step`` (default: the latest; ``{}`` if none)."""
        step = self._step(step)
        if not (self.directory / str(step) / "meta").exists():
            return {}
        args = ocp.args.Composite(meta=ocp.args.JsonRestore())
        try:
            return dict(self._manager.restore(step, args=args)["meta"])
        except (ValueError, KeyError, TypeError, FileNotFoundError) as err:
            raise CheckpointError(f"checkpoint {self.directory}/{step}: bad meta ({err})") from err

    def _metadata(self, step: int) -> tuple[dict, dict]:
        """The saved configuration and array layout of checkpoint ``step`` (one read)."""
        args = ocp.args.Composite(config=ocp.args.JsonRestore(), layout=ocp.args.JsonRestore())
        try:
            restored = self._manager.restore(step, args=args)
            return dict(restored["config"]), dict(restored["layout"])
        except (ValueError, KeyError, TypeError, FileNotFoundError) as err:
            raise CheckpointError(
                f"checkpoint {self.directory}/{step} is incomplete or corrupt ({err}); "
                f"the checkpoints there: {sorted(self._manager.all_steps())} (remove this one to "
                "resume from an earlier one)"
            ) from err

    def restore(self, like: Any, config: dict | None = None, step: int | None = None) -> Any:
        """The state of checkpoint ``step`` (default: the latest), shaped like ``like``.

        If ``config`` is given it must equal the saved configuration."""
        step = self._step(step)
        saved_config, saved = self._metadata(step)
        if config is not None:
            diff = config_diff(saved_config, json.loads(json.dumps(config)))
            if diff:
                raise CheckpointError(
                    f"checkpoint {self.directory}/{step} was written with another configuration; "
                    "differing fields (saved -> now): " + "; ".join(diff)
                )
        abstract = _abstract(like)
        want = _layout(_flat(abstract))
        if saved != want:
            differ = sorted(k for k in set(saved) | set(want) if saved.get(k) != want.get(k))
            raise CheckpointError(
                f"checkpoint {self.directory}/{step} cannot be restored into this state: "
                f"{len(saved)} stored arrays against {len(want)} expected, {len(differ)} differ "
                f"in shape or dtype (first: {differ[0]} stored {saved.get(differ[0])}, "
                f"expected {want.get(differ[0])})"
            )
        args = ocp.args.Composite(state=ocp.args.StandardRestore(_flat(abstract)))
        try:
            restored = self._manager.restore(step, args=args)
        except (ValueError, KeyError, FileNotFoundError) as err:
            raise CheckpointError(
                f"checkpoint {self.directory}/{step} cannot be restored into this state: {err}"
            ) from err
        return _rekey(like, _unflat(abstract, restored["state"]))

    def _step(self, step: int | None) -> int:
        if step is None:
            step = self.latest_step
            if step is None:
                raise CheckpointError(f"no checkpoint in {self.directory}")
        elif step not in self._manager.all_steps():
            have = sorted(self._manager.all_steps())
            raise CheckpointError(f"no checkpoint {step} in {self.directory} (has {have})")
        return step

    def close(self) -> None:
        self._manager.close()
