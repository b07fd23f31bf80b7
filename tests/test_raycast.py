"""delayjax.envs.raycast against C MuJoCo's mju_rayGeom and float64 ray marching, with normals
checked against finite differences of each primitive's implicit function."""

from __future__ import annotations

import zlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from delayjax.envs import raycast

TYPES = {
    "plane": int(mujoco.mjtGeom.mjGEOM_PLANE),
    "sphere": int(mujoco.mjtGeom.mjGEOM_SPHERE),
    "capsule": int(mujoco.mjtGeom.mjGEOM_CAPSULE),
    "ellipsoid": int(mujoco.mjtGeom.mjGEOM_ELLIPSOID),
    "cylinder": int(mujoco.mjtGeom.mjGEOM_CYLINDER),
    "box": int(mujoco.mjtGeom.mjGEOM_BOX),
}
SOLIDS = [name for name in TYPES if name != "plane"]


def rng_for(*key) -> np.random.Generator:
    return np.random.default_rng(zlib.crc32(repr(key).encode()))


def rotation(q: np.ndarray) -> np.ndarray:
    """Rotation matrix [3, 3] of a (not necessarily unit) quaternion ``q`` (w, x, y, z)."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def implicit(name: str, p: np.ndarray, size: np.ndarray) -> np.ndarray:
    """float64 function [...] of local points [..., 3]: negative inside, 0 on the surface; a
    signed distance except for the ellipsoid."""
    r, h = size[..., 0], size[..., 1]
    if name == "sphere":
        return np.linalg.norm(p, axis=-1) - r
    if name == "ellipsoid":
        return np.linalg.norm(p / size, axis=-1) - 1
    if name == "capsule":
        axis = np.zeros_like(p)
        axis[..., 2] = np.clip(p[..., 2], -h, h)
        return np.linalg.norm(p - axis, axis=-1) - r
    if name == "cylinder":
        d = np.stack([np.hypot(p[..., 0], p[..., 1]) - r, np.abs(p[..., 2]) - h], -1)
        return np.minimum(d.max(-1), 0) + np.linalg.norm(np.maximum(d, 0), axis=-1)
    if name == "box":
        d = np.abs(p) - size
        return np.minimum(d.max(-1), 0) + np.linalg.norm(np.maximum(d, 0), axis=-1)
    raise ValueError(name)


def draw_sizes(rng: np.random.Generator, name: str, n: int) -> np.ndarray:
    if name == "plane":
        return np.concatenate([rng.uniform(0.2, 2.0, (n, 2)), np.full((n, 1), 0.1)], 1)
    return rng.uniform(0.05, 1.0, (n, 3))


def half_extents(name: str, size: np.ndarray) -> np.ndarray:
    """Half-sizes [n, 3] of each primitive's local bounding box (planes: flat)."""
    r, h = size[:, :1], size[:, 1:2]
    return {
        "plane": size * [1, 1, 0],
        "sphere": np.repeat(r, 3, 1),
        "capsule": np.concatenate([r, r, r + h], 1),
        "cylinder": np.concatenate([r, r, h], 1),
    }.get(name, size)


def bounding_radius(name: str, size: np.ndarray) -> np.ndarray:
    """A radius [n] around the origin that encloses the primitive."""
    return np.linalg.norm(half_extents(name, size), axis=1)


def thinnest(name: str, size: np.ndarray) -> np.ndarray:
    """The smallest half-extent [n] of each primitive."""
    if name in ("sphere", "capsule"):
        return size[:, 0]
    return size[:, :2].min(1) if name == "cylinder" else size.min(1)


def interior_points(rng, name: str, size: np.ndarray, depth: float) -> np.ndarray:
    """Local points [n, 3] deeper inside than ``depth`` x the primitive's thinnest half-extent."""
    points, todo = np.zeros((len(size), 3)), np.ones(len(size), bool)
    box = half_extents(name, size)
    while todo.any():
        guess = rng.uniform(-1, 1, (len(size), 3)) * box
        deep = todo & (implicit(name, guess, size) < -depth * thinnest(name, size))
        points[deep] = guess[deep]
        todo &= ~deep
    return points


