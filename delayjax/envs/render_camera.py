"""Device side of the renderer, geometry: camera rays and the first drawn element each one hits.

Works on one unbatched ``mjx.Data`` in float32 JAX. ``camera`` gives the camera's world pose
and its pixel rays (unit, world frame, ``R = height * width`` of them); ``first_hits`` the
distance along each ray to the nearest drawn surface (metres, inf for none) and that element's
row of the ``Scene`` tables, plus every drawn element's pose, for shading.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from delayjax.envs.raycast import PRIMITIVES
from delayjax.envs.render_scene import GEOM, Scene

if TYPE_CHECKING:
    from mujoco import mjx


def f32(x: jax.Array) -> jax.Array:
    """``x`` as a float32 JAX array."""
    return jnp.asarray(x, jnp.float32)


def apply(mat: jax.Array, v: jax.Array) -> jax.Array:
    """``mat @ v`` for stacks of 3x3 matrices [..., 3, 3] and vectors [..., 3], elementwise."""
    return mat[..., 0] * v[..., :1] + mat[..., 1] * v[..., 1:2] + mat[..., 2] * v[..., 2:]


def apply_transposed(mat: jax.Array, v: jax.Array) -> jax.Array:
    """``mat.T @ v`` (world to local for a rotation ``mat``), elementwise."""
    return mat[..., 0, :] * v[..., :1] + mat[..., 1, :] * v[..., 1:2] + mat[..., 2, :] * v[..., 2:]


def camera(scene: Scene, data: mjx.Data) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Camera position [3], rotation [3, 3] (columns: camera axes) and world rays [R, 3]."""
    origin = f32(data.cam_xpos[scene.camera])
    rotation = f32(data.cam_xmat[scene.camera]).reshape(3, 3)
    return origin, rotation, apply(rotation, jnp.asarray(scene.rays))


def _poses(scene: Scene, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
    """Positions [m, 3] and rotations [m, 3, 3] of the drawn elements, in table order."""
    pos, mat = [], []
    for group in scene.groups:
        geom = group.objtype == GEOM
        pos.append(f32((data.geom_xpos if geom else data.site_xpos)[group.ids]))
        mat.append(f32((data.geom_xmat if geom else data.site_xmat)[group.ids]).reshape(-1, 3, 3))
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
    local_origin = apply_transposed(mat, origin - pos)[:, None]
    local_rays = apply_transposed(mat[:, None], rays[None])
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
class Hits:
    """The camera's rays and what they hit first; ``row`` is None for a scene with no elements."""

    origin: jax.Array  # [3]
    rotation: jax.Array  # [3, 3], columns: camera axes
    rays: jax.Array  # [R, 3], unit, world frame
    distance: jax.Array  # [R], metres, inf where nothing is hit
    row: jax.Array | None  # [R] int32, element table row of the nearest hit
    pos: jax.Array | None  # [m, 3]
    mat: jax.Array | None  # [m, 3, 3]


def first_hits(scene: Scene, data: mjx.Data) -> Hits:
    """The camera's rays in state ``data`` and the nearest drawn element along each."""
    origin, rotation, rays = camera(scene, data)
    if not scene.groups:
        none = jnp.full(rays.shape[0], jnp.inf)
        return Hits(origin, rotation, rays, none, None, None, None)
    pos, mat = _poses(scene, data)
    distance, row = _nearest(scene, origin, rays, pos, mat)
    return Hits(origin, rotation, rays, distance, row, pos, mat)
