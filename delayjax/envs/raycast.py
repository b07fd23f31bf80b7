"""Ray-primitive intersection in the primitive's own frame, in float32 JAX.

Every primitive is centred at the origin of its local frame, with MuJoCo's geom semantics for
``size`` (metres, the last axis of length 3; unused entries are ignored):

* plane: the ``z = 0`` face with normal ``+z``, half-extents ``size[0], size[1]`` (0: unbounded),
  hit only from the front (``z > 0``) as ``mj_ray`` and the renderer draw it;
* sphere: radius ``size[0]``;
* capsule: radius ``size[0]``, half-length ``size[1]`` of the segment along ``z``;
* ellipsoid: semi-axes ``size``;
* cylinder: radius ``size[0]``, half-height ``size[1]`` along ``z``;
* box: half-sizes ``size``.

``distance(origin, direction, size)`` takes rays ``[..., 3]`` (``direction`` need not be unit)
and returns ``t [...]`` with the first surface point at ``origin + t * direction``, ``t >= 0``,
or ``inf`` for a miss. A ray that starts inside a solid returns its exit point, like
``mujoco.mju_rayGeom``. ``normal(point, size)`` returns the outward unit normal ``[..., 3]`` at a
surface point, so that a renderer can intersect everything first and shade only the winner.
All arguments broadcast against each other.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp

MISS = jnp.inf
_TINY = 1e-30  # stands in for a zero direction component; 1 / _TINY is still finite in float32


# Sums over the 3-vector axis are written out so that XLA fuses them with the elementwise work
# around them instead of emitting small reductions.
def dot(a: jax.Array, b: jax.Array) -> jax.Array:
    """Dot products over the last axis (length 3) of ``a`` and ``b`` (broadcast)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def unit(v: jax.Array) -> jax.Array:
    """``v`` [..., 3] scaled to unit length."""
    return v / jnp.sqrt(dot(v, v))[..., None]


def _keep(t: jax.Array, valid: jax.Array) -> jax.Array:
    """``t`` where it is a valid forward hit, else ``MISS``."""
    return jnp.where(valid & (t >= 0), t, MISS)


def _quadratic_roots(a: jax.Array, b: jax.Array, c: jax.Array):
    """Roots ``t0 <= t1`` of ``a t^2 + 2 b t + c = 0`` (``a > 0``) and whether they are real;
    finite either way, so that points along the ray stay NaN-free."""
    disc = b * b - a * c
    root = jnp.sqrt(jnp.maximum(disc, 0.0))
    return (-b - root) / a, (-b + root) / a, disc >= 0


def _nearest(*ts: jax.Array) -> jax.Array:
    return functools.reduce(jnp.minimum, ts)


def _unit_sphere(origin: jax.Array, direction: jax.Array, radius: jax.Array) -> jax.Array:
    a = dot(direction, direction)
    b = dot(origin, direction)
    c = dot(origin, origin) - radius * radius
    t0, t1, real = _quadratic_roots(a, b, c)
    return _nearest(_keep(t0, real), _keep(t1, real))


def _tube(origin: jax.Array, direction: jax.Array, radius: jax.Array, half: jax.Array):
    """Both crossings of the infinite cylinder ``x^2 + y^2 = r^2`` within ``|z| <= half``."""
    a = direction[..., 0] ** 2 + direction[..., 1] ** 2
    parallel = a < _TINY
    a = jnp.where(parallel, 1.0, a)
    b = origin[..., 0] * direction[..., 0] + origin[..., 1] * direction[..., 1]
    c = origin[..., 0] ** 2 + origin[..., 1] ** 2 - radius * radius
    *roots, real = _quadratic_roots(a, b, c)
    z = [origin[..., 2] + t * direction[..., 2] for t in roots]
    valid = [real & ~parallel & (jnp.abs(zt) <= half) for zt in z]
    return [_keep(t, ok) for t, ok in zip(roots, valid, strict=True)]


def plane_distance(origin: jax.Array, direction: jax.Array, size: jax.Array) -> jax.Array:
    dz = direction[..., 2]
    front = dz < 0
    t = -origin[..., 2] / jnp.where(front, dz, -1.0)
    p = origin[..., :2] + t[..., None] * direction[..., :2]
    half = size[..., :2]
    within = (half <= 0) | (jnp.abs(p) <= half)
    inside = within[..., 0] & within[..., 1]
    return _keep(t, front & inside)


def sphere_distance(origin: jax.Array, direction: jax.Array, size: jax.Array) -> jax.Array:
    return _unit_sphere(origin, direction, size[..., 0])


