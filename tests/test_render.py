"""delayjax.envs.render against MuJoCo's own renderer on the dm_control tasks: per-pixel object
identity against segmentation rendering, colours against RGB rendering, and which elements are
drawn against ``mjv_updateScene``; plus the jit/vmap contract of the render functions."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")  # also in conftest.py, for earlier mujoco imports

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from dm_control import suite
from mujoco import mjx

from delayjax import envs
from delayjax.envs import render

TASKS = [tuple(task.split("_", 1)) for task in envs.TASKS]  # (domain, name) pairs
STATES = 4  # per task: an episode reset, then the same episode after 10, 20, 30 random steps
SIZE = 64


def gl_or_skip() -> None:
    try:
        mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 8, 8).close()
    except Exception as error:  # any missing GL backend surfaces differently
        pytest.skip(f"no OpenGL backend for mujoco.Renderer (MUJOCO_GL=osmesa): {error}")


def mujoco_frames(m: mujoco.MjModel, d: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo's RGB [H, W, 3] and segmentation [H, W, 2] (objid, objtype) from camera 0."""
    renderer = mujoco.Renderer(m, SIZE, SIZE)
    try:
        renderer.update_scene(d, camera=0)
        rgb = renderer.render()
        renderer.enable_segmentation_rendering()
        renderer.update_scene(d, camera=0)
        return rgb, renderer.render()
    finally:
        renderer.close()


def stack(datas: list[mjx.Data]) -> mjx.Data:
    return jax.tree.map(lambda *leaves: np.stack(leaves), *datas)


@pytest.fixture(scope="module", params=TASKS, ids=lambda t: "-".join(t))
def task_frames(request):
    """Per task: the model, the drawn-scene list of mjv, MuJoCo's frames and ours [STATES, ...]."""
    gl_or_skip()
    domain, task = request.param
    seed = TASKS.index(request.param)
    env = suite.load(domain, task, task_kwargs={"random": seed})
    spec = env.action_spec()
    rng = np.random.default_rng(seed)
    env.reset()
    m = env.physics.model.ptr
    datas, rgbs, segs = [], [], []
    for i in range(STATES):
        for _ in range(10 * (i > 0)):
            env.step(rng.uniform(spec.minimum, spec.maximum))
        d = env.physics.data.ptr
        mujoco.mj_forward(m, d)
        rgb, seg = mujoco_frames(m, d)
        rgbs.append(rgb)
        segs.append(seg)
        datas.append(mjx.put_data(m, d))
    scene = render.make_scene(m, height=SIZE, width=SIZE)
    both = jax.jit(jax.vmap(lambda d: (render.render_rgb(scene, d), render.render_ids(scene, d))))
    ours_rgb, (objtype, objid) = both(stack(datas))
    return {
        "task": request.param,
        "model": m,
        "scene": scene,
        "datas": datas,
        "mujoco_rgb": np.stack(rgbs),
        "mujoco_seg": np.stack(segs),
        "rgb": np.asarray(ours_rgb),
        "objtype": np.asarray(objtype),
        "objid": np.asarray(objid),
    }


def object_keys(objtype: np.ndarray, objid: np.ndarray) -> np.ndarray:
    return np.where(objtype < 0, -1, objtype * 10_000 + objid)


