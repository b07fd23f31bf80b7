"""XLA's cost of an optimised HLO module with every loop counted as often as it runs.

XLA's ``cost_analysis()`` counts a ``while`` body once whatever its trip count. Here each loop
with a ``known_trip_count`` (every ``lax.scan`` gets one in the compiled HLO) is re-counted from
XLA's own cost of a module made of its body alone; loops without one count once. Also parsed
from the text: the flops of ``dot`` and ``convolution``, the number of executed top-level
instructions (about the kernels a GPU would launch), and where each loop was traced.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping

import jax

KEYS = ("flops", "transcendentals", "bytes accessed")
_COMPUTATION = re.compile(r"^(ENTRY )?%([\w.\-]+) \(")
_INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%([\w.\-]+) = ")
_CALLEE = re.compile(
    r"\b(calls|to_apply|body|condition|true_computation|false_computation|select|scatter"
    r"|branch_computations|called_computations)=(%[\w.\-]+|\{[^}]*\})"
)
_RNG = re.compile(r"jit\(_(threefry|uniform|gumbel|normal|randint|random_bits)")
_TRIP = re.compile(r'"known_trip_count":\{"n":"(\d+)"\}')
#: Bytes per element of the HLO types that are not 4 bytes wide.
_BYTES = {
    "pred": 1, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "f16": 2, "bf16": 2,
    "s64": 8, "u64": 8, "f64": 8,
}  # fmt: skip
#: Opcodes that launch no work of their own (``while``/``call``/``conditional`` are counted by
#: their bodies).
_FREE = {
    "parameter", "constant", "get-tuple-element", "tuple", "bitcast", "while", "call",
    "conditional", "after-all", "add-dependency", "opt-barrier", "partition-id", "replica-id",
}  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Instr:
    """One HLO instruction: name, result shape text, opcode, operand names, attribute text."""

    name: str
    shape: str
    opcode: str
    operands: tuple[str, ...]
    attrs: str


def _balanced(text: str, start: int) -> int:
    """The index just past the bracket group opening at ``text[start]``."""
    depth = 0
    for i in range(start, len(text)):
        depth += (text[i] in "({[") - (text[i] in ")}]")
        if depth == 0:
            return i + 1
    raise ValueError(f"unbalanced HLO text: {text[start : start + 80]!r}")


def parse_instruction(line: str) -> Instr | None:
    """The instruction on an HLO text ``line``, or ``None`` for other lines."""
    m = _INSTRUCTION.match(line)
    if not m:
        return None
    rest = line[m.end() :]
    cut = _balanced(rest, 0) if rest.startswith("(") else rest.index(" ")
    shape, rest = rest[:cut], rest[cut:].lstrip()
    opcode = rest[: rest.index("(")]
    close = _balanced(rest, len(opcode))
    operands = tuple(re.findall(r"%([\w.\-]+)", rest[len(opcode) : close]))
    return Instr(m.group(1), shape, opcode, operands, rest[close:])


def shape_elements(shape: str) -> list[tuple[str, int]]:
    """``(dtype, elements)`` of each array in an HLO shape text (a tuple gives several)."""
    return [
        (m.group(1), math.prod(int(d) for d in m.group(2).split(",") if d))
        for m in re.finditer(r"\b([a-z]+\d*)\[([\d,]*)\]", shape)
    ]


def shape_bytes(shape: str) -> int:
    """Bytes of an HLO shape text (4 per element for 32-bit and unknown types)."""
    return sum(n * _BYTES.get(dt, 4) for dt, n in shape_elements(shape))


def inplace_overcount(
    instr: Instr,
    instrs: Mapping[str, list[Instr]],
    shapes: Mapping[str, str],
    comps: Mapping[str, list[str]],
    preamble: str = "",
) -> float:
    """Bytes XLA's cost analysis counts for an update in place that the update never touches.

    A ``dynamic-update-slice`` or ``scatter`` (alone, or in a fusion whose output is its
    buffer, as a scan stacking its outputs makes) that XLA counts as writing more than its
    update (XLA:CPU converts a whole bfloat16 buffer to float32 and back around such an
    update) is taken to read and write the update only: ``2 x (written - update)`` too many.
    ``instrs``: each computation's instructions; ``shapes``: every instruction's shape.
    """
    if instr.opcode in ("dynamic-update-slice", "scatter"):
        inner = [instr]
    elif instr.opcode == "fusion":
        fused = dict(callees(instr.attrs)).get("calls")
        inner = [
            i for i in instrs.get(fused, []) if i.opcode in ("dynamic-update-slice", "scatter")
        ]
    else:
        return 0.0
    outputs = {n: dt for dt, n in shape_elements(instr.shape)}
    buffers, updates = 0, 0
    for i in inner:
        (_, buf), *_ = shape_elements(i.shape) or [("", -1)]
        if buf in outputs and len(i.operands) > 2:
            update = shapes.get(i.operands[1 if i.opcode == "dynamic-update-slice" else 2], "")
            per = _BYTES.get(outputs[buf], 4)
            buffers += buf * per
            updates += sum(n for _, n in shape_elements(update)) * per
    if not buffers:
        return 0.0
    cost = xla_cost(single_op_text(instr, shapes, comps, preamble), every_key=True)
    written = sum(v for k, v in cost.items() if k.startswith("bytes accessedout"))
    return 2.0 * max(min(written, buffers) - updates, 0.0)


def split_module(text: str) -> tuple[str, dict[str, list[str]], str]:
    """``(preamble, {computation: lines}, entry name)`` of an HLO module's text (in order)."""
    lines = text.splitlines()
    start = next(i for i, ln in enumerate(lines) if _COMPUTATION.match(ln))
    comps: dict[str, list[str]] = {}
    entry, current = "", None
    for ln in lines[start:]:
        m = _COMPUTATION.match(ln)
        if m:
            current = m.group(2)
            comps[current] = [ln]
            entry = current if m.group(1) else entry
        elif current is not None:
            comps[current].append(ln)
            current = None if ln == "}" else current
    return "\n".join(lines[1:start]), comps, entry


