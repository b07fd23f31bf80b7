"""Benchmarks run on whatever JAX backend is present; results name it (see results/).

With ``DELAYJAX_BENCH_JSONL=path`` every finished benchmark is appended to ``path`` at once, one
JSON object per line in the shape of pytest-benchmark's JSON entries, so a run cut short by a
time limit (an accelerator lease) keeps what it measured; ``--benchmark-json`` is only written
at the end. The report scripts read both forms.
"""

from __future__ import annotations

import datetime
import json
import os

import jax
import pytest


@pytest.fixture(autouse=True)
def _stream_benchmark_result(request):
    path = os.environ.get("DELAYJAX_BENCH_JSONL")
    if not path or "benchmark" not in request.fixturenames:
        yield
        return
    bench = request.getfixturevalue("benchmark")
    yield
    if getattr(bench, "stats", None) is None:  # skipped, or not run
        return
    stats = bench.stats.stats
    row = {
        "fullname": request.node.nodeid,
        "name": request.node.name,
        "extra_info": dict(bench.extra_info),
        "stats": {k: getattr(stats, k) for k in ("min", "max", "mean", "median", "rounds")},
        "backend": jax.default_backend(),
        "device": str(jax.devices()[0].device_kind),
        "datetime": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")