def cases(rng, name: str, n: int):
    """World-frame primitives and rays: ``pos [n, 3], mat [n, 3, 3], size [n, 3], origin [n, 3],
    direction [n, 3]`` and the case kind [n]: 0 aimed near it, 1 through its interior, 2 from
    inside (planes: from behind), 3 surely missing (outside its bounding sphere)."""
    size = draw_sizes(rng, name, n)
    pos = rng.normal(size=(n, 3))
    mat = np.stack([rotation(q) for q in rng.normal(size=(n, 4))])
    kind = rng.integers(0, 3 if name == "plane" else 4, n)
    bound = bounding_radius(name, size)
    start = rng.normal(size=(n, 3))
    start = (
        start
        / np.linalg.norm(start, axis=1, keepdims=True)
        * (bound + rng.uniform(0.1, 3, n))[:, None]
    )
    target = rng.normal(size=(n, 3)) * size.max(1, keepdims=True)
    if name == "plane":  # kind 2: from behind, which never hits
        start[:, 2] = np.where(kind == 2, -1, 1) * np.abs(start[:, 2])
        target = np.concatenate([rng.uniform(-1.5, 1.5, (n, 2)) * size[:, :2], np.zeros((n, 1))], 1)
    else:
        inside = interior_points(rng, name, size, 0.2)
        target = np.where((kind == 1)[:, None], inside, target)
        start = np.where((kind == 2)[:, None], interior_points(rng, name, size, 0.05), start)
    away = np.cross(start, rng.normal(size=(n, 3)))
    away = away / np.linalg.norm(away, axis=1, keepdims=True)
    # Tangent to a sphere of radius ``start`` around the centre, then farther out: no hit.
    target = np.where(
        (kind == 3)[:, None], start + away * (bound + 1)[:, None] + start * 0.5, target
    )
    local_direction = (target - start) * rng.uniform(0.3, 3, (n, 1))  # not unit on purpose
    origin = pos + np.einsum("nij,nj->ni", mat, start)
    direction = np.einsum("nij,nj->ni", mat, local_direction)
    return pos, mat, size, origin, direction, kind


def local_rays(pos, mat, origin, direction):
    return np.einsum("nji,nj->ni", mat, origin - pos), np.einsum("nji,nj->ni", mat, direction)


def ours(name: str, origin, direction, size, dtype=jnp.float64):
    distance_fn, normal_fn = raycast.PRIMITIVES[TYPES[name]]
    args = [jnp.asarray(a, dtype) for a in (origin, direction, size)]
    t = jax.jit(distance_fn)(*args)
    point = args[0] + jnp.where(jnp.isfinite(t), t, 0)[:, None] * args[1]
    return np.asarray(t, np.float64), np.asarray(jax.jit(normal_fn)(point, args[2]), np.float64)


def mujoco_reference(name: str, pos, mat, size, origin, direction):
    """mju_rayGeom distances [n] (inf for a miss) and world normals [n, 3]."""
    t, normals = np.empty(len(pos)), np.zeros((len(pos), 3))
    for i in range(len(pos)):
        t[i] = mujoco.mju_rayGeom(
            pos[i], mat[i].ravel(), size[i], origin[i], direction[i], TYPES[name], normals[i]
        )
    return np.where(t < 0, np.inf, t), normals


def marched(name: str, origin, direction, size, steps: int = 4000) -> np.ndarray:
    """First crossing of the surface along local rays, by sampling the implicit function's sign
    on ``steps`` points and bisecting the first sign change (float64); inf for none."""
    length = np.linalg.norm(direction, axis=1)
    reach = (np.linalg.norm(origin, axis=1) + 2 * np.abs(size).sum(1) + 1) / length
    s = np.linspace(0, 1, steps + 1)[None, :] * reach[:, None]
    f = implicit(name, origin[:, None] + s[..., None] * direction[:, None], size[:, None])
    change = np.signbit(f[:, 1:]) != np.signbit(f[:, :1])
    found = change.any(1)
    first = np.argmax(change, 1)
    lo, hi = s[np.arange(len(s)), first], s[np.arange(len(s)), first + 1]
    inside0 = f[:, 0] < 0
    for _ in range(60):
        mid = (lo + hi) / 2
        at_mid = implicit(name, origin + mid[:, None] * direction, size) < 0
        ahead = at_mid == inside0  # still on the starting side
        lo, hi = np.where(ahead, mid, lo), np.where(ahead, hi, mid)
    return np.where(found, (lo + hi) / 2, np.inf)


@pytest.mark.parametrize("name", list(TYPES))
def test_distance_and_normal_match_mju_raygeom(name):
    rng = rng_for("mju_rayGeom", name)
    pos, mat, size, origin, direction, kind = cases(rng, name, 400)
    want_t, want_n = mujoco_reference(name, pos, mat, size, origin, direction)
    with jax.enable_x64(True):
        t, normal = ours(name, *local_rays(pos, mat, origin, direction), size)
    hit = np.isfinite(want_t)
    assert 0.2 < hit.mean() < 0.9  # the draws exercise both hits and misses
    np.testing.assert_array_equal(np.isfinite(t), hit)
    np.testing.assert_allclose(t[hit], want_t[hit], rtol=1e-9, atol=1e-12)
    world_normal = np.einsum("nij,nj->ni", mat, normal)
    np.testing.assert_allclose(world_normal[hit], want_n[hit], atol=1e-7)
    if name == "plane":
        assert not hit[kind == 2].any()
    else:
        assert hit[kind == 2].all()  # rays from inside leave through the surface
        assert not hit[kind == 3].any()