def mean_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Mean over the objects present in either key map of their intersection over union."""
    objects = np.setdiff1d(np.union1d(a, b), [-1])
    return float(
        np.mean([((a == k) & (b == k)).sum() / ((a == k) | (b == k)).sum() for k in objects])
    )


def test_ids_match_mujoco_segmentation(task_frames):
    f = task_frames
    ours = object_keys(f["objtype"], f["objid"])
    want = object_keys(f["mujoco_seg"][..., 1], f["mujoco_seg"][..., 0])
    ious = [mean_iou(ours[i], want[i]) for i in range(STATES)]
    assert min(ious) >= 0.9, ious
    assert (ours == want).mean() > 0.97
    assert len(np.unique(want)) >= 4  # the frames show several objects and the background


def interior(keys: np.ndarray) -> np.ndarray:
    """Pixels [..., H, W] whose 3x3 neighbourhood shows the same object (no edge pixels)."""
    padded = np.pad(keys, [(0, 0)] * (keys.ndim - 2) + [(1, 1), (1, 1)], mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(padded, (3, 3), axis=(-2, -1))
    return (windows == keys[..., None, None]).all((-2, -1))


# Mean absolute error bound (levels of 255) on pixels inside drawn elements: walker's light
# casts the walker's shadow over the floor and its own limbs, which is not modelled.
INTERIOR_TOLERANCE = {"finger": 5, "walker": 18, "cartpole": 5}


def test_rgb_resembles_mujoco_rendering(task_frames):
    f = task_frames
    error = np.abs(f["rgb"].astype(float) - f["mujoco_rgb"])
    ours = object_keys(f["objtype"], f["objid"])
    want = object_keys(f["mujoco_seg"][..., 1], f["mujoco_seg"][..., 0])
    assert error.mean() < 8  # anti-aliased edges, shadows and reflections included
    assert error[(ours < 0) & (want < 0)].mean() < 4  # the sky, less its random marks
    inside = interior(ours) & interior(want) & (ours == want) & (want >= 0)
    assert error[inside].mean() < INTERIOR_TOLERANCE[f["task"][0]]


def mjv_drawn(m: mujoco.MjModel) -> dict[tuple[int, int], np.ndarray]:
    """(objtype, objid) -> rgb of what mjv_updateScene draws with the default options."""
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    mjv = mujoco.MjvScene(m, maxgeom=1000)
    mujoco.mjv_updateScene(
        m, d, mujoco.MjvOption(), None, mujoco.MjvCamera(), mujoco.mjtCatBit.mjCAT_ALL, mjv
    )
    return {(g.objtype, g.objid): g.rgba[:3] for g in mjv.geoms[: mjv.ngeom]}


def assert_draws_as_mjv(m: mujoco.MjModel, scene: render.Scene) -> None:
    drawn = mjv_drawn(m)
    keys = zip(scene.objtype.tolist(), scene.objid.tolist(), strict=True)
    ours = dict(zip(keys, scene.rgb, strict=True))
    assert set(ours) == set(drawn)
    for key, rgb in ours.items():
        np.testing.assert_allclose(rgb, drawn[key], atol=1e-6, err_msg=str(key))


def test_scene_draws_what_mjv_draws(task_frames):
    assert_draws_as_mjv(task_frames["model"], task_frames["scene"])


def test_render_is_deterministic_and_vmap_matches_single(task_frames):
    f = task_frames
    scene, data = f["scene"], f["datas"][1]
    single = jax.jit(lambda d: render.render_rgb(scene, d))
    first, again = np.asarray(single(data)), np.asarray(single(data))
    assert first.dtype == np.uint8 and first.shape == (SIZE, SIZE, 3)
    np.testing.assert_array_equal(first, again)
    assert first.max() - first.min() > 100  # a lit scene, not a constant image
    assert np.abs(first.astype(int) - f["rgb"][1]).max() <= 1  # fusion may round differently
    objtype, objid = jax.jit(lambda d: render.render_ids(scene, d))(data)
    assert objtype.dtype == objid.dtype == jnp.int32
    np.testing.assert_array_equal(np.asarray(objtype), f["objtype"][1])
    np.testing.assert_array_equal(np.asarray(objid), f["objid"][1])


VISIBILITY_XML = """
<mujoco>
  <asset>
    <material name="m" rgba=".1 .2 .3 1"/>
    <material name="clear" rgba=".1 .2 .3 0"/>
  </asset>
  <worldbody>
    <camera pos="0 -3 0" xyaxes="1 0 0 0 0 1"/>
    <geom type="sphere" size=".1" group="-1"/>
    <geom type="box" size=".1 .2 .3" group="3"/>
    <geom type="sphere" size=".1" group="6"/>
    <geom type="capsule" size=".1 .2" rgba="1 1 1 0"/>
    <geom type="sphere" size=".1" material="m" rgba=".5 .5 .5 0"/>
    <geom type="ellipsoid" size=".1 .2 .3" material="clear"/>
    <geom type="cylinder" size=".1 .2" material="m" rgba=".5 .5 .5 .5"/>
    <geom type="sphere" size=".1" material="m"/>
    <geom type="box" size=".1 .1 .1" material="m" rgba=".4 .5 .5 1"/>
    <geom type="plane" size="1 1 .1" group="2"/>
    <site type="sphere" size=".1" group="-1"/>
    <site type="box" size=".1 .1 .1" group="5"/>
    <site type="capsule" size=".1 .2" material="m"/>
    <site type="sphere" size=".1" material="clear"/>
    <site type="cylinder" size=".1 .2" rgba="1 0 0 0"/>
    <body>
      <joint type="free"/>
      <geom type="box" size=".1 .2 .3" rgba="1 0 0 .001"/>
      <site/>
    </body>
  </worldbody>
