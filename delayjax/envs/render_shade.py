"""Device side of the renderer, colour: the hit surfaces' normals, texels and lighting.

Each function takes the ``R`` pixels' hits (``[R, ...]`` arrays, float32 JAX, world frame unless
noted) and the static ``Scene``: ``hit_rows`` gathers the hit elements' attributes and poses,
``surface_normals`` and ``surface_albedo`` give their normals and (textured) colours, ``shade``
the fixed-function OpenGL lighting of ``delayjax.envs.render``'s docstring, and ``background``
the sky where nothing is hit. Colours are linear in [0, 1], not yet clipped.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from delayjax.envs.raycast import PRIMITIVES, dot, unit
from delayjax.envs.render_camera import Hits, f32
from delayjax.envs.render_scene import FIXED, SKY_NODES, TRACK, Light, Scene, Texture

if TYPE_CHECKING:
    from mujoco import mjx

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


def hit_rows(scene: Scene, hits: Hits) -> dict[str, jax.Array]:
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


def surface_normals(scene: Scene, local: jax.Array, rows: dict[str, jax.Array]) -> jax.Array:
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


def surface_albedo(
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
    if light.mode == FIXED:
        if light.body == 0:
            return pos, direction
        xmat = f32(data.xmat[light.body]).reshape(3, 3)
        return f32(data.xpos[light.body]) + xmat @ pos, xmat @ direction
    anchor = data.xpos if light.mode == TRACK else data.subtree_com
    return f32(anchor[light.body]) + pos, direction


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


def shade(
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


def background(scene: Scene, rays: jax.Array) -> jax.Array:
    """Sky colour [R, 3] by ray elevation."""
    elevation = jnp.arcsin(jnp.clip(rays[:, 2], -1.0, 1.0))
    position = (elevation / jnp.pi + 0.5) * (SKY_NODES - 1)
    low = jnp.clip(jnp.floor(position).astype(jnp.int32), 0, SKY_NODES - 2)
    blend = (position - low)[:, None]
    sky = jnp.asarray(scene.sky)
    return (1 - blend) * sky[low] + blend * sky[low + 1]
