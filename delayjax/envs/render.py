"""On-device pixels of a MuJoCo scene by analytic ray casting, in JAX (float32).

``make_scene(mj_model, camera=..., height=..., width=...)`` reads everything static on the host:
which geoms and sites MuJoCo's default visual options draw (``mjv_defaultOption``: groups 0-2,
negative groups as group 0; nothing whose final rgba has alpha 0), grouped by primitive type so
that only the intersection code a model needs is traced; their sizes and colours (``mat_rgba``
where a material is set, replaced by the element's own rgba where that is not the default
``(.5, .5, .5, 1)``, as ``mjv_updateScene`` does); the 2D textures of planes (the checker floor)
as mipmaps; the camera's pixel rays; the lights and headlight; the skybox, averaged into a
colour per elevation.

``render_rgb(scene, data)`` and ``render_ids(scene, data)`` take one unbatched ``mjx.Data``
after kinematics and ``camlight`` (vmap them for batches). They read the camera pose
(``cam_xpos, cam_xmat``) and the drawn elements' poses (``geom_xpos, geom_xmat, site_xpos,
site_xmat``); lights on moving bodies also read ``xpos, xmat`` (mode fixed) or ``subtree_com``
(trackcom, e.g. walker's). Each pixel's ray leaves a pinhole camera through the pixel centre;
the camera looks along its ``-z`` axis with ``y`` up and a vertical field of view ``cam_fovy``;
image row 0 is the top, as ``mujoco.Renderer.render()`` returns it.

Shading follows MuJoCo's fixed-function OpenGL lighting: ambient, Lambert diffuse and
Blinn-Phong specular terms from the headlight (a directional light along the view) and the
model's directional and spot lights (cone, exponent, attenuation), over the element's colour,
times the trilinearly mipmapped texel on textured planes. Not modelled: shadows, reflections
(the floor's ``reflectance``), transparency (alpha in (0, 1) is drawn opaque), fog and haze,
anti-aliasing, the skybox's random marks (averaged in), and meshes, height fields and other
non-primitive geoms (``make_scene`` raises for visible ones).

Cost: O(pixels x drawn elements) for the intersections, then O(pixels x (lights + primitive
types)) to shade the nearest hit; no data-dependent control flow.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from delayjax.envs.raycast import PRIMITIVES, dot, unit

if TYPE_CHECKING:
    from mujoco import mjx

GEOM = int(mujoco.mjtObj.mjOBJ_GEOM)
SITE = int(mujoco.mjtObj.mjOBJ_SITE)
BACKGROUND = -1

_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)
_DEFAULT_SPECULAR, _DEFAULT_SHININESS = 0.5, 0.5  # MuJoCo's material defaults
_VISIBLE_GROUPS = 3  # mjv_defaultOption draws geom and site groups 0, 1 and 2
_SKY_NODES = 64
_PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
_FIXED = int(mujoco.mjtCamLight.mjCAMLIGHT_FIXED)
_TRACK = int(mujoco.mjtCamLight.mjCAMLIGHT_TRACK)
_TRACKCOM = int(mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM)
_SPOT = int(mujoco.mjtLightType.mjLIGHT_SPOT)
_DIRECTIONAL = int(mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)


@dataclass(frozen=True, eq=False)
class Group:
    """Drawn elements of one kind (``GEOM`` or ``SITE``) and one primitive type (mjtGeom)."""

    objtype: int
    geomtype: int
    ids: np.ndarray  # int32 [n]: rows of data.geom_xpos or data.site_xpos
    size: np.ndarray  # float32 [n, 3], metres


@dataclass(frozen=True, eq=False)
class Light:
    """A model light. ``pos``/``dir`` are in the body frame (mode fixed) or world-aligned offsets
    from the body (track) or from the body's subtree centre of mass (trackcom)."""

    directional: bool
    mode: int  # mjtCamLight
    body: int
    pos: np.ndarray  # float32 [3], metres
    dir: np.ndarray  # float32 [3], unit
    ambient: np.ndarray  # float32 [3]
    diffuse: np.ndarray  # float32 [3]
    specular: np.ndarray  # float32 [3]
    cos_cutoff: float  # spot lights: dark beyond this angle from ``dir``
    exponent: float  # spot lights: intensity cos(angle) ** exponent inside the cone
    attenuation: np.ndarray  # float32 [3]: intensity 1 / (a0 + a1 d + a2 d^2) at distance d


