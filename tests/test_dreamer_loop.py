"""The collect-and-train loop: train-ratio blocks, replay contents, determinism, vmapped seeds
equal to separate runs, and a learning test on the linear system (debug preset, CPU)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from delayjax.dreamer import Dreamer, preset
from delayjax.envs import LinearEnv, VectorEnv
from delayjax.training import Loop, LoopConfig, block_shape

NUM_ENVS = 2
ENV = LinearEnv(action_size=2, episode_length=12)
OBS = (2 * ENV.action_size + 1,)


def _loop(seeds: int = 1, blocks: int = 10, ratio: float = 16.0, **cfg) -> Loop:
    agent = Dreamer(preset("debug", batch_size=2, batch_length=8, **cfg), OBS, ENV.action_size)
    config = LoopConfig(num_envs=NUM_ENVS, train_ratio=ratio, capacity=64, blocks_per_chunk=blocks)
    return Loop(agent, VectorEnv(ENV, NUM_ENVS), config, seeds=seeds)


@pytest.mark.parametrize(
    ("ratio", "envs", "batch", "expected"),
    [
        (512, 16, (16, 64), (1, 8)),  # the DMC recipe: 8 updates per batched step
        (512, 1, (16, 64), (2, 1)),  # one env: an update every second step
        (32, 3, (4, 16), (2, 3)),
        (256, 16, (16, 64), (1, 4)),
    ],
)
def test_block_shape_realises_the_train_ratio(ratio, envs, batch, expected):
    env_steps, updates = block_shape(LoopConfig(num_envs=envs, train_ratio=ratio), *batch)
    assert (env_steps, updates) == expected
    # replayed steps per policy step, recomputed from the block
    assert updates * batch[0] * batch[1] / (env_steps * envs) == pytest.approx(ratio)


def test_block_shape_rejects_unrealisable_ratio():
    with pytest.raises(ValueError, match="updates per env step"):
        block_shape(LoopConfig(num_envs=1, train_ratio=1.0, max_denominator=4), 16, 64)


def test_config_and_env_mismatch_errors():
    with pytest.raises(ValueError, match="train_ratio"):
        LoopConfig(train_ratio=0)
    with pytest.raises(ValueError, match="num_envs"):
        LoopConfig(num_envs=0)
    agent = Dreamer(preset("debug"), OBS, ENV.action_size)
    with pytest.raises(ValueError, match="num_envs"):
        Loop(agent, VectorEnv(ENV, 3), LoopConfig(num_envs=2, train_ratio=16))
    with pytest.raises(ValueError, match="actions"):
        Loop(Dreamer(preset("debug"), OBS, 3), VectorEnv(ENV, 2), LoopConfig(num_envs=2))


@pytest.fixture(scope="module")
def two_chunks():
    loop = _loop()
    s0 = loop.init(jax.random.key(3))
    s1, m1 = loop.chunk(s0)
    first = jax.device_get((s1, m1))  # chunk donates its input
    s2, m2 = loop.chunk(s1)
    return loop, (*first, *jax.device_get((s2, m2)))


def test_replay_holds_the_environment_stream(two_chunks):
    """Replay records follow DreamerV3's convention; check them against the linear system."""
    loop, (_, _, s2, _) = two_chunks
    data, write = s2.replay.data, int(s2.replay.write)
    assert write == 2 * loop.config.blocks_per_chunk * loop.env_steps
    obs, act = data["obs"][:, :write], data["action"][:, :write]
    first, last = data["is_first"][:, :write], data["is_last"][:, :write]
    reward = data["reward"][:, :write]
    assert first[:, 0].all()
    for e in range(NUM_ENVS):
        for t in range(1, write):
            if first[e, t]:
                assert last[e, t - 1], "an episode starts only after one ended"
                assert reward[e, t] == 0.0 and obs[e, t, -1] == 0.0
                continue
            # the observation shows the clipped action of the previous record and the step index
            np.testing.assert_allclose(obs[e, t, 2:4], np.clip(act[e, t - 1], -1, 1), rtol=1e-6)
            assert obs[e, t, -1] == obs[e, t - 1, -1] + 1
            x = obs[e, t, :2]
            np.testing.assert_allclose(reward[e, t], x[0] - 0.1 * np.mean(x**2), rtol=1e-5)
        ends = np.flatnonzero(last[e])
        assert np.all(obs[e, ends, -1] == ENV.episode_length)
    assert not data["is_terminal"][:, :write].any()  # time limits only


def test_chunk_metrics_are_finite_and_count_updates(two_chunks):
    loop, (_, m1, _, m2) = two_chunks
    assert float(m2["updates_done"]) == loop.updates_per_chunk  # the replay was full enough
    assert 0 < float(m1["updates_done"]) < loop.updates_per_chunk  # waited for one window
    for name, value in m2.items():
        assert np.isfinite(value).all(), name
    # episodes of 12 steps: 20 steps x 2 envs per chunk end 3 or 4 episodes
    assert float(m2["episodes"]) in (2.0, 3.0, 4.0)
    np.testing.assert_allclose(m2["length_sum"], m2["episodes"] * ENV.episode_length)


def test_replay_latents_are_written_back(two_chunks):
    """Training overwrites stored latents with its posteriors (DreamerV3's replay context)."""
    loop, (s1, _, _s2, _) = two_chunks
    k = int(s1.replay.write)
    again = loop.init(jax.random.key(3))
    # Re-run the first chunk with training disabled: the acting latents alone.
    no_train = Loop(
        loop.agent,
        loop.env,
        LoopConfig(
            num_envs=NUM_ENVS,
            train_ratio=loop.config.train_ratio,
            capacity=64,
            blocks_per_chunk=loop.config.blocks_per_chunk,
            train_start=10**6,
        ),
    )
    acted, _ = jax.device_get(no_train.chunk(again))
    np.testing.assert_array_equal(acted.replay.data["obs"][:, :k], s1.replay.data["obs"][:, :k])
    changed = acted.replay.data["deter"][:, :k] != s1.replay.data["deter"][:, :k]
    assert changed.any(axis=-1).mean() > 0.2