def callees(line: str) -> list[tuple[str, str]]:
    """``(attribute, computation)`` for each computation an instruction line calls."""
    return [(k, n) for k, v in _CALLEE.findall(line) for n in re.findall(r"%([\w.\-]+)", v)]


def submodule_text(preamble: str, comps: Mapping[str, list[str]], root: str) -> str:
    """An HLO module whose entry is computation ``root`` (with everything it calls)."""
    keep, todo = set(), [root]
    while todo:
        name = todo.pop()
        if name not in keep:
            keep.add(name)
            todo += [c for ln in comps[name][1:] for _, c in callees(ln)]
    out = [f"HloModule sub_{root.replace('.', '_')}", preamble]
    for name, lines in comps.items():
        if name in keep:
            head = lines[0].removeprefix("ENTRY ")
            out += [("ENTRY " if name == root else "") + head, *lines[1:]]
    return "\n".join(out) + "\n"


def xla_cost(text: str, every_key: bool = False) -> dict[str, float]:
    """XLA's cost analysis of an HLO module text (counted as the present backend counts it):
    ``KEYS``, or with ``every_key`` also the per-operand ``bytes accessed{i}{}`` and
    ``bytes accessedout{}`` entries."""
    from jax._src.lib import _jax  # the parser and cost analysis have no public entry point
    from jaxlib import _hlo

    module = _hlo.hlo_module_from_text(text)
    cost = _jax.hlo_module_cost_analysis(jax.devices()[0].client, module)
    if every_key:
        return {k: float(v) for k, v in cost.items()}
    return {k: float(cost.get(k, 0.0)) for k in KEYS}


def single_op_text(
    instr: Instr,
    shapes: Mapping[str, str],
    comps: Mapping[str, list[str]] | None = None,
    preamble: str = "",
) -> str:
    """An HLO module that runs ``instr`` alone on parameters of its operands' shapes (with the
    computations it calls, from ``comps``)."""
    params = [f"  p{k} = {shapes[o]} parameter({k})" for k, o in enumerate(instr.operands)]
    attrs = re.sub(r", (metadata|backend_config)=.*$", "", instr.attrs)
    args = ", ".join(f"p{k}" for k in range(len(instr.operands)))
    root = f"  ROOT r = {instr.shape} {instr.opcode}({args}){attrs}"
    called = [c for _, c in callees(instr.attrs)]
    body = submodule_text(preamble, comps, called[0]).split("\n", 1)[1] if called and comps else ""
    body = body.replace("ENTRY ", "", 1)
    return "\n".join(["HloModule one_op", body, "ENTRY e {", *params, root, "}", ""])