</mujoco>
"""


def test_visibility_rules_match_mjv():
    m = mujoco.MjModel.from_xml_string(VISIBILITY_XML)
    assert len(mjv_drawn(m)) == 9  # of 17 elements
    assert_draws_as_mjv(m, render.make_scene(m))


def test_make_scene_errors():
    m = mujoco.MjModel.from_xml_string(VISIBILITY_XML)
    with pytest.raises(ValueError, match="camera 1 out of range"):
        render.make_scene(m, camera=1)
    with pytest.raises(ValueError, match="positive"):
        render.make_scene(m, height=0)
    mesh = mujoco.MjModel.from_xml_string(
        """<mujoco><asset><mesh name="t" vertex="0 0 0 1 0 0 0 1 0 0 0 1"/></asset>
        <worldbody><camera/><geom type="mesh" mesh="t"/></worldbody></mujoco>"""
    )
    with pytest.raises(NotImplementedError, match="types \\[7\\]"):
        render.make_scene(mesh)


def every_primitive_xml(rng: np.random.Generator) -> str:
    """A floor and one geom and one site of every primitive type, randomly sized and turned."""
    kinds = ["sphere", "capsule", "ellipsoid", "cylinder", "box"]
    bodies = []
    for row, element in enumerate(("geom", "site")):
        for col, kind in enumerate(kinds):
            size = " ".join(f"{s:.3f}" for s in rng.uniform(0.08, 0.25, 3))
            quat = " ".join(f"{q:.3f}" for q in rng.normal(size=4))
            pos = f"{0.6 * col - 1.2:.2f} 0 {0.6 * row + 0.3:.2f}"
            bodies.append(
                f'<body pos="{pos}"><{element} type="{kind}" size="{size}" quat="{quat}" '
                f'rgba="{0.2 + 0.15 * col:.2f} .5 .5 1"/></body>'
            )
    return f"""<mujoco><worldbody>
      <light directional="true" dir="0 0 -1"/>
      <camera pos="0 -4 1.5" xyaxes="1 0 0 0 .3 1"/>
      <geom type="plane" size="2 1 .1" rgba=".3 .3 .3 1"/>
      {"".join(bodies)}
    </worldbody></mujoco>"""


@pytest.mark.parametrize("seed", [0, 1])
def test_ids_of_every_primitive_as_geom_and_site(seed):
    gl_or_skip()
    m = mujoco.MjModel.from_xml_string(every_primitive_xml(np.random.default_rng(seed)))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    _, seg = mujoco_frames(m, d)
    scene = render.make_scene(m, height=SIZE, width=SIZE)
    objtype, objid = jax.jit(lambda x: render.render_ids(scene, x))(mjx.put_data(m, d))
    ours = object_keys(np.asarray(objtype), np.asarray(objid))
    want = object_keys(seg[..., 1], seg[..., 0])
    assert len(np.unique(want)) == 12  # background, floor, 5 geoms and 5 sites all in view
    assert mean_iou(ours, want) >= 0.9


def test_a_scene_with_nothing_drawn_shows_the_sky():
    m = mujoco.MjModel.from_xml_string(
        """<mujoco><worldbody><camera xyaxes="1 0 0 0 0 1"/><geom size=".1" group="4"/>
        <site size=".1" rgba="1 1 1 0"/></worldbody></mujoco>"""
    )
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    scene = render.make_scene(m, height=8, width=8)
    data = mjx.put_data(m, d)
    objtype, objid = render.render_ids(scene, data)
    assert (np.asarray(objtype) == -1).all() and (np.asarray(objid) == -1).all()
    np.testing.assert_array_equal(render.render_rgb(scene, data), 0)  # no skybox: black