@dataclass(frozen=True, eq=False)
class Texture:
    """A 2D texture's mipmaps: level ``l`` is ``texels[offset : offset + rows * cols]``, rows
    first, each texel the mean of a ``2^l x 2^l`` block of the image."""

    texels: np.ndarray  # float32 [total, 3] in [0, 1]
    levels: np.ndarray  # int32 [n_levels, 3]: offset, rows, cols


@dataclass(frozen=True, eq=False)
class Scene:
    """Everything static about one camera's frames of a model; a closure constant under jit.

    The per-element tables have one row per drawn element, the ``groups`` concatenated in order.
    """

    height: int
    width: int
    camera: int
    rays: np.ndarray  # float32 [height * width, 3]: unit pixel rays in the camera frame
    pixel_angle: float  # radians subtended by one pixel (vertically)
    groups: tuple[Group, ...]
    objtype: np.ndarray  # int32 [m]
    objid: np.ndarray  # int32 [m]
    geomtype: np.ndarray  # int32 [m]
    size: np.ndarray  # float32 [m, 3]
    rgb: np.ndarray  # float32 [m, 3] in [0, 1]
    emission: np.ndarray  # float32 [m]
    specular: np.ndarray  # float32 [m]
    shininess: np.ndarray  # float32 [m]: Blinn-Phong exponent
    texture: np.ndarray  # int32 [m]: index into ``textures``, -1 for none
    texscale: np.ndarray  # float32 [m, 2]: texture periods per metre along local x and y
    textures: tuple[Texture, ...]
    lights: tuple[Light, ...]
    headlight: np.ndarray  # float32 [3, 3]: ambient, diffuse, specular rows (zeros if off)
    sky: np.ndarray  # float32 [_SKY_NODES, 3]: background at elevations -90..90 degrees


# ----------------------------------------------------------------------------- host: the scene