def ellipsoid_distance(origin: jax.Array, direction: jax.Array, size: jax.Array) -> jax.Array:
    # Scaling space by 1 / size maps the ellipsoid to the unit sphere and keeps t.
    return _unit_sphere(origin / size, direction / size, jnp.ones(()))


def capsule_distance(origin: jax.Array, direction: jax.Array, size: jax.Array) -> jax.Array:
    radius, half = size[..., 0], size[..., 1]
    caps = []
    for sign in (1.0, -1.0):
        centre = jnp.stack([jnp.zeros_like(half), jnp.zeros_like(half), sign * half], -1)
        offset = origin - centre
        *roots, real = _quadratic_roots(
            dot(direction, direction),
            dot(offset, direction),
            dot(offset, offset) - radius * radius,
        )
        for t in roots:
            # Only the cap's outer half lies on the capsule's surface.
            z = origin[..., 2] + t * direction[..., 2]
            caps.append(_keep(t, real & (sign * z >= half)))
    return _nearest(*_tube(origin, direction, radius, half), *caps)


def cylinder_distance(origin: jax.Array, direction: jax.Array, size: jax.Array) -> jax.Array:
    radius, half = size[..., 0], size[..., 1]
    dz = direction[..., 2]
    flat = jnp.abs(dz) < _TINY
    dz = jnp.where(flat, 1.0, dz)
    discs = []
    for sign in (1.0, -1.0):
        t = (sign * half - origin[..., 2]) / dz
        xy = origin[..., :2] + t[..., None] * direction[..., :2]
        rim = xy[..., 0] ** 2 + xy[..., 1] ** 2 <= radius * radius
        discs.append(_keep(t, ~flat & rim))
    return _nearest(*_tube(origin, direction, radius, half), *discs)


def box_distance(origin: jax.Array, direction: jax.Array, size: jax.Array) -> jax.Array:
    inverse = 1.0 / jnp.where(direction == 0, _TINY, direction)
    t1 = (-size - origin) * inverse
    t2 = (size - origin) * inverse
    near, far = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
    enter = jnp.maximum(jnp.maximum(near[..., 0], near[..., 1]), near[..., 2])
    leave = jnp.minimum(jnp.minimum(far[..., 0], far[..., 1]), far[..., 2])
    return _keep(jnp.where(enter >= 0, enter, leave), enter <= leave)


def plane_normal(point: jax.Array, size: jax.Array) -> jax.Array:
    del size
    return jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], point.dtype), point.shape)


def sphere_normal(point: jax.Array, size: jax.Array) -> jax.Array:
    del size
    return unit(point)


def ellipsoid_normal(point: jax.Array, size: jax.Array) -> jax.Array:
    return unit(point / (size * size))


def capsule_normal(point: jax.Array, size: jax.Array) -> jax.Array:
    axis_z = jnp.clip(point[..., 2], -size[..., 1], size[..., 1])
    return unit(point - jnp.stack([jnp.zeros_like(axis_z), jnp.zeros_like(axis_z), axis_z], -1))


def cylinder_normal(point: jax.Array, size: jax.Array) -> jax.Array:
    radial = jnp.hypot(point[..., 0], point[..., 1])
    on_disc = jnp.abs(jnp.abs(point[..., 2]) - size[..., 1]) < jnp.abs(radial - size[..., 0])
    zero = jnp.zeros_like(radial)
    disc = jnp.stack([zero, zero, jnp.sign(point[..., 2])], -1)
    side = (
        jnp.stack([point[..., 0], point[..., 1], zero], -1) / jnp.maximum(radial, _TINY)[..., None]
    )
    return jnp.where(on_disc[..., None], disc, side)


def box_normal(point: jax.Array, size: jax.Array) -> jax.Array:
    # The face a surface point lies on is the one it is nearest to (distance 0).
    face = jnp.argmax(jnp.abs(point) - size, axis=-1)
    return jax.nn.one_hot(face, 3, dtype=point.dtype) * jnp.sign(point)


Distance = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]
Normal = Callable[[jax.Array, jax.Array], jax.Array]

# Keyed by mujoco.mjtGeom: plane 0, sphere 2, capsule 3, ellipsoid 4, cylinder 5, box 6.
PRIMITIVES: dict[int, tuple[Distance, Normal]] = {
    0: (plane_distance, plane_normal),
    2: (sphere_distance, sphere_normal),
    3: (capsule_distance, capsule_normal),
    4: (ellipsoid_distance, ellipsoid_normal),
    5: (cylinder_distance, cylinder_normal),
    6: (box_distance, box_normal),
}
