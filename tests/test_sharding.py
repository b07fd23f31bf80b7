"""The loop on a device mesh (``Loop(mesh=...)``), on the CPU split into 4 devices by
``--xla_force_host_platform_device_count`` in child processes (the suite's JAX has one device):
seeds across devices are the vmapped seeds, each device holding its seeds; one agent's data
across devices is the one-device update of the same env groups, with the windows sampled where
they are stored."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from delayjax.training import (
    DATA_AXIS,
    SEED_AXIS,
    Loop,
    LoopConfig,
    check_mesh,
    check_seed_mesh,
    data_mesh,
    loop_mesh,
    seed_mesh,
)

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
    # fused unsharded (the reference) and fused sharded; the host-driven chunk on a mesh is the
    # data-parallel test's
    ref, spread = (Loop(agent, VectorEnv(env, 2), config, seeds=4, fused=True, mesh=mesh)
                   for mesh in (None, seed_mesh(4)))  # fmt: skip
    loops = [ref, spread]
    key = jax.random.key(5)

    def floats(tree):
        return [x for x in jax.tree.leaves(tree) if x.dtype == np.float32]

    def fresh(tree):  # a copy of every buffer: the chunk donates its state
        return jax.tree.map(lambda v: v.copy(), tree)

    # 1. The first chunk, from the same init: acting only (the replay is not ready), so the
    # streams differ by the rounding of the policy's batch-1 and batch-4 products alone.
    (a, ma), (b, mb) = (jax.device_get(loop.chunk(loop.init(key))) for loop in loops)
    assert ma["updates_done"].max() == mb["updates_done"].max() == 0
    np.testing.assert_array_equal(a.replay.data["is_first"], b.replay.data["is_first"])
    for x, y in zip(floats(a.replay.data), floats(b.replay.data), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-6)
    # 2. The next chunk (8 updates and the acting between them) from the same state, the
    # reference's, in both programs: each parameter's change over the chunk agrees to 1e-2 of
    # the leaf's largest change (2.9e-4 measured on the default and the AVX2 path of an
    # AVX-512 Xeon), the losses to 1e-3.
    runs = [jax.device_get(loop.chunk(loop.place(fresh(a)))) for loop in loops]
    (x, mx), (y, my) = runs
    assert mx["updates_done"].min() == my["updates_done"].min() > 0
    ratio = 0.0
    for o, u, v in zip(*(jax.tree.leaves(t.train.params) for t in (a, x, y)), strict=True):
        ratio = max(ratio, np.abs(v - u).max() / np.abs(u - o).max())
    print(f"chunk from the same state: parameter difference / largest change {ratio:.3g}")
    assert ratio <= 1e-2, ratio
    np.testing.assert_allclose(mx["loss"], my["loss"], rtol=1e-3)
    # 3. Further chunks, each program from its own state, as a run goes: once updates and
    # acting have fed on each other, last-bit differences grow at a rate that depends on the
    # CPU's kernels, so only what is invariant is compared: every leaf split by seed, one seed
    # a device, finite, and the same number of updates.
    state = spread.place(fresh(a))
    for _ in range(2):
        state, metrics = spread.chunk(state)
    for leaf in jax.tree.leaves((state, metrics)):
        assert len(leaf.sharding.device_set) == 4, leaf.sharding
        assert leaf.addressable_shards[0].data.shape[0] == 1, leaf.shape
    for leaf in floats(jax.device_get((state.train, state.replay.data, metrics))):
        assert np.isfinite(leaf).all()
    assert int(np.min(metrics["updates_done"])) > 0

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


DATA_CHILD = textwrap.dedent(
    """
    import contextlib, io, sys
    import jax, numpy as np
    from delayjax.checkpoint import Checkpoints
    from delayjax.dreamer import Dreamer, preset
    from delayjax.envs import LinearEnv, VectorEnv
    from delayjax.training import Loop, LoopConfig, data_mesh
    from experiments import train

    assert jax.device_count() == 4, jax.devices()
    raw = lambda w: (jax.random.key_data(w)  # noqa: E731
                     if jax.dtypes.issubdtype(w.dtype, jax.dtypes.prng_key) else w)  # fmt: skip
    said = io.StringIO()
    with contextlib.redirect_stdout(said):
        flags = ["--task", "cartpole_balance", "--obs", "proprio", "--preset", "debug"]
        assert train.main([*flags, "--data-parallel", "4", "--dry-run"]) == 0
        assert train.main([*flags, "--data-parallel", "2", "--seeds", "2", "--dry-run"]) == 0
    said = said.getvalue()
    assert "each agent's data split over 4 devices (4 env groups)." in said, said
    assert "split over 2 devices (2 env groups), the seeds over 2 such sets." in said, said

    env = LinearEnv(action_size=2, episode_length=12)
    agent = Dreamer(preset("debug", batch_size=4, batch_length=8), (5,), 2)
    config = LoopConfig(num_envs=4, train_ratio=32.0, capacity=64, blocks_per_chunk=12,
                        data_shards=4)  # fmt: skip
    mesh = data_mesh(4)
    one = Loop(agent, VectorEnv(env, 4), config, fused=True)  # the same env groups, one device
    spread = Loop(agent, VectorEnv(env, 4), config, fused=False, mesh=mesh)  # host-driven
    key = jax.random.key(5)
    # One update from the same state: the same computation but for the order of the sums.
    state, _ = one.chunk(one.init(key))  # the replay is ready after one chunk
    saved = jax.device_get(state)
    update = jax.jit(lambda s, k: one.collect.update(agent, s, one.replay_config, k))
    k = jax.random.key(7)
    ref = jax.device_get(update(state, k))
    placed = spread.place(saved)
    got = jax.device_get(update(placed, k))
    # The step each parameter took agrees to 1e-3 of the leaf's largest step (5e-5 measured);
    # every other leaf of the training state (optimiser, normalisers) to 1e-3 of its scale.
    params = (saved.train.params, ref[0].train.params, got[0].train.params)
    for o, x, y in zip(*map(jax.tree.leaves, params), strict=True):
        assert np.abs(y - x).max() <= 1e-3 * np.abs(x - o).max(), o.shape
    for x, y in zip(*(jax.tree.leaves(t[0].train) for t in (ref, got)), strict=True):
        if np.issubdtype(x.dtype, np.floating):
            assert np.abs(y - x).max() <= 1e-3 * np.abs(x).max() + 1e-12, x.shape
    for name in ref[1]:
        np.testing.assert_allclose(ref[1][name], got[1][name], rtol=1e-4, atol=1e-5)
    # Where the update's data goes: its gradient is summed across the devices (all-reduce); the
    # only gather is the return normalisation's percentile over the imagined batch, so no
    # window moves between devices.
    text = update.lower(placed, k).compile().as_text()
    ops = [line for line in text.splitlines() if "replica_groups=" in line]
    gathers = [line for line in ops if " all-gather(" in line or "all-gather-start(" in line]
    assert all("quantile" in line for line in gathers), gathers
    assert any(" all-reduce(" in line and "transpose(jvp(" in line for line in ops)
    assert not any(op in text for op in ("all-to-all(", "collective-permute(")), text[:2000]

    # The loop's next chunk (48 updates and the acting between them) from that same state in
    # both programs: each parameter's change over the chunk agrees to 1e-2 of the leaf's
    # largest change (1.0e-5 measured on the default and the AVX2 path of an AVX-512 Xeon);
    # the split state stays laid out one env a device.
    runs = []
    for loop in (one, spread):  # a copy of every buffer each time: the chunk donates its state
        state, metrics = loop.chunk(loop.place(jax.tree.map(lambda v: v.copy(), saved)))
        runs.append(jax.device_get((state, metrics)))
        if loop is spread:
            split = [x for x in jax.tree.leaves((state.env, state.act, state.replay.data))
                     if x.ndim and x.shape[0] == 4]  # fmt: skip
            assert len(split) > 10, len(split)
            for x in split:  # one env a device
                assert x.addressable_shards[0].data.shape[0] == 1, x.sharding
            for x in jax.tree.leaves((state.train, state.key, metrics)):
                assert x.sharding.is_fully_replicated, x.sharding
    (x, mx), (y, my) = runs
    assert mx["updates_done"] == my["updates_done"] > 0
    ratio = 0.0
    for o, u, v in zip(*(jax.tree.leaves(t.train.params) for t in (saved, x, y)), strict=True):
        ratio = max(ratio, np.abs(v - u).max() / np.abs(u - o).max())
    print(f"chunk from the same state: parameter difference / largest change {ratio:.3g}")
    assert ratio <= 1e-2, ratio

    # A checkpoint of the split state restores onto 4, 2 and 1 devices and resumes on the
    # same 4 bit-identically.
    state = spread.chunk(spread.init(key))[0]
    saved = jax.device_get(state)
    ck = Checkpoints(sys.argv[1])
    ck.save(1, state, {"data": 4})
    straight = jax.device_get(spread.chunk(state))
    for devices in (4, 2, 1):
        other = spread if devices == 4 else Loop(
            agent, VectorEnv(env, 4), config, fused=False,
            mesh=data_mesh(2, devices=jax.devices()[:2]) if devices == 2 else None)  # fmt: skip
        back = other.place(ck.restore(jax.eval_shape(other.init, key), {"data": 4}))
        assert len(back.replay.data["obs"].sharding.device_set) == devices
        for u, v in zip(jax.tree.leaves(saved), jax.tree.leaves(jax.device_get(back))):
            np.testing.assert_array_equal(raw(u), raw(v))
        if devices == 4:
            resumed = jax.device_get(spread.chunk(back))
            for u, v in zip(jax.tree.leaves(straight), jax.tree.leaves(resumed)):
                np.testing.assert_array_equal(raw(u), raw(v))
    print("ok")
    """
)


def _child(code: str, *args: str) -> None:
    env = dict(os.environ)
    env["XLA_FLAGS"] = " ".join(
        filter(None, [env.get("XLA_FLAGS"), "--xla_force_host_platform_device_count=4"])
    )
    done = subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=900, env=env
    )
    print(done.stdout)  # the measured ratios (pytest -s shows them)
    assert done.returncode == 0 and done.stdout.strip().endswith("ok"), done.stderr[-3000:]


def test_data_parallel_is_the_one_device_update_and_its_checkpoints_move(tmp_path):
    """One agent's 4 envs, replay and batch of 4 windows over 4 devices against the same env
    groups on one device: one update from the same state agrees to float32 rounding (1e-5),
    its program sums the gradient across devices and gathers no window, and the loop's next
    chunk from that same state agrees as for sharded seeds. A checkpoint restores onto 4, 2
    and 1 devices and resumes on 4 bit-identically. ``experiments.train --data-parallel`` lays
    the run out as it says.

    Why no comparison after several chunks: docs/decisions/testing-and-ci.md (a 2-core AMD
    EPYC failed one that passes here with a wide margin on every instruction-set path)."""
    _child(DATA_CHILD, str(tmp_path / "checkpoints"))


def test_sharded_seeds_equal_vmapped_seeds_and_their_checkpoints_move(tmp_path):
    """4 seeds on 4 devices against the same 4 seeds vmapped on one (the fused chunk).

    Then a checkpoint of the sharded state restores onto 4, 2 and 1 devices with its values,
    and resumes on 4 bit-identically to the run that went on without it.

    A device's seed runs at batch 1 where the vmapped program runs batch 4, so the matmuls may
    sum in another order. So the two programs are compared where that rounding has not grown:
    the first chunk from one init (acting only: the streams agree to 1e-4), then one chunk from
    one and the same state (each parameter's change to 1e-2 of its leaf's largest change, the
    losses to 1e-3); after that, once updates and acting have fed on each other, only what is
    invariant. Why: docs/decisions/testing-and-ci.md (a 2-core AMD EPYC failed the old
    comparison after two chunks, which passes here with a wide margin on every path).
    """
    _child(CHILD, str(tmp_path / "checkpoints"))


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


def test_meshes_lay_data_then_seeds():
    devices = [jax.devices()[0]] * 8  # the mesh's shape is what is checked, not placement
    mesh = data_mesh(4, devices=devices)
    assert mesh.axis_names == (DATA_AXIS,) and mesh.size == 4
    mesh = data_mesh(2, seeds=6, devices=devices)  # 4 sets of 2 left: 3 divides 6
    assert mesh.axis_names == (SEED_AXIS, DATA_AXIS) and dict(mesh.shape) == {"seeds": 3, "data": 2}
    assert data_mesh(4, seeds=3, devices=devices).axis_names == (DATA_AXIS,)  # 2 sets: 1 | 3
    # loop_mesh: the data over the most devices dividing data_shards, the seeds over the rest
    assert loop_mesh(1, 1, devices) is None
    assert loop_mesh(4, 1, devices).axis_names == (SEED_AXIS,)
    assert dict(loop_mesh(1, 16, devices).shape) == {"data": 8}
    assert dict(loop_mesh(2, 6, devices).shape) == {"data": 6}  # 6 | 6; 1 set left
    assert dict(loop_mesh(2, 4, devices).shape) == {"seeds": 2, "data": 4}
    assert loop_mesh(3, 5, devices[:4]).axis_names == (SEED_AXIS,)  # 5 cannot split over 2-4
    with pytest.raises(ValueError, match="data >= 2, got 1"):
        data_mesh(1, devices=devices)
    with pytest.raises(ValueError, match="data=16 needs 16 devices, but 8 are given"):
        data_mesh(16, devices=devices)


def test_a_mesh_that_cannot_hold_the_data_is_a_clear_error():
    devices = np.asarray(jax.devices()[:1] * 4)
    data = jax.sharding.Mesh(devices, (DATA_AXIS,))
    check_mesh(data, 1, 8, 4)
    check_mesh(data, 1, 8, 8)  # two env groups a device
    with pytest.raises(ValueError, match=r"data over 4 devices but LoopConfig\.data_shards is 2"):
        check_mesh(data, 1, 8, 2)
    with pytest.raises(ValueError, match="6 envs do not split over the mesh's 4 data devices"):
        check_mesh(data, 1, 6, 4)
    with pytest.raises(ValueError, match=r"mesh axes must be one of .*got \('data', 'seeds'\)"):
        check_mesh(jax.sharding.Mesh(devices.reshape(2, 2), (DATA_AXIS, SEED_AXIS)), 2, 4, 2)
    with pytest.raises(ValueError, match=r"3 seed\(s\) do not split"):
        check_mesh(jax.sharding.Mesh(devices.reshape(2, 2), (SEED_AXIS, DATA_AXIS)), 3, 4, 2)
    with pytest.raises(ValueError, match=r"data_shards \(3\) must divide num_envs \(4\)"):
        LoopConfig(num_envs=4, data_shards=3)
    from delayjax.dreamer import Dreamer, preset
    from delayjax.envs import LinearEnv, VectorEnv

    agent = Dreamer(preset("debug", batch_size=2, batch_length=4), (5,), 2)
    env = VectorEnv(LinearEnv(action_size=2, episode_length=12), 4)
    with pytest.raises(ValueError, match="data_shards=4 must divide the update's batch of 2"):
        Loop(agent, env, LoopConfig(num_envs=4, train_ratio=16.0, capacity=64, data_shards=4))