def matmul_flops(instr: Instr, shapes: Mapping[str, str]) -> float:
    """XLA's flops of a ``dot`` or ``convolution`` alone (padding and dilation discounted as
    XLA does), else 0."""
    if instr.opcode not in ("dot", "convolution"):
        return 0.0
    return xla_cost(single_op_text(instr, shapes))["flops"]


def frame_locations(preamble: str, root: str = "delayjax/") -> dict[int, str]:
    """``{stack frame id: 'file:line function'}`` from an HLO module's preamble tables; files
    are shortened to the part from ``root`` on (else their base name)."""
    tables: dict[str, dict[int, str]] = {}
    current = ""
    for ln in preamble.splitlines():
        if re.fullmatch(r"[A-Za-z]+", ln.strip()):
            current = ln.strip()
            tables[current] = {}
        elif current and (m := re.match(r"(\d+) (.*)$", ln)):
            tables[current][int(m.group(1))] = m.group(2)
    files, funcs = tables.get("FileNames", {}), tables.get("FunctionNames", {})
    locs = {}
    for i, text in tables.get("FileLocations", {}).items():
        f = dict(re.findall(r"(\w+)=(\d+)", text))
        path = files.get(int(f.get("file_name_id", 0)), '""').strip('"')
        path = root + path.split(root, 1)[1] if root in path else path.rsplit("/", 1)[-1]
        func = funcs.get(int(f.get("function_name_id", 0)), '""').strip('"')
        locs[i] = f"{path}:{f.get('line', '?')} {func}"
    frames = {}
    for i, text in tables.get("StackFrames", {}).items():
        m = re.search(r"file_location_id=(\d+)", text)
        frames[i] = locs.get(int(m.group(1)), "?") if m else "?"
    return frames


@dataclasses.dataclass(frozen=True)
class LoopCost:
    """One ``while`` loop: where it was traced, trip count (``None``: unknown), how often the
    loop itself runs, one iteration's flat cost (nested loops once) and top-level op count,
    and its whole share (``trip x runs`` iterations, nested loops re-counted) with the part of
    its bytes that updates in place do not move (:func:`inplace_overcount`). ``rng``: a
    threefry loop (JAX lowers threefry to a 5-round loop on the CPU only, unrolled on GPUs)."""

    where: str
    trip: int | None
    runs: float
    body: dict[str, float]
    body_ops: int
    ops: float
    total: dict[str, float]
    inplace_overcount: float
    rng: bool = False


@dataclasses.dataclass(frozen=True)
class ProgramCost:
    """A compiled program's cost, every loop with a known trip count counted that many times.

    ``xla``: XLA's flat ``cost_analysis`` (loop bodies once). ``total``: the same keys with the
    loops re-counted (an unknown trip count counts once). ``matmul_flops``: the part in ``dot``
    and ``convolution`` (XLA's cost of each alone, times its executions). ``ops``: executed
    non-trivial top-level instructions (kernels, roughly: a latency proxy). ``loops``: every
    loop.
    ``inplace_overcount``: the bytes of ``total`` that updates in place do not move
    (:func:`inplace_overcount`, executed counts).
    """

    xla: dict[str, float]
    total: dict[str, float]
    matmul_flops: float
    ops: float
    loops: tuple[LoopCost, ...]
    inplace_overcount: float = 0.0