def test_determinism_bit_identical():
    loop = _loop(blocks=6)
    runs = []
    for _ in range(2):
        s = loop.init(jax.random.key(11))
        for _ in range(2):
            s, _ = loop.chunk(s)
        runs.append(jax.device_get(s.train.params))
    for a, b in zip(jax.tree.leaves(runs[0]), jax.tree.leaves(runs[1]), strict=True):
        np.testing.assert_array_equal(a, b)


def test_vmapped_seeds_equal_separate_runs():
    """One program with ``seeds=2`` equals two single-seed runs from the split keys.

    Before the first update the streams agree exactly. Afterwards vmapped matmuls may sum in
    another order; LaProp's ``g / sqrt(nu)`` with eps 1e-20 amplifies those last-bit
    differences in near-zero gradients, so parameters agree to 1e-3 relative, not bitwise.
    """
    seeds = 2
    many = _loop(seeds=seeds, blocks=6)
    one = _loop(blocks=6)
    s, m = jax.device_get(many.chunk(many.init(jax.random.key(5))))
    keys = jax.random.split(jax.random.key(5), seeds)
    window = many.replay_config.sequence_length  # steps stored before the first update
    for i in range(seeds):
        r, mr = jax.device_get(one.chunk(one.init(keys[i])))
        np.testing.assert_array_equal(
            s.replay.data["obs"][i, :, :window], r.replay.data["obs"][:, :window]
        )
        for a, b in zip(
            jax.tree.leaves(s.train.params), jax.tree.leaves(r.train.params), strict=True
        ):
            np.testing.assert_allclose(a[i], b, rtol=1e-3, atol=1e-5)
        np.testing.assert_allclose(m["loss"][i], mr["loss"], rtol=1e-3)
    # and the seeds differ from each other
    kernel = s.train.params["enc"]["params"]["MLP_0"]["DenseNormAct_0"]["Linear_0"]["kernel"]
    assert not np.allclose(kernel[0], kernel[1])


def test_host_driven_chunk_equals_fused():
    """On a CPU the default drives blocks from the host; it computes the fused scan's result."""
    results = []
    for fused in (True, False):
        agent = Dreamer(preset("debug", batch_size=2, batch_length=8), OBS, ENV.action_size)
        config = LoopConfig(num_envs=NUM_ENVS, train_ratio=16.0, capacity=64, blocks_per_chunk=12)
        loop = Loop(agent, VectorEnv(ENV, NUM_ENVS), config, fused=fused)
        assert loop.fused is fused
        results.append(jax.device_get(loop.chunk(loop.init(jax.random.key(2)))))
    (fused_state, fused_m), (host_state, host_m) = results
    np.testing.assert_array_equal(
        fused_state.replay.data["obs"][:, :9], host_state.replay.data["obs"][:, :9]
    )
    for a, b in zip(
        jax.tree.leaves(fused_state.train.params),
        jax.tree.leaves(host_state.train.params),
        strict=True,
    ):
        np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-5)
    assert fused_m.keys() == host_m.keys()
    for name in fused_m:
        np.testing.assert_allclose(fused_m[name], host_m[name], rtol=1e-3, atol=1e-5, err_msg=name)


def test_bfloat16_compute_keeps_float32_parameters():
    loop = _loop(blocks=10, compute_dtype="bfloat16")
    state, m = jax.device_get(loop.chunk(loop.init(jax.random.key(8))))
    assert float(m["updates_done"]) > 0
    for name, value in m.items():
        assert np.isfinite(value).all(), name
    dtypes = {x.dtype for x in jax.tree.leaves(state.train.params)}
    assert dtypes == {np.dtype("float32")}
    assert state.replay.data["deter"].dtype == jnp.bfloat16


def test_replay_too_large_is_refused_before_allocation():
    agent = Dreamer(preset("debug"), OBS, ENV.action_size)
    config = LoopConfig(num_envs=2, train_ratio=16, capacity=10**9, max_replay_bytes=2**30)
    with pytest.raises(ValueError, match=r"the replay needs .* GiB for 3 seed\(s\)"):
        Loop(agent, VectorEnv(ENV, 2), config, seeds=3)


def test_diagnostics_and_evaluation_for_vmapped_seeds():
    loop = _loop(seeds=2, blocks=12)
    state = loop.init(jax.random.key(0))
    state, metrics = loop.chunk(state)
    assert np.all(np.asarray(metrics["updates_done"]) > 0)
    diag = jax.device_get(loop.diagnose(state, jax.random.key(1)))
    for name, value in diag.items():
        assert np.shape(value) == (2,) and np.all(np.isfinite(value)), name
    assert np.all(diag["grad_var"] > 0) and diag["pred_kl_1"][0] != diag["pred_kl_1"][1]
    returns = loop.evaluate(state, VectorEnv(ENV, 3), jax.random.key(2), max_steps=14)
    assert returns.shape == (2, 3) and np.all(np.isfinite(returns))
    # The mean action is deterministic: the same key repeats the episodes, another does not.
    again = loop.evaluate(state, VectorEnv(ENV, 3), jax.random.key(2), max_steps=14)
    other = loop.evaluate(state, VectorEnv(ENV, 3), jax.random.key(3), max_steps=14)
    np.testing.assert_array_equal(returns, again)
    assert np.all(returns != other)
