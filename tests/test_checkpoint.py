"""Checkpoints: resume is bit-identical to a straight run; bad checkpoints are clear errors."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from delayjax.checkpoint import CheckpointError, Checkpoints, config_diff
from delayjax.dreamer import Dreamer, preset
from delayjax.envs import LinearEnv, VectorEnv
from delayjax.training import Loop, LoopConfig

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
    with pytest.raises(CheckpointError, match="is damaged: its arrays cannot be read") as err:
        Checkpoints(tmp_path, create=False).restore(jax.eval_shape(loop.init, jax.random.key(1)))
    assert "cannot be restored into" not in str(err.value)  # damage, not a mismatch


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


# -- damage: every file of a checkpoint missing, truncated or with a flipped byte ------------

#: Files whose damage must be detected (the rest are orbax's own markers, which it does not
#: need to read a checkpoint back).
MUST_DETECT = (
    "config/metadata",
    "layout/metadata",
    "meta/metadata",
    "checksums/metadata",
    "state/_METADATA",
    "state/manifest.ocdbt",
)


def _damage(path, kind: str, rng) -> None:
    data = path.read_bytes()
    if kind == "missing":
        path.unlink()
    elif kind == "truncated":
        path.write_bytes(data[: len(data) // 2])
    else:
        flipped = bytearray(data)
        flipped[int(rng.integers(len(data)))] ^= 0xFF
        path.write_bytes(bytes(flipped))


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """Two checkpoints of a small state with every kind of leaf (float, int, bool, key)."""
    rng = np.random.default_rng(11)
    state = {
        "w": rng.normal(size=(64, 48)).astype(np.float32),
        "n": rng.integers(-100, 100, 700).astype(np.int32),
        "flags": rng.random(33) < 0.5,
        "key": jax.random.key(int(rng.integers(1 << 30))),
    }
    root = tmp_path_factory.mktemp("damage") / "base"
    ck = Checkpoints(root)
    for step in (1, 2):
        ck.save(step, state, {"seed": 5}, meta={"frames": 16 * step})
    ck.close()
    return root, state


@pytest.mark.parametrize("kind", ["missing", "truncated", "flipped"])
def test_every_damaged_file_is_named_damage_or_harmless(small_run, tmp_path, kind):
    """Damage to any one file of the latest checkpoint either leaves it readable with the exact
    state, or raises DamagedCheckpointError naming it and the checkpoint before it: never a
    different state, a raw orbax/TensorStore error or a 'cannot be restored into' mismatch."""
    import shutil

    from delayjax.checkpoint import DamagedCheckpointError

    base, state = small_run
    rng = np.random.default_rng(["missing", "truncated", "flipped"].index(kind))
    files = sorted(p.relative_to(base / "2") for p in (base / "2").rglob("*") if p.is_file())
    names = [str(f) for f in files]
    assert all(m in names for m in MUST_DETECT), names
    like = jax.eval_shape(lambda: state)
    detected = []
    for f in files:
        run = tmp_path / str(f).replace("/", "_")
        shutil.copytree(base, run)
        if not (run / "2" / f).stat().st_size and kind != "missing":
            continue  # nothing to cut or flip
        _damage(run / "2" / f, kind, rng)
        ck = Checkpoints(run, create=False)
        try:
            assert ck.meta(2) == {"frames": 32}
            restored = ck.restore(like, {"seed": 5}, step=2)
        except DamagedCheckpointError as err:
            assert f"checkpoint {run / '2'} is damaged: " in str(err), str(err)
            assert "other checkpoints there: [1]" in str(err) and err.others == [1]
            assert "\n" not in str(err) and len(str(err)) < 600
            detected.append(str(f))
        else:
            for x, y in zip(_leaves(state), _leaves(restored), strict=True):
                np.testing.assert_array_equal(x, y)
        finally:
            ck.close()
        # the checkpoint before it is untouched
        again = Checkpoints(run, create=False).restore(like, {"seed": 5}, step=1)
        assert all(
            np.array_equal(x, y) for x, y in zip(_leaves(state), _leaves(again), strict=True)
        )
    if kind == "flipped":
        # A flipped byte in a metadata file may land in JSON whitespace or a digit of a
        # number that is read back unchecked; the array data is always caught (zstd or CRC).
        assert any(f.startswith("state/") for f in detected), detected
    else:
        assert set(MUST_DETECT) <= set(detected), sorted(set(MUST_DETECT) - set(detected))


def test_a_flipped_byte_in_array_data_is_caught_by_its_checksum(tmp_path):
    """A state saved uncompressed-looking (random bytes do not compress) with one byte of its
    data changed on disk is refused: the CRC-32 stored beside each array catches what the
    storage layer reads back without complaint."""
    from delayjax.checkpoint import DamagedCheckpointError

    rng = np.random.default_rng(3)
    state = {"a": rng.integers(0, 256, 4096).astype(np.uint8)}
    ck = Checkpoints(tmp_path)
    ck.save(1, state, {})
    like = jax.eval_shape(lambda: state)
    chunks = [p for p in (tmp_path / "1" / "state").rglob("*") if p.is_file()]
    data_file = max(chunks, key=lambda p: p.stat().st_size)  # the array's bytes
    raw = bytearray(data_file.read_bytes())
    start = raw.find(state["a"][:64].tobytes())
    if start < 0:
        pytest.skip("the storage layer compressed or re-encoded the data")
    raw[start + 100] ^= 0x01
    data_file.write_bytes(bytes(raw))
    with pytest.raises(DamagedCheckpointError, match=r"CRC-32 mismatch"):
        Checkpoints(tmp_path, create=False).restore(like)
