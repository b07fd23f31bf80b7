"""``python -m experiments.fidelity``: world-model fidelity under random delays (the paper's
dynamics claim, Sec. 5.3, measured without reinforcement learning).

For every task and action-delay bound ``d``: record delayed episodes of a fixed behaviour policy
(a train split and a held-out split from other seeds), train every world-model variant on the
same data with the same updates and seeds, and measure on the held-out split what each knows
about the present (see :mod:`experiments.fidelity.bench`). Each variant's result is one JSON
file under ``--root``; a finished one is not run again, so an interrupted run resumes. The
report (``--out``) is rewritten from every result found.

Sizes: ``--size cpu`` (default) is the CPU table, cartpole_swingup at ``d`` in {2, 4} (several
hours on two cores); ``--size cpu-quick`` the same at a sixth of the training samples and half the
held-out data, which checks the machinery but leaves the model untrained (its reward error is
that of a constant; ``benchmarks/results/fidelity-quick.md``); ``--size accelerator`` the whole
table (three tasks from pixels, ``d`` in {2, 4, 8}) for one accelerator.

``--jobs N`` runs ``N`` worker processes over the same list of (cell, variant) items, each
claiming an item before it runs it (a file created exclusively under the root), the costliest
first, so that one worker compiles while another computes. A single process takes the table's
order, cheap rows first, which suits a run cut short by a time limit.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import jax
import numpy as np

from delayjax import envs, methods
from delayjax.delays import DelayConfig, DelayedEnv, constant, uniform
from delayjax.dreamer import preset
from delayjax.expected import expected_latent_plan
from experiments.fidelity import bench, ceiling, report, variants
from experiments.fidelity import data as fdata
from experiments.fidelity.bounds import cell_dir

OBS_LAWS = ("uniform", "constant")


@dataclass(frozen=True)
class Size:
    """Defaults of one table size (every one can be overridden by its flag): what to run, where
    its results and report go, and the command the report names."""

    tasks: tuple[str, ...]
    action_delays: tuple[int, ...]
    preset: str
    obs: str
    train_envs: int
    test_envs: int
    steps: int
    budget: bench.Budget
    root: Path
    out: Path
    command: str


# The CPU sizes' results are committed beside their reports: a rerun resumes from them (and only
# rewrites the report when all are done); ``--root`` elsewhere measures afresh.
_CPU = Size(
    tasks=("cartpole_swingup",),
    action_delays=(2, 4),
    preset="debug",
    obs="proprio",
    train_envs=16,
    test_envs=8,
    steps=250,
    budget=bench.Budget(updates=600, batch=16, length=32, chunk=100, seeds=3),
    root=Path("benchmarks/results/fidelity/results"),
    out=Path("benchmarks/results/fidelity.md"),
    command="python -m experiments.fidelity --jobs 2",
)
SIZES = {
    "cpu": _CPU,
    "cpu-quick": replace(
        _CPU,
        test_envs=4,
        budget=bench.Budget(updates=200, batch=8, length=32, chunk=100, seeds=3, eval_batches=2),
        root=Path("benchmarks/results/fidelity-quick/results"),
        out=Path("benchmarks/results/fidelity-quick.md"),
        command="python -m experiments.fidelity --size cpu-quick --jobs 2",
    ),
    "accelerator": Size(
        tasks=("cartpole_swingup", "finger_turn_easy", "walker_walk"),
        action_delays=(2, 4, 8),
        preset="size1m",
        obs="pixels",
        train_envs=64,
        test_envs=16,
        steps=500,
        budget=bench.Budget(updates=2000, batch=16, length=64, chunk=250, seeds=3),
        root=Path("runs/fidelity-accelerator"),
        out=Path("runs/fidelity-accelerator.md"),
        command="benchmarks/run_device.sh fidelity",
    ),
}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m experiments.fidelity", description=__doc__)
    p.add_argument("--size", choices=sorted(SIZES), default="cpu")
    p.add_argument("--tasks", nargs="+", default=None)
    p.add_argument("--action-delays", nargs="+", type=int, default=None, metavar="D",
                   help="action delays U[0, D]")  # fmt: skip
    p.add_argument("--obs-delay", type=int, default=8,
                   help="observation delay bound N: U[0, N], or N itself with --obs-delay-law "
                   "constant")  # fmt: skip
    p.add_argument("--obs-delay-law", choices=OBS_LAWS, default="uniform",
                   help="the observation delay's law (constant: each decision imagines N "
                   "steps)")  # fmt: skip
    p.add_argument("--behaviour-rho", type=float, default=fdata.Behaviour.rho,
                   help="the AR(1) behaviour's correlation in [0, 1) (0: i.i.d.)")  # fmt: skip
    p.add_argument("--behaviour-sigma", type=float, default=fdata.Behaviour.sigma,
                   help="the AR(1) behaviour's scale before clipping to [-1, 1] (3: near "
                   "bang-bang)")  # fmt: skip
    p.add_argument("--ceiling", action="store_true",
                   help="measure each cell's physics ceiling (experiments.fidelity.ceiling) "
                   "instead of training the variants")  # fmt: skip
    p.add_argument("--ceiling-samples", type=int, default=64,
                   help="Monte Carlo paths of the ceiling's mean over all paths")  # fmt: skip
    p.add_argument("--variants", nargs="+", default=None, help="default: all")
    p.add_argument("--ks", nargs="+", type=int, default=[1, 2, 4], help="merge periods K")
    p.add_argument("--preset", default=None)
    p.add_argument("--obs", choices=("proprio", "pixels"), default=None)
    p.add_argument("--seeds", type=int, default=None)
    p.add_argument("--updates", type=int, default=None)
    p.add_argument("--train-envs", type=int, default=None)
    p.add_argument("--test-envs", type=int, default=None)
    p.add_argument("--steps", type=int, default=None, help="agent steps recorded per env")
    p.add_argument(
        "--root",
        type=Path,
        default=None,
        help="result files (default: the size's; committed for the CPU sizes)",
    )
    p.add_argument("--out", type=Path, default=None,
                   help="the report (default: the size's, in benchmarks/results for the CPU "
                   "sizes)")  # fmt: skip
    p.add_argument("--report-only", action="store_true", help="rewrite the report only")
    p.add_argument("--jobs", type=int, default=1, help="worker processes side by side")
    p.add_argument("--claims", type=Path, default=None, help=argparse.SUPPRESS)  # a worker's
    args = p.parse_args(argv)
    if args.jobs < 1:
        p.error(f"--jobs must be >= 1, got {args.jobs}")
    size = SIZES[args.size]
    for name in ("tasks", "action_delays", "preset", "obs", "train_envs", "test_envs", "steps"):
        if getattr(args, name) is None:
            setattr(args, name, getattr(size, name))
    budget = size.budget
    if args.seeds is not None or args.updates is not None:
        budget = bench.Budget(**{
            **asdict(budget),
            **({"seeds": args.seeds} if args.seeds is not None else {}),
            **({"updates": args.updates} if args.updates is not None else {}),
        })  # fmt: skip
    args.budget = budget
    args.root = size.root if args.root is None else args.root
    args.out = size.out if args.out is None else args.out
    for task in args.tasks:
        envs.check_task(task)
    variants.by_name(args.variants, tuple(args.ks))  # fail now on an unknown name
    try:
        args.behaviour = fdata.Behaviour(args.behaviour_rho, args.behaviour_sigma)
        args.ceiling_config = ceiling.CeilingConfig(samples=args.ceiling_samples)
    except ValueError as err:
        p.error(str(err))
    if args.obs_delay < (1 if args.ceiling else 0):
        p.error(f"--obs-delay must be >= {1 if args.ceiling else 0}, got {args.obs_delay}")
    return args


def obs_law(args: argparse.Namespace):
    """The observation-delay pmf of the flags."""
    if args.obs_delay_law == "constant":
        return constant(args.obs_delay)
    return uniform(args.obs_delay)


def cell_tag(args: argparse.Namespace) -> str:
    """What the folder of a cell adds for a non-default observation law or behaviour (empty
    for the defaults, so the committed cells keep their names)."""
    tag = "c" if args.obs_delay_law == "constant" else ""
    if args.behaviour != fdata.Behaviour():
        tag += f"-rho{args.behaviour.rho:g}-s{args.behaviour.sigma:g}"
    return tag


def settings(args: argparse.Namespace, task: str, d: int) -> dict:
    """What a result depends on: a result with other settings is run again (the observation
    law and behaviour are named only where they differ from the defaults)."""
    out = dict(
        task=task, obs=args.obs, obs_delay=args.obs_delay, action_delay=d, preset=args.preset,
        train_envs=args.train_envs, test_envs=args.test_envs, steps=args.steps,
        budget=asdict(args.budget),
    )  # fmt: skip
    if args.obs_delay_law != "uniform":
        out["obs_delay_law"] = args.obs_delay_law
    if args.behaviour != fdata.Behaviour():
        out["behaviour"] = asdict(args.behaviour)
    return out


def cost(v: variants.Variant, d: int, length: int) -> float:
    """Transitions per training step: the order in which workers take variants (costliest
    first). The open-loop prior runs a second tree."""
    if not methods.get(v.method).merges:
        return 1.0
    nodes = expected_latent_plan(d, horizon=length, K=v.K, model=v.model).total_nodes / length
    return nodes * (2.0 if v.prior == "open_loop" else 1.0)


def _claim(claims: Path | None, item: str) -> bool:
    """Whether this process may run ``item`` (always, without a claims folder)."""
    if claims is None:
        return True
    try:
        os.close(os.open(claims / item, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        return False
    return True


def _done(path: Path, want: dict) -> bool:
    if not path.exists():
        return False
    try:
        return json.loads(path.read_text()).get("settings") == want
    except (OSError, json.JSONDecodeError):
        return False


def recorder(task: str, obs: str, delay: DelayConfig, behaviour: fdata.Behaviour | None = None):
    """``(base, record)``: the task's MJX env and ``record(key, num_envs, steps)``, the
    :class:`data.Episodes` of its delayed episodes under the behaviour policy (jitted; the
    env is shared, so equal shapes compile once)."""
    behaviour = fdata.Behaviour() if behaviour is None else behaviour
    base = envs.make(task, obs=obs, num_envs=1).env
    env = DelayedEnv(base, delay)
    rec = jax.jit(fdata.record, static_argnums=(0, 1, 3, 4))
    return base, lambda key, num_envs, steps: rec(env, behaviour, key, num_envs, steps)


def run_ceiling(args: argparse.Namespace, task: str, d: int, log) -> dict:
    """The physics ceiling of one cell on its held-out split (the episodes the variants are
    evaluated on), written to ``ceiling.json`` in the cell's folder."""
    out_dir = cell_dir(args.root, task, args.obs, args.obs_delay, d, cell_tag(args))
    path = out_dir / "ceiling.json"
    want = dict(settings(args, task, d), ceiling=asdict(args.ceiling_config))
    if _done(path, want):
        log(f"{task} d={d}: the ceiling is done")
        return json.loads(path.read_text())
    delay = DelayConfig(obs_delay=obs_law(args), action_delay=uniform(d))
    env = DelayedEnv(envs.make(task, obs="proprio", num_envs=1).env, delay)
    rec = jax.jit(ceiling.record_ceiling, static_argnums=(0, 1, 3, 4, 6, 7))
    t0 = time.perf_counter()
    key = jax.random.fold_in(jax.random.key(0), 1)  # run_cell's held-out split
    out = rec(env, args.behaviour, key, args.test_envs, args.steps, delay.action_delay,
              args.ceiling_config, ceiling.observation)  # fmt: skip
    out = jax.tree.map(np.asarray, jax.block_until_ready(out))
    truth = out["truth"][..., 0, :][out["live"]]  # o_{τ+1}: every live step's observation once
    result = ceiling.summarize(out, ceiling.scale_of(truth))
    result.update(settings=want, wall_s=time.perf_counter() - t0,
                  device=jax.devices()[0].device_kind)  # fmt: skip
    out_dir.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1))
    log(f"{task} d={d}: ceiling in {result['wall_s']:.0f} s: " + ceiling.headline(result))
    return result


