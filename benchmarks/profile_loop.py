"""Where the whole training loop's time goes on an accelerator (issue 43, part 1).

Builds the loop of ``benchmarks/test_train_step.py``'s ``loop`` case (the official
measurement's configuration: 16 environments, action repeat 2, train ratio 512, 8 blocks a
chunk) for one method, times the fused chunk (median of ``--rounds``), then traces one more
chunk with ``jax.profiler`` and sums the device's time per XLA op. Each op is put under the
loop's named scopes (``interact/act``, ``interact/env_step``, ``update``; see
``delayjax.training.loop``) through the ``op_name`` of its instruction in the compiled program.

    python benchmarks/profile_loop.py --method oracle --out OUT/loop-oracle.json
    python benchmarks/profile_loop.py --method expected --K 2 --out OUT/loop-expected.json

The JSON holds the rates (updates/s, policy steps/s), compile seconds, the device time per
scope, the top ops and the trace's lines (to see what the profiler recorded);
``benchmarks/report_loop_profile.py`` turns it into markdown. With ``--compile-only`` it stops
after compiling, so that other methods compile into JAX's persistent cache
(``JAX_COMPILATION_CACHE_DIR``) while one method times alone. On a CPU it runs too (the device
lines are then the host's), which is how it is tested.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import statistics
import sys
import tempfile
import time

import jax
import jax.numpy as jnp

from delayjax import delays, envs, methods
from delayjax.training import Loop, LoopConfig

#: The loop's named scopes, most specific first: an op is counted under the first it is in.
SCOPES = ("interact/act", "interact/env_step", "interact", "update")
#: Control flow (a CPU trace times these around their bodies' ops, which it also records).
_CONTAINER = re.compile(r"(while|cond|conditional|call|closed_call)(\.\d+)?")
_OP = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = .*?metadata=\{[^}]*op_name=\"([^\"]*)\"")


def build(args: argparse.Namespace) -> Loop:
    env = envs.make(args.task, obs=args.obs, num_envs=args.num_envs, action_repeat=2)
    delay = delays.DelayConfig(
        delays.parse(f"uniform:{args.obs_delay}"), delays.parse(f"uniform:{args.action_delay}")
    )
    options = methods.AgentOptions(
        obs=args.obs, preset=args.preset, precision=args.dtype, K=args.K, model=args.model
    )
    agent = methods.make_agent(args.method, env.observation_shape, env.action_size, delay, options)
    config = LoopConfig(
        num_envs=args.num_envs,
        train_ratio=args.train_ratio,
        capacity=args.capacity,
        blocks_per_chunk=args.blocks,
    )
    return Loop(agent, methods.training_env(args.method, env, delay), config, fused=True)


def op_scopes(hlo_text: str) -> dict[str, str]:
    """Instruction name -> its ``op_name`` metadata, from a compiled program's HLO text."""
    out = {}
    for line in hlo_text.splitlines():
        match = _OP.match(line)
        if match:
            out[match.group(1)] = match.group(2)
    return out


def scope_of(op_name: str) -> str:
    """The loop scope (:data:`SCOPES`) an ``op_name`` lies in, or ``other``."""
    parts = op_name.split("/")
    for scope in SCOPES:
        names = scope.split("/")
        for i in range(len(parts) - len(names) + 1):
            if parts[i : i + len(names)] == names:
                return scope
    return "other"


def read_trace(trace_dir: str) -> list[dict]:
    """The complete events (``ph == "X"``) of the perfetto trace under ``trace_dir``, each with
    its process and thread names added (``_process``, ``_thread``)."""
    paths = glob.glob(os.path.join(trace_dir, "**", "*.trace.json.gz"), recursive=True)
    if not paths:
        raise FileNotFoundError(f"no perfetto trace under {trace_dir}")
    with gzip.open(sorted(paths)[-1], "rt") as f:
        events = json.load(f)
    events = events["traceEvents"] if isinstance(events, dict) else events
    process, thread = {}, {}
    for e in events:
        if e.get("ph") == "M" and e.get("name") == "process_name":
            process[e["pid"]] = e["args"].get("name", "")
        elif e.get("ph") == "M" and e.get("name") == "thread_name":
            thread[(e["pid"], e.get("tid"))] = e["args"].get("name", "")
    out = []
    for e in events:
        if e.get("ph") == "X" and "dur" in e:
            where = dict(
                _process=process.get(e["pid"], ""), _thread=thread.get((e["pid"], e.get("tid")), "")
            )
            out.append({**e, **where})
    return out


