"""Side-by-side frames of delayjax.envs.render and MuJoCo's renderer on the dm_control tasks.

Run from the repository root: ``MUJOCO_GL=osmesa python benchmarks/render_pixels.py``. For each
task, one state (an episode reset with a fixed seed, then 20 random actions) is drawn by camera
0 at 64x64 and written, upscaled 4x, to ``benchmarks/results/pixels/<task>.png`` as
[dm_control's ``physics.render`` | ``render_rgb`` | ``render_ids`` | MuJoCo's segmentation], the
last two colour-coded alike per object. Prints and writes (``README.md`` there) each task's
mean IoU over objects, pixel agreement of the ids and mean absolute RGB difference.
"""

from __future__ import annotations

import datetime
import os
import pathlib
import struct
import sys
import zlib

os.environ.setdefault("MUJOCO_GL", "osmesa")

import jax
import mujoco
import numpy as np
from dm_control import suite
from mujoco import mjx

from delayjax import envs
from delayjax.envs import render

TASKS = [tuple(task.split("_", 1)) for task in envs.TASKS]  # (domain, name) pairs
SIZE, UPSCALE, STEPS = 64, 4, 20
OUT = pathlib.Path(__file__).parent / "results" / "pixels"


def write_png(path: pathlib.Path, image: np.ndarray) -> None:
    """An 8-bit RGB PNG of ``image`` uint8 [H, W, 3]."""
    height, width, _ = image.shape
    rows = b"".join(b"\x00" + row.tobytes() for row in np.ascontiguousarray(image, np.uint8))

    def chunk(kind: bytes, payload: bytes) -> bytes:
        body = kind + payload
        return struct.pack(">I", len(payload)) + body + struct.pack(">I", zlib.crc32(body))

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(rows, 9))
        + chunk(b"IEND", b"")
    )


def object_keys(objtype: np.ndarray, objid: np.ndarray) -> np.ndarray:
    return np.where(objtype < 0, -1, objtype * 10_000 + objid)


def colour_coded(keys: np.ndarray) -> np.ndarray:
    """uint8 [H, W, 3]: a fixed pseudo-random colour per object key, black for background."""
    k = keys.astype(np.int64) + 1
    colours = np.stack([(k * 97) % 200, (k * 57) % 200, (k * 151) % 200], -1) + 55
    return np.where(keys[..., None] < 0, 0, colours).astype(np.uint8)


def mean_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Mean over the objects present in either key map of their intersection over union."""
    objects = np.setdiff1d(np.union1d(a, b), [-1])
    return float(
        np.mean([((a == k) & (b == k)).sum() / ((a == k) | (b == k)).sum() for k in objects])
    )


def task_state(domain: str, task: str, seed: int):
    env = suite.load(domain, task, task_kwargs={"random": seed})
    spec, rng = env.action_spec(), np.random.default_rng(seed)
    env.reset()
    for _ in range(STEPS):
        env.step(rng.uniform(spec.minimum, spec.maximum))
    mujoco.mj_forward(env.physics.model.ptr, env.physics.data.ptr)
    return env


def segmentation(m: mujoco.MjModel, d: mujoco.MjData) -> np.ndarray:
    renderer = mujoco.Renderer(m, SIZE, SIZE)
    try:
        renderer.enable_segmentation_rendering()
        renderer.update_scene(d, camera=0)
        seg = renderer.render()
    finally:
        renderer.close()
    return object_keys(seg[..., 1], seg[..., 0])


def compare(domain: str, task: str, seed: int) -> dict[str, float]:
    env = task_state(domain, task, seed)
    m, d = env.physics.model.ptr, env.physics.data.ptr
    reference = env.physics.render(SIZE, SIZE, camera_id=0)
    want = segmentation(m, d)
    scene = render.make_scene(m, height=SIZE, width=SIZE)
    data = mjx.put_data(m, d)
    rgb = np.asarray(jax.jit(lambda x: render.render_rgb(scene, x))(data))
    ours = object_keys(
        *(np.asarray(a) for a in jax.jit(lambda x: render.render_ids(scene, x))(data))
    )
    panels = [reference, rgb, colour_coded(ours), colour_coded(want)]
    image = np.concatenate(panels, 1).repeat(UPSCALE, 0).repeat(UPSCALE, 1)
    write_png(OUT / f"{domain}_{task}.png", image)
    return {
        "iou": mean_iou(ours, want),
        "agreement": float((ours == want).mean()),
        "rgb_error": float(np.abs(rgb.astype(float) - reference).mean()),
    }


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed, (domain, task) in enumerate(TASKS):
        result = compare(domain, task, seed)
        rows.append(
            f"| {domain}_{task} | {result['iou']:.3f} | {result['agreement']:.4f} "
            f"| {result['rgb_error']:.1f} |"
        )
        print(rows[-1], flush=True)
    table = ["| task | mean IoU | id agreement | mean abs RGB error (0-255) |", "|---|---|---|---|"]
    readme = f"""# Ray-cast pixels against MuJoCo's renderer

Command: `MUJOCO_GL=osmesa python benchmarks/render_pixels.py` ({datetime.date.today()}, \
{jax.default_backend()} backend, mujoco {mujoco.__version__}).

Each `<task>.png` shows camera 0 at {SIZE}x{SIZE}, upscaled {UPSCALE}x, in one state (an episode
reset with seed = the task's index below, then {STEPS} random actions): dm_control's
`physics.render` | `delayjax.envs.render.render_rgb` | `render_ids` | MuJoCo's segmentation
rendering, the last two colour-coded alike per object (black: background).

Mean IoU is over the objects present in either id map; id agreement is the fraction of pixels
with the same (type, id); the RGB error is against dm_control's frame, whose shadows, floor
reflection and anti-aliased edges the ray caster does not draw.

{chr(10).join(table + rows)}
"""
    (OUT / "README.md").write_text(readme)


if __name__ == "__main__":
    sys.exit(main())