def program_cost(hlo_text: str, flat: Mapping[str, float] | None = None) -> ProgramCost:
    """The loop-corrected cost of an optimised HLO module (``compiled.as_text()``).

    A computation ``c``'s true cost is ``T(c) = C(c) + sum_w [n_w T(body_w) - C(body_w)
    + (n_w + 1) T(cond_w) - C(cond_w)]`` over the loops ``w`` it runs, ``C`` being XLA's flat
    cost of a module whose entry is that computation. ``flat`` (``compiled.cost_analysis()``)
    replaces ``C(entry)`` when given.
    """
    preamble, comps, entry = split_module(hlo_text)
    instrs = {
        n: [i for ln in lines[1:] if (i := parse_instruction(ln))] for n, lines in comps.items()
    }
    every = {i.name: i.shape for body in instrs.values() for i in body}
    flat_cache: dict[str, dict[str, float]] = {}

    def flat_cost(name: str) -> dict[str, float]:
        if name not in flat_cache:
            flat_cache[name] = (
                {k: float(flat.get(k, 0.0)) for k in KEYS}
                if flat is not None and name == entry
                else xla_cost(submodule_text(preamble, comps, name))
            )
        return flat_cache[name]

    def loops(name: str) -> list[tuple[Instr, str, str, int | None]]:
        """``(while, body, cond, trip)`` of the loops run by ``name`` or code it calls."""
        found = []
        for i in instrs[name]:
            if i.opcode == "while":
                c, trip = dict(callees(i.attrs)), _TRIP.search(i.attrs)
                found.append((i, c["body"], c["condition"], int(trip.group(1)) if trip else None))
            elif i.opcode in ("call", "conditional"):
                found += [w for _, callee in callees(i.attrs) for w in loops(callee)]
        return found

    memo: dict[str, dict[str, float]] = {}

    def true_cost(name: str) -> dict[str, float]:
        if name not in memo:
            cost = dict(flat_cost(name))
            for _, body, cond, trip in loops(name):
                if trip is not None:
                    tb, tc, cb, cc = (
                        true_cost(body),
                        true_cost(cond),
                        flat_cost(body),
                        flat_cost(cond),
                    )
                    for k in KEYS:
                        cost[k] += trip * tb[k] - cb[k] + (trip + 1) * tc[k] - cc[k]
            memo[name] = cost
        return memo[name]

    total = true_cost(entry)
    # Execution counts of every computation (callers follow their callees in HLO text).
    runs: dict[str, float] = {entry: 1.0}
    top: set[str] = {entry}
    for name in reversed(list(comps)):
        for i in instrs[name]:
            trip = _TRIP.search(i.attrs)
            n = int(trip.group(1)) if trip else 1
            for key, callee in callees(i.attrs):
                factor = {"body": n, "condition": n + 1}.get(key, 1)
                runs[callee] = runs.get(callee, 0.0) + runs.get(name, 0.0) * factor
                if i.opcode in ("while", "call", "conditional"):
                    top.add(callee)
    mm, ops = 0.0, 0.0
    for name, body in instrs.items():
        shapes = {i.name: i.shape for i in body}
        mm += runs.get(name, 0.0) * sum(matmul_flops(i, shapes) for i in body)
        if name in top:
            ops += runs.get(name, 0.0) * sum(i.opcode not in _FREE for i in body)
    over_memo: dict[str, float] = {}

    def over(name: str) -> float:
        """The in-place overcount of ``name`` run once, its loops' bodies ``trip`` times."""
        if name not in over_memo:
            own = sum(inplace_overcount(i, instrs, every, comps, preamble) for i in instrs[name])
            nested = [(b, c, t or 1) for _, b, c, t in loops(name)]
            calls = [c for i in instrs[name] if i.opcode in ("call", "conditional")
                     for _, c in callees(i.attrs)]  # fmt: skip
            over_memo[name] = (
                own + sum(t * over(b) + (t + 1) * over(c) for b, c, t in nested)
                + sum(inplace_overcount(i, instrs, every, comps, preamble)
                      for c in calls for i in instrs[c])
            )  # fmt: skip
        return over_memo[name]

    frames = frame_locations(preamble)
    found = []
    for name in comps:
        for w in instrs[name] if runs.get(name) else ():
            if w.opcode != "while":
                continue
            body, trip = dict(callees(w.attrs))["body"], _TRIP.search(w.attrs)
            trip = int(trip.group(1)) if trip else None
            frame = re.search(r"stack_frame_id=(\d+)", w.attrs)
            where = frames.get(int(frame.group(1)), "?") if frame else "?"
            n, own = runs[name] * (trip or 1), sum(i.opcode not in _FREE for i in instrs[body])
            op_name = re.search(r'op_name="([^"]*)"', w.attrs)
            found.append(LoopCost(
                where, trip, runs[name], dict(flat_cost(body)), own, n * own,
                {k: n * true_cost(body)[k] for k in KEYS}, n * over(body),
                bool(op_name and _RNG.search(op_name.group(1).rsplit("/while/body/", 1)[-1])),
            ))  # fmt: skip
    return ProgramCost(dict(flat_cost(entry)), total, mm, ops, tuple(found), over(entry))