def _visible(group: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    # Negative groups are drawn as group 0; groups past mjNGROUP never (checked on mjv).
    return (np.maximum(group, 0) < _VISIBLE_GROUPS) & (alpha > 0)


def _by_material(values: np.ndarray, matid: np.ndarray) -> np.ndarray:
    """``values[matid]`` [n, ...], zeros for elements without a material (``matid`` -1)."""
    padded = np.concatenate([values, np.zeros((1, *values.shape[1:]), values.dtype)])
    return padded[np.where(matid >= 0, matid, len(values))]


def _final_rgba(m: mujoco.MjModel, rgba: np.ndarray, matid: np.ndarray) -> np.ndarray:
    """Colours [n, 4] as drawn: the material's, unless the element's own rgba is not default."""
    material = np.where((matid >= 0)[:, None], _by_material(m.mat_rgba, matid), rgba)
    own = np.any(rgba != _DEFAULT_RGBA, axis=1)
    return np.where(own[:, None], rgba, material).astype(np.float32)


def _elements(m: mujoco.MjModel, objtype: int) -> dict[str, np.ndarray]:
    """Drawn geoms or sites: ids, types, sizes, final rgba and material ids, all [n, ...]."""
    prefix = "geom" if objtype == GEOM else "site"
    matid = getattr(m, f"{prefix}_matid")
    rgba = _final_rgba(m, getattr(m, f"{prefix}_rgba"), matid)
    ids = np.nonzero(_visible(getattr(m, f"{prefix}_group"), rgba[:, 3]))[0]
    types = getattr(m, f"{prefix}_type")[ids].astype(np.int32)
    unsupported = sorted(set(types.tolist()) - set(PRIMITIVES))
    if unsupported:
        raise NotImplementedError(f"visible {prefix}s of mjtGeom types {unsupported}")
    return {
        "objtype": np.full(len(ids), objtype, np.int32),
        "ids": ids.astype(np.int32),
        "type": types,
        "size": getattr(m, f"{prefix}_size")[ids].astype(np.float32),
        "rgba": rgba[ids],
        "matid": matid[ids],
    }


def _pixel_rays(m: mujoco.MjModel, camera: int, height: int, width: int) -> np.ndarray:
    """Unit rays [height * width, 3] through the pixel centres, in the camera frame."""
    if m.cam_projection[camera] != mujoco.mjtProjection.mjPROJ_PERSPECTIVE:
        raise NotImplementedError("only perspective cameras are supported")
    if np.any(m.cam_sensorsize[camera] > 0):
        raise NotImplementedError("cameras defined by sensor size and intrinsics are unsupported")
    half = math.tan(math.radians(m.cam_fovy[camera]) / 2)
    y = (1 - 2 * (np.arange(height) + 0.5) / height) * half
    x = (2 * (np.arange(width) + 0.5) / width - 1) * half * width / height
    xx, yy = np.meshgrid(x, y)
    rays = np.stack([xx, yy, -np.ones_like(xx)], -1).reshape(-1, 3)
    return (rays / np.linalg.norm(rays, axis=-1, keepdims=True)).astype(np.float32)


def _image(m: mujoco.MjModel, texid: int) -> np.ndarray:
    """Texture ``texid`` as float [rows, cols, 3] in [0, 1]."""
    h, w, c = m.tex_height[texid], m.tex_width[texid], m.tex_nchannel[texid]
    data = m.tex_data[m.tex_adr[texid] : m.tex_adr[texid] + h * w * c].reshape(h, w, c)
    return data[..., :3] / 255.0


def _block_mean(image: np.ndarray, block: int) -> np.ndarray:
    """Means of ``block x block`` tiles of ``image`` [rows, cols, 3] (partial tiles at the end)."""
    rows = np.arange(image.shape[0]) // block
    cols = np.arange(image.shape[1]) // block
    sums = np.zeros((rows[-1] + 1, cols[-1] + 1, 3))
    np.add.at(sums, (rows[:, None], cols[None, :]), image)
    counts = np.bincount(rows)[:, None, None] * np.bincount(cols)[None, :, None]
    return sums / counts


def _texture(m: mujoco.MjModel, texid: int) -> Texture:
    image = _image(m, texid)
    mips = [image]
    while max(mips[-1].shape[:2]) > 1:
        mips.append(_block_mean(image, 2 ** len(mips)))
    sizes = np.array([mip.shape[0] * mip.shape[1] for mip in mips])
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    levels = np.array([[o, *mip.shape[:2]] for o, mip in zip(offsets, mips, strict=True)])
    texels = np.concatenate([mip.reshape(-1, 3) for mip in mips])
    return Texture(texels.astype(np.float32), levels.astype(np.int32))


def _plane_texture(m: mujoco.MjModel, geomtype: int, matid: int, size: np.ndarray):
    """(texture id, periods per metre [2]) of a plane's 2D rgb texture, or (-1, zeros)."""
    none = -1, np.zeros(2, np.float32)
    if geomtype != _PLANE or matid < 0:
        return none
    texid = m.mat_texid[matid, mujoco.mjtTextureRole.mjTEXROLE_RGB]
    if texid < 0 or m.tex_type[texid] != mujoco.mjtTexture.mjTEXTURE_2D:
        return none
    repeat = m.mat_texrepeat[matid]
    # Measured on MuJoCo's renderer: texuniform gives repeat / 2 periods per metre, otherwise
    # repeat periods across the plane (an unbounded plane, size 0, counts as 2 m wide).
    span = 2 if m.mat_texuniform[matid] else np.where(size > 0, 2 * size, 2)
    return int(texid), (repeat / span).astype(np.float32)


def _sky(m: mujoco.MjModel) -> np.ndarray:
    """Skybox colour [_SKY_NODES, 3] by elevation, averaged over azimuth; black without one."""
    (skyboxes,) = np.nonzero(m.tex_type == mujoco.mjtTexture.mjTEXTURE_SKYBOX)
    if skyboxes.size == 0:
        return np.zeros((_SKY_NODES, 3), np.float32)
    image = _image(m, skyboxes[0])
    side = image.shape[1]
    faces = image.reshape(-1, side, side, 3)[:, ::4, ::4]  # GL cube-map order +x -x +y -y +z -z
    u = 2 * (np.arange(0, side, 4) + 0.5) / side - 1
    uu, vv = np.meshgrid(u, -u)  # texture rows run down the side faces
    around = np.arctan2(vv, np.hypot(1, uu))
    top = np.arctan2(1, np.hypot(uu, vv))
    # MuJoCo turns the cube's +y face (index 2) to world +z.
    elevation = np.stack([around, around, top, -top, around, around])
    scaled = (elevation + np.pi / 2) / np.pi * (_SKY_NODES - 1)
    bins = np.clip(np.rint(scaled), 0, _SKY_NODES - 1).astype(int).ravel()
    sums = np.zeros((_SKY_NODES, 3))
    np.add.at(sums, bins, faces.reshape(-1, 3))
    counts = np.bincount(bins, minlength=_SKY_NODES)
    (filled,) = np.nonzero(counts)
    sky = sums[filled] / counts[filled, None]
    nodes = np.arange(_SKY_NODES)
    return np.stack([np.interp(nodes, filled, sky[:, k]) for k in range(3)], -1).astype(np.float32)


def _light(m: mujoco.MjModel, i: int) -> Light:
    mode, kind = int(m.light_mode[i]), int(m.light_type[i])
    if mode not in (_FIXED, _TRACK, _TRACKCOM):
        raise NotImplementedError(f"light {i}: mode {mode} (a target mode) is unsupported")
    if kind not in (_SPOT, _DIRECTIONAL):
        raise NotImplementedError(f"light {i}: type {kind} (point or image) is unsupported")
    pos = {_FIXED: m.light_pos, _TRACK: m.light_pos0, _TRACKCOM: m.light_poscom0}[mode][i]
    direction = (m.light_dir if mode == _FIXED else m.light_dir0)[i]
    return Light(
        directional=kind == _DIRECTIONAL,
        mode=mode,
        body=int(m.light_bodyid[i]),
        pos=pos.astype(np.float32),
        dir=(direction / np.linalg.norm(direction)).astype(np.float32),
        ambient=m.light_ambient[i].astype(np.float32),
        diffuse=m.light_diffuse[i].astype(np.float32),
        specular=m.light_specular[i].astype(np.float32),
        cos_cutoff=math.cos(math.radians(m.light_cutoff[i])),
        exponent=float(m.light_exponent[i]),
        attenuation=m.light_attenuation[i].astype(np.float32),
    )


def _material(m: mujoco.MjModel, values: np.ndarray, matid: np.ndarray, default: float):
    return np.where(matid >= 0, _by_material(values, matid), default).astype(np.float32)


def make_scene(
    mj_model: mujoco.MjModel, *, camera: int = 0, height: int = 64, width: int = 64
) -> Scene:
    """The static part of ``camera``'s ``height x width`` frames of ``mj_model`` (module doc).

    Raises:
      ValueError: for a camera index out of range or a non-positive image size.
      NotImplementedError: for visible non-primitive geoms or sites, orthographic or
        intrinsics-defined cameras, target-mode lights and point or image lights.
    """
    m = mj_model
    if not 0 <= camera < m.ncam:
        raise ValueError(f"camera {camera} out of range for a model with {m.ncam} cameras")
    if height <= 0 or width <= 0:
        raise ValueError(f"image size must be positive, got {height}x{width}")
    groups, parts = [], []
    for objtype in (GEOM, SITE):
        elements = _elements(m, objtype)
        for geomtype in sorted(set(elements["type"].tolist())):
            part = {key: value[elements["type"] == geomtype] for key, value in elements.items()}
            groups.append(Group(objtype, geomtype, part["ids"], part["size"]))
            parts.append(part)
    # With nothing drawn, the (empty) site table keeps the columns' shapes and dtypes.
    table = {key: np.concatenate([p[key] for p in parts] or [elements[key]]) for key in elements}
    planes = [
        _plane_texture(m, t, k, s[:2])
        for t, k, s in zip(table["type"], table["matid"], table["size"], strict=True)
    ]
    texids = sorted({texid for texid, _ in planes if texid >= 0})
    headlight = m.vis.headlight
    return Scene(
        height=height,
        width=width,
        camera=camera,
        rays=_pixel_rays(m, camera, height, width),
        pixel_angle=2 * math.tan(math.radians(m.cam_fovy[camera]) / 2) / height,
        groups=tuple(groups),
        objtype=table["objtype"],
        objid=table["ids"],
        geomtype=table["type"],
        size=table["size"],
        rgb=table["rgba"][:, :3],
        emission=_material(m, m.mat_emission, table["matid"], 0.0),
        specular=_material(m, m.mat_specular, table["matid"], _DEFAULT_SPECULAR),
        shininess=128 * _material(m, m.mat_shininess, table["matid"], _DEFAULT_SHININESS),
        texture=np.array([texids.index(t) if t >= 0 else -1 for t, _ in planes], np.int32),
        texscale=np.array([scale for _, scale in planes], np.float32).reshape(-1, 2),
        textures=tuple(_texture(m, texid) for texid in texids),
        lights=tuple(_light(m, i) for i in np.nonzero(m.light_active)[0]),
        headlight=np.stack([headlight.ambient, headlight.diffuse, headlight.specular]).astype(
            np.float32
        )
        * bool(headlight.active),
        sky=_sky(m),
    )


# ---------------------------------------------------------------------------- device: a frame


def _f32(x: jax.Array) -> jax.Array:
    return jnp.asarray(x, jnp.float32)


def _apply(mat: jax.Array, v: jax.Array) -> jax.Array:
    """``mat @ v`` for stacks of 3x3 matrices [..., 3, 3] and vectors [..., 3], elementwise."""
    return mat[..., 0] * v[..., :1] + mat[..., 1] * v[..., 1:2] + mat[..., 2] * v[..., 2:]


def _apply_transposed(mat: jax.Array, v: jax.Array) -> jax.Array:
    """``mat.T @ v`` (world to local for a rotation ``mat``), elementwise."""
    return mat[..., 0, :] * v[..., :1] + mat[..., 1, :] * v[..., 1:2] + mat[..., 2, :] * v[..., 2:]


def _camera(scene: Scene, data: mjx.Data) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Camera position [3], rotation [3, 3] (columns: camera axes) and world rays [R, 3]."""
    origin = _f32(data.cam_xpos[scene.camera])
    rotation = _f32(data.cam_xmat[scene.camera]).reshape(3, 3)
    return origin, rotation, _apply(rotation, jnp.asarray(scene.rays))


def _poses(scene: Scene, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
    """Positions [m, 3] and rotations [m, 3, 3] of the drawn elements, in table order."""
    pos, mat = [], []
    for group in scene.groups:
        geom = group.objtype == GEOM
        pos.append(_f32((data.geom_xpos if geom else data.site_xpos)[group.ids]))
        mat.append(_f32((data.geom_xmat if geom else data.site_xmat)[group.ids]).reshape(-1, 3, 3))
    return jnp.concatenate(pos), jnp.concatenate(mat)


def _min_and_argmin(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Minimum over axis 0 of ``x`` [n, ...] and its first index, int32, in one reduction (so
    that XLA computes ``x`` once for both)."""

    def smaller(a, b):
        (a_value, a_index), (b_value, b_index) = a, b
        take_b = (b_value < a_value) | ((b_value == a_value) & (b_index < a_index))
        return jnp.where(take_b, b_value, a_value), jnp.where(take_b, b_index, a_index)

    index = jax.lax.broadcasted_iota(jnp.int32, x.shape, 0)
    init = (jnp.array(jnp.inf, x.dtype), jnp.array(0, jnp.int32))
    return jax.lax.reduce((x, index), init, smaller, (0,))


def _nearest(
    scene: Scene, origin: jax.Array, rays: jax.Array, pos: jax.Array, mat: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Distance [R] to the nearest drawn surface along each ray (inf: none) and its row [R]."""
    # All rays share the pinhole: one local origin per element, local rays per element and ray.
    local_origin = _apply_transposed(mat, origin - pos)[:, None]
    local_rays = _apply_transposed(mat[:, None], rays[None])
    best = jnp.full(rays.shape[0], jnp.inf)
    row = jnp.zeros(rays.shape[0], jnp.int32)
    start = 0
    for group in scene.groups:
        stop = start + len(group.ids)
        distance_fn, _ = PRIMITIVES[group.geomtype]
        size = jnp.asarray(group.size)[:, None]
        distance = distance_fn(local_origin[start:stop], local_rays[start:stop], size)
        nearest, index = _min_and_argmin(distance)
        closer = nearest < best
        best = jnp.where(closer, nearest, best)
        row = jnp.where(closer, start + index, row)
        start = stop
    return best, row


@dataclass(frozen=True)
class _Hits:
    """The camera's rays and what they hit first; ``row`` is None for a scene with no elements."""

    origin: jax.Array  # [3]
    rotation: jax.Array  # [3, 3], columns: camera axes
    rays: jax.Array  # [R, 3], unit, world frame
    distance: jax.Array  # [R], metres, inf where nothing is hit
    row: jax.Array | None  # [R] int32, element table row of the nearest hit
    pos: jax.Array | None  # [m, 3]
    mat: jax.Array | None  # [m, 3, 3]


def _hits(scene: Scene, data: mjx.Data) -> _Hits:
    origin, rotation, rays = _camera(scene, data)
    if not scene.groups:
        none = jnp.full(rays.shape[0], jnp.inf)
        return _Hits(origin, rotation, rays, none, None, None, None)
    pos, mat = _poses(scene, data)
    distance, row = _nearest(scene, origin, rays, pos, mat)
    return _Hits(origin, rotation, rays, distance, row, pos, mat)


def render_ids(scene: Scene, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
    """Object type and id of the nearest drawn element per pixel, int32 [height, width] each.

    Types are ``GEOM`` (5) or ``SITE`` (6); both are -1 where the ray hits nothing, as in
    MuJoCo's segmentation rendering.
    """
    hits = _hits(scene, data)
    shape = (scene.height, scene.width)
    if hits.row is None:
        return jnp.full(shape, BACKGROUND, jnp.int32), jnp.full(shape, BACKGROUND, jnp.int32)
    hit = jnp.isfinite(hits.distance)
    objtype = jnp.where(hit, jnp.asarray(scene.objtype)[hits.row], BACKGROUND)
    objid = jnp.where(hit, jnp.asarray(scene.objid)[hits.row], BACKGROUND)
    return objtype.reshape(shape), objid.reshape(shape)


_ROW_FIELDS = (
    "size",
    "rgb",
    "emission",
    "specular",
    "shininess",
    "texscale",
    "geomtype",
    "texture",
)


def _rows(scene: Scene, hits: _Hits) -> dict[str, jax.Array]:
    """Each hit element's static attributes and pose ([R, ...] each), from two row gathers."""
    tables = [np.reshape(getattr(scene, key), (len(scene.objid), -1)) for key in _ROW_FIELDS]
    widths = np.cumsum([table.shape[1] for table in tables])[:-1]
    packed = jnp.asarray(np.concatenate(tables, 1).astype(np.float32))[hits.row]
    rows = dict(zip(_ROW_FIELDS, jnp.split(packed, widths, axis=1), strict=True))
    for key in ("emission", "specular", "shininess"):
        rows[key] = rows[key][:, 0]
    for key in ("geomtype", "texture"):
        rows[key] = rows[key][:, 0].astype(jnp.int32)
    pose = jnp.concatenate([hits.pos, hits.mat.reshape(-1, 9)], 1)[hits.row]
    rows["pos"], rows["mat"] = pose[:, :3], pose[:, 3:].reshape(-1, 3, 3)
    return rows


def _surface_normals(scene: Scene, local: jax.Array, rows: dict[str, jax.Array]) -> jax.Array:
    """Local outward unit normals [R, 3] at the hit elements' surface points ``local`` [R, 3]."""
    normal = jnp.zeros_like(local)
    for t in sorted({group.geomtype for group in scene.groups}):
        _, normal_fn = PRIMITIVES[t]
        normal = jnp.where((rows["geomtype"] == t)[:, None], normal_fn(local, rows["size"]), normal)
    return normal


def _mip_texel(texture: Texture, level: jax.Array, u: jax.Array, v: jax.Array) -> jax.Array:
    """Texels [R, 3] of mip ``level`` [R] at periodic texture coordinates ``u, v`` [R]."""
    offset, rows, cols = jnp.moveaxis(jnp.asarray(texture.levels)[level], -1, 0)
    col = jnp.clip(jnp.floor((u - jnp.floor(u)) * cols).astype(jnp.int32), 0, cols - 1)
    line = jnp.clip(jnp.floor((v - jnp.floor(v)) * rows).astype(jnp.int32), 0, rows - 1)
    return jnp.asarray(texture.texels)[offset + line * cols + col]


def _texel(texture: Texture, u: jax.Array, v: jax.Array, texels_per_pixel: jax.Array) -> jax.Array:
    """Trilinear-mipmapped colour [R, 3] at ``u, v`` [R], the level chosen as OpenGL does from
    the pixel's footprint, in texels of the finest level."""
    top = len(texture.levels) - 1
    lod = jnp.clip(jnp.log2(jnp.maximum(texels_per_pixel, 1.0)), 0, top)
    fine = jnp.floor(lod).astype(jnp.int32)
    blend = (lod - fine)[:, None]
    coarse = jnp.minimum(fine + 1, top)
    return (1 - blend) * _mip_texel(texture, fine, u, v) + blend * _mip_texel(texture, coarse, u, v)


def _albedo(
    scene: Scene,
    local: jax.Array,
    rows: dict[str, jax.Array],
    distance: jax.Array,
    slant: jax.Array,
) -> jax.Array:
    """Surface colour [R, 3]: the element's colour, times the texel on textured planes.

    ``distance`` [R] is the ray length in metres and ``slant`` [R] |cos| of the angle between
    ray and normal, which set the pixel's footprint on the texture.
    """
    rgb, half, scale = rows["rgb"], rows["size"][:, :2], rows["texscale"]
    # Measured on MuJoCo's renderer: columns run from the plane's -x edge, rows from its +y edge.
    u = (local[:, 0] + half[:, 0]) * scale[:, 0]
    v = (half[:, 1] - local[:, 1]) * scale[:, 1]
    metres = distance * scene.pixel_angle / jnp.maximum(slant, 1e-3)
    for k, texture in enumerate(scene.textures):
        _, height, width = texture.levels[0]
        per_pixel = metres * jnp.maximum(scale[:, 0] * width, scale[:, 1] * height)
        textured = (rows["texture"] == k)[:, None]
        rgb = jnp.where(textured, rgb * _texel(texture, u, v, per_pixel), rgb)
    return rgb


def _light_pose(light: Light, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
    """World position [3] and unit direction [3] of a model light."""
    pos, direction = jnp.asarray(light.pos), jnp.asarray(light.dir)
    if light.mode == _FIXED:
        if light.body == 0:
            return pos, direction
        xmat = _f32(data.xmat[light.body]).reshape(3, 3)
        return _f32(data.xpos[light.body]) + xmat @ pos, xmat @ direction
    anchor = data.xpos if light.mode == _TRACK else data.subtree_com
    return _f32(anchor[light.body]) + pos, direction


def _power(x: jax.Array, exponent: float | jax.Array) -> jax.Array:
    """``x ** exponent``, by repeated multiplication when ``exponent`` is a static integer."""
    if isinstance(exponent, float | int) and float(exponent).is_integer():
        return x ** int(exponent)
    return x**exponent


def _reflected(
    normal: jax.Array,
    to_light: jax.Array,
    to_eye: jax.Array,
    albedo: jax.Array,
    specular: jax.Array,
    shininess: float | jax.Array,
    diffuse: jax.Array,
    shine: jax.Array,
) -> jax.Array:
    """Diffuse plus specular light [R, 3] toward the eye from one unit-intensity light of
    ``diffuse`` and ``shine`` (specular) colour [3], for unit vectors [R, 3]."""
    cos_in = dot(normal, to_light)
    cos_half = jnp.maximum(dot(normal, unit(to_light + to_eye)), 0.0)
    highlight = jnp.where(cos_in > 0, _power(cos_half, shininess), 0.0) * specular
    return jnp.maximum(cos_in, 0.0)[:, None] * diffuse * albedo + highlight[:, None] * shine


def _incoming(light: Light, data: mjx.Data, point: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Unit directions [R, 3] toward ``light`` from ``point`` [R, 3] and its intensity [R]."""
    pos, direction = _light_pose(light, data)
    if light.directional:
        return jnp.broadcast_to(-direction, point.shape), jnp.ones(point.shape[0])
    offset = pos - point
    dist = jnp.sqrt(dot(offset, offset))
    to_light = offset / dist[:, None]
    cos_axis = -dot(to_light, direction)
    inside = cos_axis >= light.cos_cutoff
    spot = jnp.where(inside, _power(jnp.maximum(cos_axis, 0.0), light.exponent), 0.0)
    a0, a1, a2 = (float(a) for a in light.attenuation)
    return to_light, spot / (a0 + a1 * dist + a2 * dist * dist)


def _shade(
    scene: Scene,
    data: mjx.Data,
    rotation: jax.Array,
    point: jax.Array,
    normal: jax.Array,
    albedo: jax.Array,
    rows: dict[str, jax.Array],
) -> jax.Array:
    """Lit colour [R, 3] of surface points [R, 3] with world normals [R, 3]."""
    # OpenGL's default non-local viewer: the eye direction is the camera's +z everywhere.
    to_eye = jnp.broadcast_to(rotation[:, 2], point.shape)
    reflect = functools.partial(_reflected, normal, to_eye=to_eye, albedo=albedo)
    shared = np.unique(scene.shininess)  # one static exponent where all elements share it
    shininess = float(shared[0]) if len(shared) == 1 else rows["shininess"]
    reflect = functools.partial(reflect, specular=rows["specular"], shininess=shininess)
    ambient, diffuse, shine = (jnp.asarray(v) for v in scene.headlight)
    colour = albedo * (ambient + rows["emission"][:, None])
    colour += reflect(to_eye, diffuse=diffuse, shine=shine)
    for light in scene.lights:
        to_light, intensity = _incoming(light, data, point)
        colour += albedo * jnp.asarray(light.ambient)
        lit = reflect(to_light, diffuse=jnp.asarray(light.diffuse), shine=light.specular)
        colour += intensity[:, None] * lit
    return colour


def _background(scene: Scene, rays: jax.Array) -> jax.Array:
    """Sky colour [R, 3] by ray elevation."""
    elevation = jnp.arcsin(jnp.clip(rays[:, 2], -1.0, 1.0))
    position = (elevation / jnp.pi + 0.5) * (_SKY_NODES - 1)
    low = jnp.clip(jnp.floor(position).astype(jnp.int32), 0, _SKY_NODES - 2)
    blend = (position - low)[:, None]
    sky = jnp.asarray(scene.sky)
    return (1 - blend) * sky[low] + blend * sky[low + 1]


def render_rgb(scene: Scene, data: mjx.Data) -> jax.Array:
    """RGB frame, uint8 [height, width, 3], of ``scene``'s camera in state ``data``."""
    hits = _hits(scene, data)
    colour = _background(scene, hits.rays)
    if hits.row is not None:
        hit = jnp.isfinite(hits.distance)
        distance = jnp.where(hit, hits.distance, 0.0)
        point = hits.origin + distance[:, None] * hits.rays
        rows = _rows(scene, hits)
        local = _apply_transposed(rows["mat"], point - rows["pos"])
        normal = _apply(rows["mat"], _surface_normals(scene, local, rows))
        albedo = _albedo(scene, local, rows, distance, jnp.abs(dot(normal, hits.rays)))
        lit = _shade(scene, data, hits.rotation, point, normal, albedo, rows)
        colour = jnp.where(hit[:, None], lit, colour)
    pixels = jnp.round(jnp.clip(colour, 0.0, 1.0) * 255).astype(jnp.uint8)
    return pixels.reshape(scene.height, scene.width, 3)
