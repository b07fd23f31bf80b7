"""Host side of the renderer: ``make_scene`` reads a model's static drawing state into a ``Scene``.

A ``Scene`` holds numpy arrays (float32 unless noted; lengths in metres, colours in [0, 1]): the
drawn geoms and sites grouped by primitive type, their per-element tables (one row each), the
camera's pixel rays in the camera frame, the planes' mipmapped textures, the lights and
headlight, and the skybox as a colour per elevation (``SKY_NODES`` nodes from -90 to 90
degrees). What is drawn and how is described in ``delayjax.envs.render``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from delayjax.envs.raycast import PRIMITIVES

GEOM = int(mujoco.mjtObj.mjOBJ_GEOM)
SITE = int(mujoco.mjtObj.mjOBJ_SITE)
BACKGROUND = -1

_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)
_DEFAULT_SPECULAR, _DEFAULT_SHININESS = 0.5, 0.5  # MuJoCo's material defaults
_VISIBLE_GROUPS = 3  # mjv_defaultOption draws geom and site groups 0, 1 and 2
SKY_NODES = 64
_PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
FIXED = int(mujoco.mjtCamLight.mjCAMLIGHT_FIXED)
TRACK = int(mujoco.mjtCamLight.mjCAMLIGHT_TRACK)
TRACKCOM = int(mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM)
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
    sky: np.ndarray  # float32 [SKY_NODES, 3]: background at elevations -90..90 degrees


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
    """Skybox colour [SKY_NODES, 3] by elevation, averaged over azimuth; black without one."""
    (skyboxes,) = np.nonzero(m.tex_type == mujoco.mjtTexture.mjTEXTURE_SKYBOX)
    if skyboxes.size == 0:
        return np.zeros((SKY_NODES, 3), np.float32)
    image = _image(m, skyboxes[0])
    side = image.shape[1]
    faces = image.reshape(-1, side, side, 3)[:, ::4, ::4]  # GL cube-map order +x -x +y -y +z -z
    u = 2 * (np.arange(0, side, 4) + 0.5) / side - 1
    uu, vv = np.meshgrid(u, -u)  # texture rows run down the side faces
    around = np.arctan2(vv, np.hypot(1, uu))
    top = np.arctan2(1, np.hypot(uu, vv))
    # MuJoCo turns the cube's +y face (index 2) to world +z.
    elevation = np.stack([around, around, top, -top, around, around])
    scaled = (elevation + np.pi / 2) / np.pi * (SKY_NODES - 1)
    bins = np.clip(np.rint(scaled), 0, SKY_NODES - 1).astype(int).ravel()
    sums = np.zeros((SKY_NODES, 3))
    np.add.at(sums, bins, faces.reshape(-1, 3))
    counts = np.bincount(bins, minlength=SKY_NODES)
    (filled,) = np.nonzero(counts)
    sky = sums[filled] / counts[filled, None]
    nodes = np.arange(SKY_NODES)
    return np.stack([np.interp(nodes, filled, sky[:, k]) for k in range(3)], -1).astype(np.float32)


def _light(m: mujoco.MjModel, i: int) -> Light:
    mode, kind = int(m.light_mode[i]), int(m.light_type[i])
    if mode not in (FIXED, TRACK, TRACKCOM):
        raise NotImplementedError(f"light {i}: mode {mode} (a target mode) is unsupported")
    if kind not in (_SPOT, _DIRECTIONAL):
        raise NotImplementedError(f"light {i}: type {kind} (point or image) is unsupported")
    pos = {FIXED: m.light_pos, TRACK: m.light_pos0, TRACKCOM: m.light_poscom0}[mode][i]
    direction = (m.light_dir if mode == FIXED else m.light_dir0)[i]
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