def run_cell(args: argparse.Namespace, task: str, d: int, log) -> None:
    """Every variant of one ``(task, d)`` cell on one recording."""
    todo_dir = cell_dir(args.root, task, args.obs, args.obs_delay, d, cell_tag(args))
    want = settings(args, task, d)
    todo = [
        v
        for v in variants.by_name(args.variants, tuple(args.ks))
        if not _done(todo_dir / f"{v.name}.json", want)
    ]
    # Workers sharing the list balance best with the costliest first; a lone process keeps the
    # table's order (cheap rows first), which suits a run cut short by a time limit.
    if args.claims is not None:
        todo.sort(key=lambda v: -cost(v, d, args.budget.length))
    cell = f"{task}-{args.obs}-act{d}"
    if args.claims is not None and all((args.claims / f"{cell}-{v.name}").exists() for v in todo):
        todo = []
    if not todo:
        log(f"{task} d={d}: every variant is done")
        return
    delay = DelayConfig(obs_delay=obs_law(args), action_delay=uniform(d))
    base, rec = recorder(task, args.obs, delay, args.behaviour)
    key = jax.random.key(0)
    t0 = time.perf_counter()
    train = rec(jax.random.fold_in(key, 0), args.train_envs, args.steps)
    test = rec(jax.random.fold_in(key, 1), args.test_envs, args.steps)
    jax.block_until_ready(test)
    log(f"{task} d={d}: recorded {args.train_envs}+{args.test_envs} x {args.steps} steps "
        f"in {time.perf_counter() - t0:.0f} s")  # fmt: skip
    config = preset(args.preset)
    todo_dir.mkdir(parents=True, exist_ok=True)
    for v in todo:
        if _done(todo_dir / f"{v.name}.json", want):  # finished meanwhile by another process
            continue
        if not _claim(args.claims, f"{cell}-{v.name}"):  # another worker runs it
            continue
        agent = v.agent(config, base.observation_shape, base.action_size, delay)
        t0 = time.perf_counter()
        try:
            out = bench.run_variant(v, agent, train, test, args.budget, jax.random.key(1), log)
        except (ValueError, FloatingPointError, RuntimeError, MemoryError) as err:
            # e.g. a tree over the memory limit: the cell's other variants still run
            log(f"{task} d={d}: {v.name} FAILED: {type(err).__name__}: {err}")
            failed = dict(variant=v.name, settings=want, error=f"{type(err).__name__}: {err}")
            (todo_dir / f"{v.name}.failed.json").write_text(json.dumps(failed, indent=1))
            continue
        wall = time.perf_counter() - t0
        out.update(settings=want, wall_s=wall, device=jax.devices()[0].device_kind)
        (todo_dir / f"{v.name}.json").write_text(json.dumps(out, indent=1))
        log(f"{task} d={d}: {v.name} done in {out['wall_s']:.0f} s")


