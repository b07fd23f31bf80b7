"""Reading the log directory of one ``experiments.train --logdir RUN_DIR`` run.

A run directory holds ``config.json`` (the run's flags under ``"flags"``; a flat dict of flags
is read too), ``metrics.jsonl`` (one JSON
object per report line: ``frames``, ``updates``, ``elapsed_s`` and per-seed metrics as lists of
length ``seeds``, any of them possibly absent or null on a row) and, once the run finished, an
empty ``done`` marker. Shapes: ``[N]`` rows having a key, ``[S]`` seeds.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import re

import numpy as np

from delayjax import delays, methods
from experiments import layout

#: Row order of the methods in tables, Table 1's (``delayjax.methods.NAMES``; unknown methods
#: come after, alphabetically).
METHOD_ORDER = methods.NAMES
#: Order of the execution models of one method and K (``exact`` is shown without a suffix).
MODEL_ORDER = ("exact", "paper", "collapsed")


@dataclasses.dataclass(frozen=True)
class Run:
    """One run directory: its flags (``config.json``) and the ``[N]`` rows of metrics.jsonl."""

    path: pathlib.Path
    config: dict
    rows: list[dict]

    @property
    def name(self) -> str:
        """The directory name."""
        return self.path.name


def _read_json(path: pathlib.Path) -> dict:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path} does not exist") from None
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: malformed JSON at line {err.lineno}: {err.msg}") from None
    if not isinstance(value, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(value).__name__}")
    return value


def _read_jsonl(path: pathlib.Path) -> list[dict]:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path} does not exist: the run has not reported yet") from None
    rows = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: line {lineno}: malformed JSON: {err.msg}") from None
        if not isinstance(row, dict):
            raise ValueError(
                f"{path}: line {lineno}: expected a JSON object, got {type(row).__name__}"
            )
        if "frames" not in row:
            raise ValueError(f"{path}: line {lineno}: row has no 'frames'")
        rows.append(row)
    return rows


def load_run(path: str | pathlib.Path) -> Run:
    """Reads ``config.json`` and ``metrics.jsonl`` of a run directory.

    Raises ``FileNotFoundError`` naming a missing file and ``ValueError`` naming the file (and the
    line number, for ``metrics.jsonl``) of malformed JSON.
    """
    path = pathlib.Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"{path} is not a run directory")
    config = _read_json(path / layout.CONFIG_FILE)
    flags = config.get("flags", config) if isinstance(config, dict) else config
    return Run(path, flags, _read_jsonl(path / layout.METRICS_FILE))


def is_finished(path: str | pathlib.Path) -> bool:
    """Whether the run directory has its ``done`` marker."""
    return layout.is_done(path)


def series(run: Run, key: str) -> tuple[np.ndarray, np.ndarray]:
    """``frames`` ``[N]`` int64 and ``values`` ``[N, S]`` float64 over the rows having ``key``
    (rows where it is absent or null are skipped). ``N`` may be 0 (then ``S`` is the config's
    ``seeds``, or 0)."""
    frames, values = [], []
    for row in run.rows:
        value = row.get(key)
        if value is None:
            continue
        frames.append(row["frames"])
        values.append(np.atleast_1d(np.asarray(value, np.float64)))
    if not values:
        seeds = int(run.config.get("seeds") or 0)
        return np.zeros(0, np.int64), np.zeros((0, seeds), np.float64)
    sizes = {v.shape for v in values}
    if len(sizes) > 1 or values[0].ndim != 1:
        raise ValueError(
            f"{run.path / 'metrics.jsonl'}: {key!r} has per-seed lists of shapes {sorted(sizes)}"
        )
    return np.asarray(frames, np.int64), np.stack(values)


def final(run: Run, key: str) -> np.ndarray:
    """``[S]``: ``key`` on the last row having it. ``KeyError`` if no row has it."""
    _, values = series(run, key)
    if not len(values):
        raise KeyError(f"no row of {run.path / 'metrics.jsonl'} has {key!r}")
    return values[-1]


def label(run: Run) -> str:
    """The method of a run as a table row: ``"dreamer"``, ``"expected K=2"``, with the
    execution model appended unless it is ``exact``: ``"expected K=2 (paper)"``."""
    method = run.config.get("method")
    if not method:
        raise ValueError(f"{run.path / 'config.json'} has no 'method'")
    merges = method in methods.NAMES and methods.get(method).merges
    text = f"{method} K={run.config['K']}" if merges else str(method)
    model = run.config.get("execution_model", "exact")
    return text if model in (None, "exact") else f"{text} ({model})"


def method_of(run: Run) -> methods.Method | None:
    """The record of a run's method (``delayjax.methods``), ``None`` for a name it lacks."""
    name = run.config.get("method")
    return methods.get(name) if name in methods.NAMES else None


def is_reference(run: Run) -> bool:
    """Whether a run is the undelayed reference (``oracle``), not a contender."""
    method = method_of(run)
    return method is not None and not method.delayed


def is_reference_label(row: str) -> bool:
    """Whether a table row (:func:`label`) is the undelayed reference's."""
    name = row.split(" ")[0]
    return name in methods.NAMES and not methods.get(name).delayed


def label_order(text: str) -> tuple:
    """Sort key of a :func:`label`: ``METHOD_ORDER``, then ``K``, then ``MODEL_ORDER``."""
    match = re.fullmatch(r"(\S+)(?: K=(\d+))?(?: \((.+)\))?", text)
    if match is None:
        return (len(METHOD_ORDER), text, 0, 0, "")
    method, k, model = match.groups()
    rank = METHOD_ORDER.index(method) if method in METHOD_ORDER else len(METHOD_ORDER)
    model = model or "exact"
    model_rank = MODEL_ORDER.index(model) if model in MODEL_ORDER else len(MODEL_ORDER)
    return (rank, method, int(k) if k else -1, model_rank, model)


def dmax(spec: str) -> int:
    """The largest delay of a delay spec (``delays.parse``'s forms: ``uniform:D`` and
    ``constant:D`` give ``D``, ``geometric:DMAX:P`` gives ``DMAX``, ``pmf:P0,...,PD`` gives
    ``D``). ``ValueError`` naming the spec otherwise."""
    return len(delays.parse(spec)) - 1


__all__ = [
    "Run",
    "dmax",
    "final",
    "is_finished",
    "label",
    "label_order",
    "load_run",
    "series",
]