@pytest.mark.parametrize("name", SOLIDS)
def test_distance_matches_ray_marching(name):
    rng = rng_for("marching", name)
    # Rays through the interior, from inside or clearly missing: no grazing ambiguity.
    pos, mat, size, origin, direction, kind = cases(rng, name, 300)
    keep = kind > 0
    lo, ld = local_rays(pos[keep], mat[keep], origin[keep], direction[keep])
    want = marched(name, lo, ld, size[keep])
    with jax.enable_x64(True):
        t, _ = ours(name, lo, ld, size[keep])
    assert np.isfinite(want).sum() > 100 and np.isinf(want).sum() > 30
    np.testing.assert_array_equal(np.isfinite(t), np.isfinite(want))
    hit = np.isfinite(want)
    np.testing.assert_allclose(t[hit], want[hit], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("name", SOLIDS)
def test_normals_are_unit_outward_gradients(name):
    rng = rng_for("normals", name)
    pos, mat, size, origin, direction, _ = cases(rng, name, 300)
    lo, ld = local_rays(pos, mat, origin, direction)
    with jax.enable_x64(True):
        t, normal = ours(name, lo, ld, size)
    hit = np.isfinite(t)
    point = lo[hit] + t[hit, None] * ld[hit]
    np.testing.assert_allclose(np.abs(implicit(name, point, size[hit])), 0, atol=1e-9)
    eps = 1e-6
    grad = np.stack(
        [
            implicit(name, point + eps * e, size[hit]) - implicit(name, point - eps * e, size[hit])
            for e in np.eye(3)
        ],
        -1,
    )
    grad /= np.linalg.norm(grad, axis=1, keepdims=True)
    np.testing.assert_allclose(np.linalg.norm(normal[hit], axis=1), 1, atol=1e-12)
    cos = np.sum(normal[hit] * grad, 1)
    # Points within eps of an edge or rim have no single gradient; allow a handful.
    assert (cos > 1 - 1e-6).mean() > 0.99, np.sort(cos)[:5]


@pytest.mark.parametrize("name", list(TYPES))
def test_float32_agrees_with_float64(name):
    rng = rng_for("float32", name)
    pos, mat, size, origin, direction, _ = cases(rng, name, 1000)
    lo, ld = local_rays(pos, mat, origin, direction)
    want, _ = mujoco_reference(name, pos, mat, size, origin, direction)
    t, normal = ours(name, lo, ld, size, dtype=jnp.float32)
    agree = np.isfinite(t) == np.isfinite(want)
    assert agree.mean() > 0.995  # only grazing rays may flip in float32
    both = agree & np.isfinite(t)
    np.testing.assert_allclose(t[both], want[both], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(normal[both], axis=1), 1, atol=1e-5)


def test_plane_is_one_sided_and_bounded_unless_size_zero():
    direction = np.array([[0.3, -0.2, -1.0], [0.3, -0.2, 1.0], [3.0, 0.0, -1.0], [3.0, 0.0, -1.0]])
    origin = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, -2.0], [0.0, 0.0, 2.0], [0.0, 0.0, 2.0]])
    size = np.array([[1.0, 1.0, 0.1], [1.0, 1.0, 0.1], [1.0, 1.0, 0.1], [0.0, 0.0, 0.1]])
    t = np.asarray(
        raycast.plane_distance(*(jnp.asarray(a, jnp.float32) for a in (origin, direction, size)))
    )
    np.testing.assert_allclose(t, [2.0, np.inf, np.inf, 2.0])


def test_primitive_table_covers_the_task_types():
    assert set(raycast.PRIMITIVES) == set(TYPES.values())


def test_axis_parallel_rays_and_misses_stay_nan_free():
    # Zero direction components and misses are where divisions and inf * 0 could produce NaNs;
    # run eagerly, so that debug_nans checks every intermediate, not only the outputs.
    directions = np.concatenate([np.eye(3), -np.eye(3)])
    origin = np.array([[0.2, -0.1, 3.0], [3.0, 0.1, 0.2], [0.0, 0.0, 0.0]])
    rays_o = np.repeat(origin, len(directions), 0)
    rays_d = np.tile(directions, (len(origin), 1))
    size = np.full((len(rays_o), 3), 0.5)
    with jax.debug_nans(True):
        for name, geomtype in TYPES.items():
            distance_fn, normal_fn = raycast.PRIMITIVES[geomtype]
            t = distance_fn(*(jnp.asarray(a, jnp.float32) for a in (rays_o, rays_d, size)))
            hit = np.isfinite(np.asarray(t))
            assert 0 < hit.sum() < len(t), name
            point = rays_o + np.where(hit, np.asarray(t), 0)[:, None] * rays_d
            jax.block_until_ready(normal_fn(jnp.asarray(point[hit]), jnp.asarray(size[hit])))
