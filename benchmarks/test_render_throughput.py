"""Frames per second of the ray-cast renderer, vmapped over a batch of environment states.

Run: ``pytest benchmarks/test_render_throughput.py --benchmark-only`` (set
``DELAYJAX_BENCH_RENDER_BATCH`` to enlarge the batch on an accelerator, e.g. 1024). Each case
times one jitted call that draws ``BATCH`` different 64x64 frames of camera 0 of a dm_control
task: ``render_rgb``, ``render_ids``, or, as a baseline, ``mujoco.mjx.ray`` vmapped over the same
pixel rays (geom distances only: no sites, no shading). ``extra_info["frames_per_s"]`` is
``BATCH`` over the median time.
"""

from __future__ import annotations

import copy
import os

import jax
import mujoco
import numpy as np
import pytest
from dm_control import suite
from mujoco import mjx

from delayjax.envs import render

BATCH = int(os.environ.get("DELAYJAX_BENCH_RENDER_BATCH", "64"))
SIZE = 64
TASKS = [("finger", "turn_hard"), ("walker", "walk"), ("cartpole", "swingup")]


def states(domain: str, task: str):
    """The model and ``BATCH`` states (episode resets), stacked into one batched mjx.Data."""
    env = suite.load(domain, task, task_kwargs={"random": 0})
    datas = []
    for _ in range(BATCH):
        env.reset()
        datas.append(mjx.put_data(env.physics.model.ptr, env.physics.data.ptr))
    batch = jax.tree.map(lambda *leaves: jax.device_put(np.stack(leaves)), *datas)
    return env.physics.model.ptr, batch


def mjx_ray_frame(m: mujoco.MjModel, scene: render.Scene):
    """Distances [R] along camera 0's pixel rays by mjx.ray, drawn geom groups only."""
    m = copy.copy(m)
    m.opt.enableflags &= ~int(mujoco.mjtEnableBit.mjENBL_ENERGY)  # unsupported by put_model
    mx = mjx.put_model(m)

    def frame(d):
        origin, _, rays = render.camera(scene, d)
        ray = lambda v: mjx.ray(mx, d, origin, v, geomgroup=(1, 1, 1, 0, 0, 0))[0]  # noqa: E731
        return jax.vmap(ray)(rays)

    return frame


@pytest.mark.parametrize("kind", ["rgb", "ids", "mjx_ray"])
@pytest.mark.parametrize("task", TASKS, ids=lambda t: "_".join(t))
def test_render_throughput(benchmark, task, kind):
    m, batch = states(*task)
    scene = render.make_scene(m, height=SIZE, width=SIZE)
    frame = {
        "rgb": lambda d: render.render_rgb(scene, d),
        "ids": lambda d: render.render_ids(scene, d),
        "mjx_ray": mjx_ray_frame(m, scene),
    }[kind]
    fn = jax.jit(jax.vmap(frame))
    jax.block_until_ready(fn(batch))
    benchmark.group = f"{SIZE}x{SIZE} frames, batch {BATCH}, {jax.default_backend()}"
    benchmark.extra_info.update(batch=BATCH, elements=len(scene.objid))
    benchmark(lambda: jax.block_until_ready(fn(batch)))
    benchmark.extra_info["frames_per_s"] = BATCH / benchmark.stats.stats.median
