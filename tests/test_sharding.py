"""Seeds across devices (``Loop(mesh=...)``), on the CPU split into 4 devices by
``--xla_force_host_platform_device_count`` in a child process (the suite's JAX has one device):
the sharded loop is the vmapped one, each device holding its seeds."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from delayjax.training import SEED_AXIS, check_seed_mesh, seed_mesh

CHILD = textwrap.dedent(
    """
    import sys
    import jax, numpy as np
    from delayjax.checkpoint import Checkpoints
    from delayjax.dreamer import Dreamer, preset
    from delayjax.envs import LinearEnv, VectorEnv
    from delayjax.training import Loop, LoopConfig, seed_mesh

    assert jax.device_count() == 4, jax.devices()
    import contextlib, io
    from experiments import train

    said = io.StringIO()  # experiments.train spreads --seeds over the local devices
    with contextlib.redirect_stdout(said):
        flags = ["--task", "cartpole_balance", "--obs", "proprio", "--preset", "debug"]
        assert train.main([*flags, "--seeds", "4", "--dry-run"]) == 0
        assert train.main([*flags, "--seeds", "3", "--dry-run"]) == 0  # on 3 of the 4
        assert train.main([*flags, "--dry-run"]) == 0  # one seed: no mesh
    said = said.getvalue()
    assert said.count("the seeds spread over 4 devices") == 1, said
    assert said.count("the seeds spread over 3 devices") == 1, said
    assert said.count("device: ") == 3, said
    env = LinearEnv(action_size=2, episode_length=12)
    agent = Dreamer(preset("debug", batch_size=2, batch_length=8), (5,), 2)
    config = LoopConfig(num_envs=2, train_ratio=16.0, capacity=64, blocks_per_chunk=6)
    results, loops = [], []  # fused unsharded (the reference), fused sharded, host-driven sharded
    for fused, mesh in ((True, None), (True, seed_mesh(4)), (False, seed_mesh(4))):
        loop = Loop(agent, VectorEnv(env, 2), config, seeds=4, fused=fused, mesh=mesh)
        loops.append(loop)
        state = loop.init(jax.random.key(5))
        state, metrics = loop.chunk(state)
        state, metrics = loop.chunk(state)
        if mesh is not None:  # every leaf split by seed, one seed a device
            for x in jax.tree.leaves((state, metrics)):
                assert len(x.sharding.device_set) == 4, x.sharding
                assert x.addressable_shards[0].data.shape[0] == 1, x.shape
        results.append(jax.device_get((state.train.params, state.replay.data, metrics)))
    base = results[0]
    for spread in results[1:]:
        for a, b in zip(jax.tree.leaves(base[1]), jax.tree.leaves(spread[1]), strict=True):
            assert a.dtype != np.float32 or np.allclose(a, b, rtol=1e-3, atol=1e-5)
        first = base[1]["obs"][:, :, :9], spread[1]["obs"][:, :, :9]  # before the first update
        np.testing.assert_allclose(*first, rtol=1e-6, atol=1e-7)
        np.testing.assert_array_equal(base[1]["is_first"], spread[1]["is_first"])
        for a, b in zip(jax.tree.leaves(base[0]), jax.tree.leaves(spread[0]), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-5)
        np.testing.assert_allclose(base[2]["loss"], spread[2]["loss"], rtol=1e-3)
        assert base[2]["updates_done"].min() > 0

    # A checkpoint of the sharded state restores onto 4, 2 and 1 devices (orbax's sharded
    # restore) with its values, and resumes bit-identically on the same 4.
    loop = loops[1]
    key = jax.random.key(6)
    state, _ = loop.chunk(loop.init(key))
    saved = jax.device_get(state)
    ck = Checkpoints(sys.argv[1])
    ck.save(1, state, {"seeds": 4})
    straight = jax.device_get(loop.chunk(state))
    for devices, mesh in ((4, loop.mesh), (2, seed_mesh(4, jax.devices()[:2])), (1, None)):
        other = Loop(agent, VectorEnv(env, 2), config, seeds=4, mesh=mesh)
        back = other.place(ck.restore(jax.eval_shape(other.init, key), {"seeds": 4}))
        for x in jax.tree.leaves(back):
            assert len(x.sharding.device_set) == devices, (devices, x.sharding)
        for a, b in zip(jax.tree.leaves(saved), jax.tree.leaves(jax.device_get(back))):
            a, b = (jax.random.key_data(v) if jax.dtypes.issubdtype(v.dtype, jax.dtypes.prng_key)
                    else v for v in (a, b))  # fmt: skip
            np.testing.assert_array_equal(a, b)
        if devices == 4:
            resumed = jax.device_get(loop.chunk(back))
            for a, b in zip(jax.tree.leaves(straight[0].train), jax.tree.leaves(resumed[0].train)):
                np.testing.assert_array_equal(a, b)
            for k in straight[1]:
                np.testing.assert_array_equal(straight[1][k], resumed[1][k])
    print("ok")
    """
)


def test_sharded_seeds_equal_vmapped_seeds_and_their_checkpoints_move(tmp_path):
    """4 seeds on 4 devices, fused and host-driven, against the same 4 seeds vmapped on one.

    Then a checkpoint of the sharded state restores onto 4, 2 and 1 devices with its values,
    and resumes on 4 bit-identically to the run that went on without it.

    A device's seed runs at batch 1 where the vmapped program runs batch 4, so the matmuls may
    sum in another order: the streams agree to the last bit or two before the first update
    (1e-7 here; the policy already acts through them) and the parameters to 1e-3 after it, as
    for vmapped seeds against separate runs (``test_dreamer_loop.py``).
    """
    env = dict(os.environ)
    env["XLA_FLAGS"] = " ".join(
        filter(None, [env.get("XLA_FLAGS"), "--xla_force_host_platform_device_count=4"])
    )
    done = subprocess.run(
        [sys.executable, "-c", CHILD, str(tmp_path / "checkpoints")],
        capture_output=True,
        text=True,
        timeout=900,
        env=env,
    )
    assert done.returncode == 0 and done.stdout.strip().endswith("ok"), done.stderr[-3000:]


def test_seed_mesh_takes_the_most_devices_that_divide_the_seeds():
    devices = [jax.devices()[0]] * 8  # the mesh's shape is what is checked, not placement
    assert seed_mesh(8, devices).size == 8
    assert seed_mesh(6, devices).size == 6
    assert seed_mesh(5, devices).size == 5
    assert seed_mesh(7, devices[:4]) is None  # only 1 divides 7 among 4 devices
    assert seed_mesh(4, devices[:1]) is None
    assert seed_mesh(6, devices).axis_names == (SEED_AXIS,)


def test_a_mesh_that_cannot_hold_the_seeds_is_a_clear_error():
    mesh = jax.sharding.Mesh(np.asarray(jax.devices()[:1]), (SEED_AXIS,))
    assert check_seed_mesh(mesh, 3).spec == jax.sharding.PartitionSpec(SEED_AXIS)
    with pytest.raises(ValueError, match="needs seeds > 1"):
        check_seed_mesh(mesh, 1)
    four = jax.sharding.Mesh(np.asarray(jax.devices()[:1] * 4), (SEED_AXIS,))
    with pytest.raises(ValueError, match=r"6 seed\(s\) do not split over the mesh.s 4 devices"):
        check_seed_mesh(four, 6)
    other = jax.sharding.Mesh(np.asarray(jax.devices()[:1]), ("data",))
    with pytest.raises(ValueError, match="one axis 'seeds'"):
        check_seed_mesh(other, 2)
    with pytest.raises(ValueError, match=r"must be a jax\.sharding\.Mesh"):
        check_seed_mesh("seeds", 2)
