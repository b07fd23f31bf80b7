"""What one DreamerV3 update costs on this CPU, per preset and observation kind: the table behind
the note that ``experiments.train`` prints before a GPU-sized run on a CPU
(``experiments/cpu_cost.py`` holds its medians; a test keeps the two equal).

Run: ``python benchmarks/cpu_update_cost.py --out benchmarks/results/cpu-update-cost.md``
(14 minutes on two cores shared with other jobs, most of it size12m from pixels).

Each case builds the loop that ``experiments.train --method oracle --preset P --obs O`` builds
(``experiments.build``), in float32, fills its replay with random records
(``bench_replay.filled_replay``) and times the program the CPU loop runs for one update (sample
a batch of windows at the preset's own batch size and length, world-model and actor-critic
losses, gradients, optimiser, slow critic, replay write-back): compiled once ahead of time, then
``REPEATS`` calls, each until ``block_until_ready``. The task is finger_spin (the CLI's default;
pixels are 64x64x3 on every task, proprioception differs by a few numbers).
"""

from __future__ import annotations

import argparse
import datetime
import os
import shlex
import statistics
import subprocess
import sys
import time

from experiments import runtime

runtime.quiet_logs(verbose=False)  # before JAX loads: XLA's slow-compile alarms stay quiet

import jax  # noqa: E402
from bench_replay import filled_replay  # noqa: E402

from delayjax.agent import param_count  # noqa: E402
from experiments import build, flags  # noqa: E402

TASK = "finger_spin"
#: (preset, obs) -> timed calls after compilation (fewer where one call takes long).
REPEATS = {
    ("debug", "proprio"): 20,
    ("debug", "pixels"): 5,
    ("size1m", "proprio"): 5,
    ("size1m", "pixels"): 3,
    ("size12m", "proprio"): 3,
    ("size12m", "pixels"): 2,
}
COLUMNS = (
    "| preset | obs | batch | parameters | s per update (median) | min | max | calls | compile s |"
)


def measure(preset: str, obs: str, repeats: int) -> dict:
    """One case's row: batch, parameter count, seconds per update and compile seconds."""
    argv = ["--task", TASK, "--obs", obs, "--preset", preset, "--method", "oracle"]
    args = flags.parse_args([*argv, "--precision", "float32", "--frames", "1000", "--no-logdir"])
    loop, _ = build.build(args, build.delay_config(args))
    agent = loop.agent
    state = loop.init(jax.random.key(0))
    replay = filled_replay(agent, loop.replay_config, jax.random.key(1))
    # its own buffers for every leaf (the filled replay shares one for its two counters)
    state = jax.tree.map(lambda x: x.copy(), state.replace(replay=replay))
    # The program the CPU loop runs for each update (``Loop(fused=False)``: no scan around it,
    # in which XLA:CPU runs convolution gradients far slower; docs/decisions/dreamer.md).
    update = jax.jit(
        lambda s, k: loop.collect.update(agent, s, loop.replay_config, k), donate_argnums=0
    )
    key = jax.random.key(2)
    t0 = time.perf_counter()
    update = update.lower(state, key).compile()
    compile_s = time.perf_counter() - t0
    seconds = []
    for i in range(repeats):
        t0 = time.perf_counter()
        state, metrics = update(state, jax.random.fold_in(key, i))
        jax.block_until_ready(metrics)
        seconds.append(time.perf_counter() - t0)
    c = agent.config
    return dict(
        preset=preset,
        obs=obs,
        batch=f"{c.batch_size}x{c.batch_length}",
        params=param_count(jax.eval_shape(agent.init_params, jax.random.key(0))),
        median=statistics.median(seconds),
        min=min(seconds),
        max=max(seconds),
        calls=repeats,
        compile_s=compile_s,
    )


def table_line(row: dict) -> str:
    """A row as the markdown table writes it (4 significant digits: the mapping's values)."""
    s = lambda x: f"{x:.4g}"  # noqa: E731
    return (
        f"| {row['preset']} | {row['obs']} | {row['batch']} | {row['params']:,} | "
        f"{s(row['median'])} | {s(row['min'])} | {s(row['max'])} | {row['calls']} | "
        f"{row['compile_s']:.1f} |"
    )


def markdown(rows: list[dict], command: str, note: str | None) -> str:
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False
    ).stdout.strip()
    cores = len(os.sched_getaffinity(0))
    when = datetime.datetime.now().astimezone().isoformat(timespec="minutes")
    lines = [
        "# One DreamerV3 update on the CPU, per preset and observation",
        "",
        f"Command: `{command}`. Commit `{commit or '?'}`; CPU {runtime.cpu_name()}, {cores} "
        f"cores; {when}; JAX {jax.__version__} on the {jax.default_backend()}."
        + (f" **{note}.**" if note else ""),
        "",
        "One update of `--method oracle` (DreamerV3) at the preset's own batch, float32, "
        f"{TASK}: the jitted program the CPU loop runs per update (no scan around it), on a "
        "replay of random records: sample windows, world-model and actor-critic losses, "
        "gradients, optimiser, slow critic, replay write-back. Compiled once ahead of time "
        "(compile s), then timed call by call until the result is ready. "
        "`experiments/cpu_cost.py` holds the medians for the note `experiments.train` prints "
        "before a run of a preset other than debug on a CPU.",
        "",
        COLUMNS,
        "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
        *(table_line(r) for r in rows),
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=None, help="markdown file to write (default: stdout)")
    parser.add_argument("--note", default=None, help="a remark for the header, e.g. the load")
    parser.add_argument(
        "--only", default=None, help="comma-separated preset:obs cases (default: all)"
    )
    args = parser.parse_args(argv)
    cases = list(REPEATS)
    if args.only:
        cases = [tuple(c.split(":")) for c in args.only.split(",")]
    if jax.default_backend() != "cpu":
        print(f"warning: JAX's backend is {jax.default_backend()}, not the CPU", file=sys.stderr)
    rows = []
    for preset, obs in cases:
        row = measure(preset, obs, REPEATS[preset, obs])
        print(table_line(row), file=sys.stderr, flush=True)
        rows.append(row)
    given = sys.argv[1:] if argv is None else argv
    command = shlex.join(["python", "benchmarks/cpu_update_cost.py", *given])
    text = markdown(rows, command, args.note)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)
    else:
        print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
