"""XLA's cost model of the jitted functions that matter, beside the H100's peaks (issue 25, step 1).

Each case is lowered and compiled on the present backend (the CPU here) with the H100
benchmarks' shapes, from ``jax.ShapeDtypeStruct`` inputs (nothing big is allocated), and
records XLA's ``cost_analysis()`` (flops, transcendentals, bytes accessed) and
``memory_analysis()`` (argument, output, temp bytes). XLA counts a ``while`` body once whatever
its trip count, so ``hlo_cost.program_cost`` re-counts every loop with a known trip count
(``known_trip_count`` in the compiled HLO, which every ``lax.scan`` gets) from XLA's own cost of
the body alone. The floor of a case on an H100 SXM is ``max(flops / peak, bytes / bandwidth)``.

Run: ``python benchmarks/cost_model.py [--out benchmarks/results/cost-model.md] [--cases A B]``
(case names, or prefixes such as ``update`` or ``tree``; ``--list`` prints them).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import platform
import subprocess
import time
from collections.abc import Callable, Mapping
from typing import Any

import jax
from hlo_cost import LoopCost, ProgramCost, program_cost

#: NVIDIA H100 SXM datasheet: dense bfloat16 tensor cores, float32 without tensor cores, HBM3.
PEAK_BF16 = 989e12
PEAK_F32 = 67e12
HBM_BYTES_PER_S = 3.35e12


def _largest(cost: ProgramCost, n: int) -> list[LoopCost]:
    """The ``n`` loops with the most bytes, ops or flops, and every unknown-trip one."""
    keep = {id(w) for w in cost.loops if w.trip is None}
    moved = lambda w: w.total["bytes accessed"] - w.inplace_overcount  # noqa: E731
    for key in (moved, lambda w: w.ops, lambda w: w.total["flops"]):
        keep |= {id(w) for w in sorted(cost.loops, key=key, reverse=True)[:n]}
    return [w for w in cost.loops if id(w) in keep]


def floor_seconds(flops: float, nbytes: float, peak: float) -> tuple[float, str]:
    """The roofline floor ``max(flops / peak, bytes / HBM bandwidth)`` and its bound."""
    compute, memory = flops / peak, nbytes / HBM_BYTES_PER_S
    return (compute, "compute") if compute >= memory else (memory, "memory")


@dataclasses.dataclass(frozen=True)
class Case:
    """A function to compile, its abstract arguments, the peak to judge it by, and notes."""

    name: str
    build: Callable[[], tuple[Callable, tuple[Any, ...]]]
    peak: float
    measured_s: float | None = None
    note: str = ""


def measure(case: Case, hlo_dir: str | None = None) -> dict[str, Any]:
    """Lower, compile and analyse one case (its optimised HLO text saved in ``hlo_dir`` if
    given); a row of the table. The floor takes the bytes with updates in place."""
    t0 = time.perf_counter()
    fn, args = case.build()
    lowered = jax.jit(fn).lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    flat = compiled.cost_analysis()
    flat = flat[0] if isinstance(flat, list | tuple) else flat
    text = compiled.as_text()
    if hlo_dir:
        with open(f"{hlo_dir}/{case.name}.hlo.txt", "w") as f:
            f.write(text)
    cost = program_cost(text, flat)
    mem = compiled.memory_analysis()
    inplace = cost.total["bytes accessed"] - cost.inplace_overcount
    floor, bound = floor_seconds(cost.total["flops"], inplace, case.peak)
    return dict(
        case=case.name,
        peak=case.peak,
        flops=cost.total["flops"],
        flat_flops=cost.xla["flops"],
        matmul_flops=cost.matmul_flops,
        transcendentals=cost.total["transcendentals"],
        bytes=cost.total["bytes accessed"],
        bytes_inplace=inplace,
        flat_bytes=cost.xla["bytes accessed"],
        ops=cost.ops,
        rng_ops=sum(w.ops for w in cost.loops if w.rng),
        known_loops=sum(w.trip is not None for w in cost.loops),
        unknown_loops=sum(w.trip is None for w in cost.loops),
        loop_detail=[dataclasses.asdict(w) for w in _largest(cost, 12)],
        argument_bytes=mem.argument_size_in_bytes,
        output_bytes=mem.output_size_in_bytes,
        temp_bytes=mem.temp_size_in_bytes,
        alias_bytes=mem.alias_size_in_bytes,
        floor_s=floor,
        bound=bound,
        measured_s=case.measured_s,
        ratio=case.measured_s / floor if case.measured_s else None,
        lower_s=t1 - t0,
        compile_s=t2 - t1,
        note=case.note,
    )


def _fmt(x: float | None, scale: float = 1.0, digits: int = 3) -> str:
    return "-" if x is None else f"{x / scale:.{digits}g}"


#: The line after which a results file keeps its hand-written text when it is regenerated.
MARKER = "<!-- end of generated tables: text below is kept when the script rewrites the file -->"


def render(rows: list[dict[str, Any]], header: Mapping[str, str], top: int = 4) -> str:
    """The markdown tables of ``rows`` (cases, then each case's ``top`` loops by bytes)."""
    out = ["# Cost model: XLA's cost analysis against the H100's peaks", ""]
    out += [f"- {k}: {v}" for k, v in header.items()] + [""]
    out += [
        "| case | GFLOP | matmul % | GB (XLA) | GB in place | k ops (RNG loops) | loops "
        "| arg / out / temp MB | peak TF/s | floor ms | bound | measured ms | measured / floor "
        "| compile s |",
        "|---|---:|---:|---:|---:|---:|---|---|---:|---:|---|---:|---:|---:|",
    ]
    for r in rows:
        if "error" in r:
            out.append(f"| {r['case']} | failed: {r['error']} |" + " |" * 12)
            continue
        mem = "/".join(_fmt(r[k], 1e6, 4) for k in ("argument_bytes", "output_bytes", "temp_bytes"))
        loops = f"{r['known_loops']}" + (f" + {r['unknown_loops']}?" if r["unknown_loops"] else "")
        out.append(
            f"| {r['case']} | {_fmt(r['flops'], 1e9)} | {100 * r['matmul_flops'] / r['flops']:.0f} "
            f"| {_fmt(r['bytes'], 1e9)} | {_fmt(r['bytes_inplace'], 1e9)} "
            f"| {_fmt(r['ops'], 1e3)} ({_fmt(r['rng_ops'], 1e3, 2)}) "
            f"| {loops} | {mem} "
            f"| {r['peak'] / 1e12:.0f} | {_fmt(r['floor_s'], 1e-3)} | {r['bound']} "
            f"| {_fmt(r['measured_s'], 1e-3)} | {_fmt(r['ratio'])} "
            f"| {r['lower_s'] + r['compile_s']:.0f} |"
        )
    out += [
        "",
        f"Loops (the {top} with the most bytes per case; `?`: unknown trip count, counted once; "
        "bytes in place, nested loops included):",
        "",
        "| case | traced at | trip x runs | ops / iter | MB / iter | % bytes | % ops | % flops |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        moved = lambda w: w["total"]["bytes accessed"] - w["inplace_overcount"]  # noqa: E731
        for w in sorted(r.get("loop_detail", []), key=moved, reverse=True)[:top]:
            n = w["runs"] * (w["trip"] or 1)
            out.append(
                f"| {r['case']} | `{w['where']}` | {w['trip'] or '?'} x {w['runs']:g} "
                f"| {w['body_ops']} | {_fmt(moved(w) / n, 1e6)} "
                f"| {100 * moved(w) / r['bytes_inplace']:.0f} | {100 * w['ops'] / r['ops']:.0f} "
                f"| {100 * w['total']['flops'] / max(r['flops'], 1.0):.0f} |"
            )
    return "\n".join(out) + "\n"


def _commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True)
        return out.stdout.decode().strip() or "unknown"
    except OSError:
        return "unknown"


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            names = [ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")]
        return f"{names[0]} ({len(names)} cores)" if names else platform.processor()
    except OSError:
        return platform.processor()


def _header(rows: list[dict[str, Any]], command: str) -> dict[str, str]:
    def seen(key: str) -> str:
        return ", ".join(sorted({str(r[key]) for r in rows if key in r})) or "-"

    dates = sorted(r["date"] for r in rows if "date" in r)
    return {
        "command": command,
        "commit": seen("commit"),
        "backend": seen("backend"),
        "date": f"{dates[0]} to {dates[-1]}" if dates else "-",
        "peaks": "NVIDIA H100 SXM datasheet: 989 TFLOP/s bf16 dense (tensor cores), 67 TFLOP/s "
        "fp32 (no tensor cores), 3.35 TB/s HBM3; the column `peak` says which a case used",
    }


def write_table(path: str, table: str) -> None:
    """Write ``table`` to ``path``, keeping the text after ``MARKER`` in the old file."""
    try:
        with open(path) as f:
            old = f.read()
    except FileNotFoundError:
        old = ""
    kept = old.split(MARKER, 1)[1] if MARKER in old else "\n"
    with open(path, "w") as f:
        f.write(table + "\n" + MARKER + kept)


def main(argv: list[str] | None = None) -> int:
    """Compile the chosen cases (or read rows back), print the tables, optionally write them."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", help="markdown file for the tables (text after MARKER is kept)")
    p.add_argument("--jsonl", help="append one JSON row per compiled case to this file")
    p.add_argument("--rows", help="render these JSONL rows instead of compiling")
    p.add_argument("--cases", nargs="*", default=None, help="case names or prefixes")
    p.add_argument("--list", action="store_true", help="print the case names and exit")
    p.add_argument("--hlo-dir", help="save each case's optimised HLO text in this folder")
    a = p.parse_args(argv)
    from cost_model_cases import CASES  # beside this script, on sys.path when it runs

    if a.list:
        print("\n".join(c.name for c in CASES))
        return 0
    wanted = lambda name: a.cases is None or any(name.startswith(s) for s in a.cases)  # noqa: E731
    rows = []
    if a.rows:
        with open(a.rows) as f:
            rows = [r for ln in f if ln.strip() and wanted((r := json.loads(ln))["case"])]
    for case in [] if a.rows else [c for c in CASES if wanted(c.name)]:
        try:
            row = measure(case, a.hlo_dir)
        except Exception as e:  # a case that fails to build or compile is reported, not fatal
            row = dict(case=case.name, error=f"{type(e).__name__}: {str(e)[:200]}")
        row.update(
            commit=_commit(),
            backend=f"{jax.default_backend()} ({_cpu_name()}), jax {jax.__version__}",
            date=datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        )
        rows.append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "loop_detail"}), flush=True)
        if a.jsonl:
            with open(a.jsonl, "a") as f:
                f.write(json.dumps(row) + "\n")
    command = "python benchmarks/cost_model.py" + (f" --out {a.out}" if a.out else "")
    command += f" --cases {' '.join(a.cases)}" if a.cases else ""
    table = render(rows, _header(rows, command))
    print(table)
    if a.out:
        write_table(a.out, table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
