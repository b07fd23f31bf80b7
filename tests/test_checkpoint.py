"""Checkpoints: resume is bit-identical to a straight run; bad checkpoints are clear errors."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from delayjax.checkpoint import CheckpointError, Checkpoints, config_diff
from delayjax.dreamer import Dreamer, Loop, LoopConfig, preset
from delayjax.envs import LinearEnv, VectorEnv

ENV = LinearEnv(action_size=2, episode_length=12)


@pytest.fixture(scope="module")
def loop():
    agent = Dreamer(preset("debug", batch_size=2, batch_length=8), (5,), 2)
    config = LoopConfig(num_envs=2, train_ratio=16, capacity=64, blocks_per_chunk=8)
    return Loop(agent, VectorEnv(ENV, 2), config)


def _leaves(state):
    def raw(x):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        return np.asarray(x)

    return [raw(x) for x in jax.tree.leaves(state)]


def test_resume_is_bit_identical_to_a_straight_run(loop, tmp_path):
    straight = loop.init(jax.random.key(4))
    for _ in range(4):
        straight, _ = loop.chunk(straight)
    straight = jax.device_get(straight)

    state = loop.init(jax.random.key(4))
    for _ in range(2):
        state, _ = loop.chunk(state)
    Checkpoints(tmp_path).save(2, state, {"seed": 4})
    del state
    ck = Checkpoints(tmp_path, create=False)  # a fresh process would do this
    assert ck.latest_step == 2
    resumed = ck.restore(jax.eval_shape(loop.init, jax.random.key(0)), {"seed": 4})
    for _ in range(2):
        resumed, _ = loop.chunk(resumed)
    a, b = _leaves(straight), _leaves(jax.device_get(resumed))
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


def test_keeps_the_last_n_and_restores_a_named_step(loop, tmp_path):
    state = loop.init(jax.random.key(1))
    ck = Checkpoints(tmp_path, keep=2)
    for step in (1, 2, 3):
        ck.save(step, state, {"step_config": 0})
    assert ck.latest_step == 3
    with pytest.raises(CheckpointError, match=r"no checkpoint 1 .* \(has \[2, 3\]\)"):
        ck.restore(state, step=1)
    restored = ck.restore(jax.eval_shape(loop.init, jax.random.key(1)), step=2)
    for x, y in zip(_leaves(state), _leaves(restored), strict=True):
        np.testing.assert_array_equal(x, y)


def test_config_mismatch_names_the_fields(loop, tmp_path):
    state = loop.init(jax.random.key(1))
    ck = Checkpoints(tmp_path)
    ck.save(1, state, {"task": "finger_spin", "seeds": 1, "frames": 100})
    with pytest.raises(
        CheckpointError, match="seeds: 1 -> 3; task: 'finger_spin' -> 'walker_walk'"
    ):
        ck.restore(state, {"task": "walker_walk", "seeds": 3, "frames": 100})
    assert config_diff({"a": 1}, {"b": 2}) == ["a: 1 -> '<absent>'", "b: '<absent>' -> 2"]


def test_missing_empty_and_mismatched_checkpoints_are_errors(loop, tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        Checkpoints(tmp_path / "nope", create=False)
    state = loop.init(jax.random.key(1))
    with pytest.raises(CheckpointError, match="no checkpoint in"):
        Checkpoints(tmp_path / "empty").restore(state)
    ck = Checkpoints(tmp_path / "run")
    ck.save(1, state, {})
    other = Loop(
        Dreamer(preset("debug", deter=32), (5,), 2),
        VectorEnv(ENV, 2),
        LoopConfig(num_envs=2, train_ratio=16, capacity=64),
    )
    with pytest.raises(CheckpointError, match=r"cannot be restored into this state: .* differ"):
        ck.restore(jax.eval_shape(other.init, jax.random.key(0)))


def test_corrupt_checkpoint_is_an_error_not_a_fresh_start(loop, tmp_path):
    state = loop.init(jax.random.key(1))
    ck = Checkpoints(tmp_path)
    ck.save(1, state, {"seed": 1}, meta={"replay": True})
    assert ck.meta(1) == {"replay": True}
    victims = [p for p in (tmp_path / "1" / "state").rglob("*") if p.is_file() and p.stat().st_size]
    assert victims
    for p in victims:  # every data file of the state cut short
        p.write_bytes(p.read_bytes()[: p.stat().st_size // 3])
    with pytest.raises(CheckpointError, match="cannot be restored"):
        Checkpoints(tmp_path, create=False).restore(jax.eval_shape(loop.init, jax.random.key(1)))


def test_a_state_without_its_replay_round_trips(loop, tmp_path):
    state = loop.init(jax.random.key(3))
    for _ in range(2):
        state, _ = loop.chunk(state)
    state = jax.device_get(state)
    ck = Checkpoints(tmp_path)
    ck.save(2, state.replace(replay=None), {}, meta={"replay": False})
    like = jax.eval_shape(loop.init, jax.random.key(0)).replace(replay=None)
    restored = ck.restore(like).replace(replay=loop.empty_replay())
    for x, y in zip(
        _leaves(state.replace(replay=None)), _leaves(restored.replace(replay=None)), strict=True
    ):
        np.testing.assert_array_equal(x, y)
    assert int(restored.replay.filled) == 0 and int(state.replay.filled) > 0
