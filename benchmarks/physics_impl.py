"""MJX's two implementations of the same physics, side by side: pure JAX against MuJoCo Warp
(issue 25, step 3).

Run: ``python benchmarks/physics_impl.py [--impl jax warp] [--tasks finger_spin walker_walk]
[--batch 1 64 1024 4096] [--steps 20] [--n 16] [--horizon 50] [--out FILE.jsonl]``.
``--impl warp`` needs an NVIDIA GPU and ``mujoco-mjx[warp]``, that is ``warp-lang==1.18.0``
(mujoco-mjx 3.17.0 carries its own copy of MuJoCo Warp; ``docs/benchmarks.md`` says how to bring
the wheel to the accelerator); without them it stops with that message. ``jax`` runs anywhere.

For each task, with the env's own model (its default physics setting, ``DEFAULT_PHYSICS`` of
``delayjax.envs.physics``, or ``--physics``) and for each implementation:

* **Parity.** ``n`` initial states from dm_control's ``env.reset()``; dm_control (C MuJoCo,
  float64, its own options) and ``mjx.step`` (``n_substeps`` per control step, float32) run the
  same uniform random actions for ``horizon`` control steps; reported is the max abs ``qpos``
  error over the runs after 1, 10 and ``horizon`` steps. Under the ``fast`` setting the error
  includes the setting's own departure from dm_control (``physics_divergence.md``): what an
  implementation must match is the other implementation's error, not zero.
* **Speed.** Control steps per second of a jitted ``lax.scan`` of ``vmap``-ed control steps for
  each batch size (after compilation, median of 3 rounds), and the compile seconds.

One JSON row per (task, impl, batch) is printed and appended to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from delayjax.envs import dmc  # first: it imports mujoco.mjx without the Warp notice
from delayjax.envs import physics as sim

sys.path.insert(0, str(Path(__file__).resolve().parent))
from physics_divergence import c_rollouts, dm_initial_states

IMPLS = ("jax", "warp")


def check_impl(impl: str) -> None:
    """A clear stop for an implementation that cannot run here."""
    if impl not in IMPLS:
        raise SystemExit(f"unknown --impl {impl!r}; choose from {IMPLS}")
    if impl == "warp":
        from mujoco.mjx import warp as mjx_warp

        if not mjx_warp.WARP_INSTALLED or mjx_warp.mujoco_warp is None:
            raise SystemExit(
                "--impl warp needs mujoco-mjx[warp]: pip install warp-lang==1.18.0 (MJX could "
                "not import warp or its MuJoCo Warp copy)"
            )
        if jax.default_backend() != "gpu":
            raise SystemExit(
                f"--impl warp needs an NVIDIA GPU; JAX runs on {jax.default_backend()}"
            )


def model(task: str, impl: str, physics: str | None = None):
    """``(mj_model, mjx model, n_substeps)`` of ``task`` under a physics setting (``None``: the
    env's default for the domain)."""
    from mujoco import mjx

    t = dmc.get_task(task)
    mj_model = t.prepare(sim.suite_model(t.domain, physics))
    n = sim.n_substeps(t.control_timestep, mj_model.opt.timestep)
    return mj_model, mjx.put_model(mj_model, impl=impl), n


def rollout_fn(m, impl: str, n_substeps: int):
    """Jitted ``(qpos [B, nq], qvel [B, nv], actions [B, T, nu]) -> qpos [B, T, nq]`` of
    ``mjx.step`` under clipped controls."""
    from mujoco import mjx

    def one(qpos, qvel, actions):
        data = mjx.make_data(m, impl=impl).replace(qpos=qpos, qvel=qvel)

        def body(d, action):
            d = d.replace(ctrl=sim.clip_ctrl(m, action))
            d = jax.lax.fori_loop(0, n_substeps, lambda _, x: mjx.step(m, x), d)
            return d, d.qpos

        return jax.lax.scan(body, data, actions)[1]

    return jax.jit(jax.vmap(one))


def parity(task: str, built, impl: str, n: int, horizon: int, seed: int) -> dict:
    """Max abs qpos error of ``mjx.step`` against dm_control after 1, 10 and ``horizon`` steps
    (``built``: :func:`model`'s triple)."""
    mj_model, m, n_sub = built
    qpos, qvel = dm_initial_states(task, n, seed)
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, (n, horizon, mj_model.nu))
    want = c_rollouts(task, qpos, qvel, actions).qpos
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    got = np.asarray(rollout_fn(m, impl, n_sub)(f32(qpos), f32(qvel), f32(actions)))
    err = np.abs(got - want).max(axis=(0, 2))  # [horizon]
    return {f"qpos_err_{k}": float(err[k - 1]) for k in sorted({1, min(10, horizon), horizon})}


def speed(built, impl: str, batch: int, steps: int) -> tuple[float, float]:
    """Control steps per second of ``batch`` worlds, and the compile seconds."""
    mj_model, m, n_sub = built
    qpos = jnp.broadcast_to(jnp.asarray(mj_model.qpos0, jnp.float32), (batch, mj_model.nq))
    qvel = jnp.zeros((batch, mj_model.nv), jnp.float32)
    actions = jax.random.uniform(jax.random.key(0), (batch, steps, mj_model.nu), minval=-1)
    run = rollout_fn(m, impl, n_sub)
    start = time.perf_counter()
    jax.block_until_ready(run(qpos, qvel, actions))
    compile_s = time.perf_counter() - start
    times = []
    for _ in range(3):
        start = time.perf_counter()
        jax.block_until_ready(run(qpos, qvel, actions))
        times.append(time.perf_counter() - start)
    return batch * steps / float(np.median(times)), compile_s


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--impl", nargs="+", default=list(IMPLS))
    p.add_argument("--tasks", nargs="+", default=["finger_spin", "walker_walk"])
    p.add_argument("--batch", nargs="+", type=int, default=[1, 64, 1024, 4096])
    p.add_argument("--steps", type=int, default=20, help="control steps per timed rollout")
    p.add_argument("--n", type=int, default=16, help="dm_control initial states for parity")
    p.add_argument("--horizon", type=int, default=50, help="control steps of the parity runs")
    p.add_argument("--physics", choices=sim.PHYSICS, default=None, help="default: the env's")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="append the JSON rows here")
    args = p.parse_args(argv)
    for impl in args.impl:
        check_impl(impl)
    for task in args.tasks:
        dmc.get_task(task)  # an unknown task fails before any compilation
    for task in args.tasks:
        for impl in args.impl:
            physics = sim.check_physics(args.physics, dmc.get_task(task).domain)
            built = model(task, impl, physics)  # one model for the parity runs and every batch
            errs = parity(task, built, impl, args.n, args.horizon, args.seed)
            for batch in args.batch:
                rate, compile_s = speed(built, impl, batch, args.steps)
                row = dict(task=task, impl=impl, physics=physics, batch=batch, steps_per_s=rate,
                           compile_s=compile_s, device=str(jax.devices()[0]), **errs)  # fmt: skip
                print(json.dumps(row), flush=True)
                if args.out is not None:
                    with args.out.open("a") as f:
                        f.write(json.dumps(row) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