def summarise(events: list[dict], ops: dict[str, str], top: int) -> dict:
    """Device time per scope and the ``top`` ops, from the trace's events of the device's
    op line (an accelerator's ``XLA Ops``; else every event whose name is an instruction of
    the program), and each line's event count and time (to check what was read)."""
    lines = collections.Counter()
    counts = collections.Counter()
    for e in events:
        key = f"{e['_process']} | {e['_thread']}"
        lines[key] += e["dur"]
        counts[key] += 1
    device = [e for e in events if "GPU" in e["_process"] or "TPU" in e["_process"]]
    kernels = [e for e in device if e["_thread"].startswith("Stream")]
    if not kernels:  # a CPU trace: the events named as instructions of the program
        kernels = [e for e in events if e["name"] in ops]
    per_op = collections.Counter()
    calls = collections.Counter()
    for e in kernels:
        # a kernel names its instruction in its args (hlo_op) on accelerators
        name = (e.get("args") or {}).get("hlo_op") or e["name"]
        if _CONTAINER.fullmatch(name):
            continue
        per_op[name] += e["dur"]
        calls[name] += 1
    per_scope = collections.Counter()
    for name, dur in per_op.items():
        per_scope[scope_of(ops.get(name, ""))] += dur
    total = sum(per_op.values())
    return dict(
        device_us=total,
        scopes={k: v for k, v in per_scope.most_common()},
        top=[op_row(name, dur, calls[name], total, ops) for name, dur in per_op.most_common(top)],
        lines=[dict(line=k, us=v, events=counts[k]) for k, v in lines.most_common(40)],
        sample_args=[
            dict(name=e["name"], args=e.get("args"))
            for e in sorted(kernels, key=lambda e: -e["dur"])[:8]
        ],
    )


def op_row(name: str, us: float, calls: int, total: float, ops: dict[str, str]) -> dict:
    op_name = ops.get(name, "")
    share = us / total if total else 0.0
    return dict(op=name, us=us, calls=calls, share=share, scope=scope_of(op_name), op_name=op_name)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--method", default="oracle", choices=methods.NAMES)
    parser.add_argument("--task", default="walker_walk")
    parser.add_argument("--obs", default="pixels", choices=("pixels", "proprio"))
    parser.add_argument("--preset", default="size12m")
    parser.add_argument("--dtype", default="bfloat16")
    parser.add_argument("--K", type=int, default=2)
    parser.add_argument("--model", default="exact")
    parser.add_argument("--obs-delay", type=int, default=8)
    parser.add_argument("--action-delay", type=int, default=4)
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--train-ratio", type=float, default=512)
    parser.add_argument("--capacity", type=int, default=2048)
    parser.add_argument("--blocks", type=int, default=8)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--top", type=int, default=30)
    parser.add_argument("--out", required=True, help="the JSON to write.")
    parser.add_argument("--trace-dir", default=None, help="default: a temporary folder.")
    parser.add_argument(
        "--compile-only",
        action="store_true",
        help="compile the chunk and stop (fills JAX's persistent cache for a later timed run).",
    )
    args = parser.parse_args(argv)

    start = time.perf_counter()

    def say(what: str) -> None:
        print(f"[{time.perf_counter() - start:7.1f} s] {what}", flush=True)

    loop = build(args)
    say("built")
    state = loop.init(jax.random.key(0))
    jax.block_until_ready(state)
    say("initialised")
    compiled = loop.chunk.lower(state).compile()
    compile_s = time.perf_counter() - start
    say("compiled the chunk")
    if args.compile_only:
        return 0
    hlo = compiled.as_text()
    # Fill past one window so that every timed chunk trains fully (as test_train_step).
    for _ in range(10_000):
        state, metrics = compiled(state)
        if float(jnp.min(metrics["updates_done"])) == loop.updates_per_chunk:
            break
    fill_s = time.perf_counter() - start - compile_s
    say("filled the replay")
    times = []
    for _ in range(args.rounds):
        t0 = time.perf_counter()
        state, metrics = compiled(state)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - t0)
    chunk_s = statistics.median(times)
    rates = dict(
        args=vars(args),
        device=str(jax.devices()[0].device_kind),
        backend=jax.default_backend(),
        jax=jax.__version__,
        compile_s=compile_s,
        fill_s=fill_s,
        chunk_s=times,
        updates_per_chunk=loop.updates_per_chunk,
        policy_steps_per_chunk=loop.policy_steps_per_chunk,
        updates_per_s=loop.updates_per_chunk / chunk_s,
        policy_steps_per_s=loop.policy_steps_per_chunk / chunk_s,
    )
    with open(args.out, "w") as f:  # kept if the trace does not finish
        json.dump(rates, f, indent=1)
    say(f"timed: {rates['updates_per_s']:.1f} updates/s")
    trace_dir = args.trace_dir or tempfile.mkdtemp(prefix="profile_loop_")
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        state, metrics = compiled(state)
        jax.block_until_ready(metrics)
    summary = summarise(read_trace(trace_dir), op_scopes(hlo), args.top)
    result = dict(**rates, **summary)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
    print(
        f"{args.method}: {result['updates_per_s']:.1f} updates/s, "
        f"{result['policy_steps_per_s']:.1f} policy steps/s (chunk {chunk_s * 1e3:.0f} ms, "
        f"compile {compile_s:.0f} s); device time per scope (ms): "
        + ", ".join(f"{k} {v / 1e3:.1f}" for k, v in summary["scopes"].items())
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
