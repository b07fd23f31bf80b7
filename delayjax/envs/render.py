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

This module composes the frame; the parts live in ``render_scene`` (the host-side ``Scene``),
``render_camera`` (pixel rays and their first hits) and ``render_shade`` (normals, textures,
lighting, sky), and their public names are re-exported here.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from delayjax.envs.raycast import dot
from delayjax.envs.render_camera import apply, apply_transposed, camera, first_hits
from delayjax.envs.render_scene import (
    BACKGROUND,
    GEOM,
    SITE,
    Group,
    Light,
    Scene,
    Texture,
    make_scene,
)
from delayjax.envs.render_shade import background, hit_rows, shade, surface_albedo, surface_normals

if TYPE_CHECKING:
    from mujoco import mjx

__all__ = [
    "BACKGROUND",
    "GEOM",
    "SITE",
    "Group",
    "Light",
    "Scene",
    "Texture",
    "camera",
    "make_scene",
    "render_ids",
    "render_rgb",
]


def render_ids(scene: Scene, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
    """Object type and id of the nearest drawn element per pixel, int32 [height, width] each.

    Types are ``GEOM`` (5) or ``SITE`` (6); both are -1 where the ray hits nothing, as in
    MuJoCo's segmentation rendering.
    """
    hits = first_hits(scene, data)
    shape = (scene.height, scene.width)
    if hits.row is None:
        return jnp.full(shape, BACKGROUND, jnp.int32), jnp.full(shape, BACKGROUND, jnp.int32)
    hit = jnp.isfinite(hits.distance)
    objtype = jnp.where(hit, jnp.asarray(scene.objtype)[hits.row], BACKGROUND)
    objid = jnp.where(hit, jnp.asarray(scene.objid)[hits.row], BACKGROUND)
    return objtype.reshape(shape), objid.reshape(shape)


def render_rgb(scene: Scene, data: mjx.Data) -> jax.Array:
    """RGB frame, uint8 [height, width, 3], of ``scene``'s camera in state ``data``."""
    hits = first_hits(scene, data)
    colour = background(scene, hits.rays)
    if hits.row is not None:
        hit = jnp.isfinite(hits.distance)
        distance = jnp.where(hit, hits.distance, 0.0)
        point = hits.origin + distance[:, None] * hits.rays
        rows = hit_rows(scene, hits)
        local = apply_transposed(rows["mat"], point - rows["pos"])
        normal = apply(rows["mat"], surface_normals(scene, local, rows))
        albedo = surface_albedo(scene, local, rows, distance, jnp.abs(dot(normal, hits.rays)))
        lit = shade(scene, data, hits.rotation, point, normal, albedo, rows)
        colour = jnp.where(hit[:, None], lit, colour)
    pixels = jnp.round(jnp.clip(colour, 0.0, 1.0) * 255).astype(jnp.uint8)
    return pixels.reshape(scene.height, scene.width, 3)