def run_workers(args: argparse.Namespace, argv: list[str], log) -> None:
    """``args.jobs`` copies of this command side by side, sharing one claims folder."""
    args.root.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=args.root, prefix=".claims-") as claims:
        # the same flags; a later --jobs overrides the parent's
        cmd = [sys.executable, "-m", "experiments.fidelity", *argv, "--jobs", "1", "--claims",
               claims]  # fmt: skip
        procs = [subprocess.Popen(cmd) for _ in range(args.jobs)]
        codes = [p.wait() for p in procs]
    if any(codes):
        log(f"workers exited with {codes}")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)

    def log(msg: str) -> None:
        print(f"[fidelity {time.strftime('%H:%M:%S')}] {msg}", flush=True)

    if args.ceiling:
        for task in args.tasks:
            for d in args.action_delays:
                run_ceiling(args, task, d, log)
        return 0
    if not args.report_only and args.jobs > 1:
        run_workers(args, argv if argv is not None else sys.argv[1:], log)
    elif not args.report_only:
        for task in args.tasks:
            for d in args.action_delays:
                run_cell(args, task, d, log)
    if args.claims is not None:  # a worker: the parent writes the report
        return 0
    if not report.load(args.root) and not report.load_ceilings(args.root) and args.out.exists():
        log(f"no results under {args.root}: {args.out} is left as it is")
        return 1
    size = SIZES[args.size]
    command = size.command
    if args.root != size.root:  # another root: this invocation's own flags
        command = " ".join(["python -m experiments.fidelity", *(argv or sys.argv[1:])])
    text = report.write(args.root, args.out, command)
    log(f"wrote {args.out} ({len(text)} characters)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
