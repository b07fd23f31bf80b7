"""delayjax.replay against a plain numpy reference ring buffer that knows every slot's true time."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from delayjax import replay
from delayjax.replay import ReplayConfig

EXAMPLE = {
    "image": jax.ShapeDtypeStruct((2, 2, 3), jnp.uint8),
    "latent": jax.ShapeDtypeStruct((3,), jnp.float32),
    "is_first": jax.ShapeDtypeStruct((), jnp.bool_),
}

add_jit = jax.jit(replay.add)
sample_jit = jax.jit(replay.sample, static_argnums=(2, 3))
update_jit = jax.jit(replay.update)


class ReferenceRing:
    """Keeps every added step in a list and the true time of each ring slot (-1: unwritten)."""

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.history: list[dict] = []
        self.slot_time = np.full(capacity, -1)

    def add(self, step: dict) -> None:
        t = len(self.history)
        self.history.append(step)
        self.slot_time[t % self.capacity] = t

    def valid_starts(self, L: int) -> set[int]:
        T = len(self.history)
        return {
            s
            for s in range(T - L + 1)
            if all(self.slot_time[(s + k) % self.capacity] == s + k for k in range(L))
        }

    def window(self, env: int, start: int, L: int) -> dict:
        steps = [self.history[start + k] for k in range(L)]
        return {key: np.stack([s[key][env] for s in steps]) for key in steps[0]}


def random_step(rng: np.random.Generator, num_envs: int) -> dict:
    """Fresh nonzero data; the float latent makes every step distinguishable."""
    return {
        "image": rng.integers(1, 256, (num_envs, 2, 2, 3), dtype=np.uint8),
        "latent": rng.uniform(1.0, 2.0, (num_envs, 3)).astype(np.float32),
        "is_first": rng.random(num_envs) < 0.3,
    }


def fill(config: ReplayConfig, num_adds: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    state = replay.init(config, EXAMPLE)
    ref = ReferenceRing(config.capacity)
    for _ in range(num_adds):
        step = random_step(rng, config.num_envs)
        state = add_jit(state, step)
        ref.add(step)
    return state, ref


@settings(max_examples=25, deadline=None)
@given(
    capacity=st.integers(1, 9),
    length_frac=st.floats(0.0, 1.0),
    num_envs=st.integers(1, 3),
    extra_adds=st.integers(0, 30),
    seed=st.integers(0, 2**31 - 1),
)
def test_windows_match_reference(capacity, length_frac, num_envs, extra_adds, seed):
    L = max(1, round(length_frac * capacity))
    config = ReplayConfig(capacity=capacity, num_envs=num_envs, sequence_length=L)
    num_adds = L + extra_adds  # up to several wrap-arounds
    state, ref = fill(config, num_adds, seed)
    assert int(state.write) == num_adds
    assert int(state.filled) == min(num_adds, capacity)
    batch, (env, start) = sample_jit(state, jax.random.key(seed), 16, config)
    valid = ref.valid_starts(L)
    assert batch["image"].shape == (16, L, 2, 2, 3)
    for b in range(16):
        e, s = int(env[b]), int(start[b])
        assert 0 <= e < num_envs
        # Every step of the window is still stored and was written: the slot holds time s + k.
        assert s in valid
        assert all(ref.slot_time[(s + k) % capacity] == s + k for k in range(L))
        want = ref.window(e, s, L)
        for key in want:
            np.testing.assert_array_equal(np.asarray(batch[key][b]), want[key])


@pytest.mark.parametrize("num_adds", [5, 13, 21])  # before, after one and after two wraps
def test_start_distribution_covers_valid_starts_uniformly(num_adds):
    config = ReplayConfig(capacity=8, num_envs=2, sequence_length=3)
    state, ref = fill(config, num_adds)
    n = 24_000
    _, (env, start) = sample_jit(state, jax.random.key(1), n, config)
    cells = sorted({(e, s) for e in range(2) for s in ref.valid_starts(3)})
    pairs, counts = np.unique(
        np.stack([np.asarray(env), np.asarray(start)], 1), axis=0, return_counts=True
    )
    assert [tuple(p) for p in pairs.tolist()] == cells
    # Uniform: each count is Binomial(n, 1/m); allow 5 standard deviations per cell.
    m = len(cells)
    sd = np.sqrt(n * (1 / m) * (1 - 1 / m))
    assert np.max(np.abs(counts - n / m)) < 5 * sd


def test_dtypes_kept_and_jit_matches_eager():
    config = ReplayConfig(capacity=5, num_envs=2, sequence_length=2)
    state = replay.init(config, EXAMPLE)
    assert state.data["image"].dtype == jnp.uint8
    assert state.data["image"].shape == (2, 5, 2, 2, 3)
    assert state.write.dtype == jnp.int32 and state.filled.dtype == jnp.int32
    rng = np.random.default_rng(0)
    eager = state
    for _ in range(7):
        step = random_step(rng, 2)
        eager = replay.add(eager, step)
        state = add_jit(state, step)
    jax.tree.map(np.testing.assert_array_equal, eager, state)
    key = jax.random.key(3)
    eager_out = replay.sample(eager, key, 8, config)
    jit_out = sample_jit(state, key, 8, config)
    jax.tree.map(np.testing.assert_array_equal, eager_out, jit_out)
    assert jit_out[0]["image"].dtype == jnp.uint8
    assert jit_out[0]["is_first"].dtype == jnp.bool_


def test_add_under_scan():
    config = ReplayConfig(capacity=4, num_envs=2, sequence_length=2)
    rng = np.random.default_rng(0)
    steps = [random_step(rng, 2) for _ in range(6)]
    stacked = jax.tree.map(lambda *xs: np.stack(xs), *steps)
    state, _ = jax.lax.scan(
        lambda s, x: (replay.add(s, x), None), replay.init(config, EXAMPLE), stacked
    )
    ref = replay.init(config, EXAMPLE)
    for step in steps:
        ref = replay.add(ref, step)
    jax.tree.map(np.testing.assert_array_equal, state, ref)


def test_update_writes_exactly_the_sampled_steps():
    config = ReplayConfig(capacity=7, num_envs=3, sequence_length=3)
    state, _ = fill(config, 17)
    _, indices = sample_jit(state, jax.random.key(5), 6, config)
    rng = np.random.default_rng(9)
    new_latent = rng.uniform(5.0, 6.0, (6, 3, 3)).astype(np.float32)
    new = update_jit(state, indices, {"latent": new_latent})
    # Expected: for each (env, slot), the set of values written there.
    written: dict[tuple[int, int], list] = {}
    env, start = (np.asarray(x) for x in indices)
    for b in range(6):
        for k in range(3):
            written.setdefault((env[b], (start[b] + k) % 7), []).append(new_latent[b, k])
    old = np.asarray(state.data["latent"])
    got = np.asarray(new.data["latent"])
    for e in range(3):
        for slot in range(7):
            if (e, slot) in written:
                assert any(np.array_equal(got[e, slot], v) for v in written[(e, slot)])
            else:
                np.testing.assert_array_equal(got[e, slot], old[e, slot])
    for key in ("image", "is_first"):
        np.testing.assert_array_equal(new.data[key], state.data[key])
    assert int(new.write) == int(state.write) and int(new.filled) == int(state.filled)
    # A later sample of the same windows reads the written values back.
    again, _ = replay.sample(new, jax.random.key(5), 6, config)
    for b in range(6):
        for k in range(3):
            assert any(
                np.array_equal(again["latent"][b, k], v)
                for v in written[(env[b], (start[b] + k) % 7)]
            )


def test_update_skips_steps_overwritten_since_sampling():
    config = ReplayConfig(capacity=4, num_envs=1, sequence_length=3)
    state, _ = fill(config, 6)  # stores times 2..5
    indices = (jnp.array([0], jnp.int32), jnp.array([2], jnp.int32))  # times 2, 3, 4
    state = add_jit(state, random_step(np.random.default_rng(1), 1))  # time 6 overwrites time 2
    before = np.asarray(state.data["latent"])
    values = {"latent": np.full((1, 3, 3), 7.0, np.float32)}
    after = np.asarray(update_jit(state, indices, values).data["latent"])
    np.testing.assert_array_equal(after[0, 2], before[0, 2])  # slot of time 6: untouched
    np.testing.assert_array_equal(after[0, 3], 7.0)  # time 3
    np.testing.assert_array_equal(after[0, 0], 7.0)  # time 4
    np.testing.assert_array_equal(after[0, 1], before[0, 1])  # time 5: not in window


def test_config_errors():
    with pytest.raises(ValueError, match=r"sequence_length \(5\) must be <= capacity \(4\)"):
        ReplayConfig(capacity=4, num_envs=1, sequence_length=5)
    for bad in (0, -1, 2.0, True):
        with pytest.raises(ValueError, match="capacity must be a positive int"):
            ReplayConfig(capacity=bad, num_envs=1, sequence_length=1)
    with pytest.raises(ValueError, match="num_envs must be a positive int"):
        ReplayConfig(capacity=4, num_envs=0, sequence_length=1)


def test_sample_before_enough_steps():
    config = ReplayConfig(capacity=6, num_envs=2, sequence_length=3)
    state, _ = fill(config, 2)
    assert not bool(replay.can_sample(state, config))
    with pytest.raises(ValueError, match=r"2 steps stored per env, need sequence_length=3"):
        replay.sample(state, jax.random.key(0), 4, config)
    state, _ = fill(config, 3)
    assert bool(replay.can_sample(state, config))
    _, (_, start) = replay.sample(state, jax.random.key(0), 4, config)
    np.testing.assert_array_equal(start, 0)


def test_memory_limit_and_describe():
    config = ReplayConfig(capacity=1_000_000, num_envs=16, sequence_length=64)
    example = {
        "image": jax.ShapeDtypeStruct((64, 64, 3), jnp.uint8),
        "reward": jax.ShapeDtypeStruct((), jnp.float32),
    }
    need = 1_000_000 * 16 * (64 * 64 * 3 + 4)
    assert replay.memory_bytes(config, example) == need
    text = replay.describe(config, example)
    assert text.startswith("replay: 1,000,000 steps x 16 envs x 12,292 B/step")
    assert "image: uint8[64,64,3]" in text and "reward: float32[]" in text
    assert text.endswith(f"= {need / 2**30:.3g} GiB")
    with pytest.raises(ValueError, match=r"needs 183 GiB .* max_bytes allows 8 GiB"):
        replay.init(config, example, max_bytes=8 * 2**30)
    small = ReplayConfig(capacity=4, num_envs=2, sequence_length=2)
    state = replay.init(small, example, max_bytes=replay.memory_bytes(small, example))
    assert state.data["image"].shape == (2, 4, 64, 64, 3)


def test_update_and_add_contract_errors():
    config = ReplayConfig(capacity=4, num_envs=2, sequence_length=2)
    state, _ = fill(config, 3)
    _, indices = replay.sample(state, jax.random.key(0), 2, config)
    with pytest.raises(ValueError, match=r"keys \['deter'\] are not in the buffer"):
        update_jit(state, indices, {"deter": jnp.ones((2, 2, 3))})
    with pytest.raises(ValueError, match=r"is float32\[2, 2, 4\], expected float32\[2, 2, 3\]"):
        replay.update(state, indices, {"latent": jnp.ones((2, 2, 4))})
    with pytest.raises(ValueError, match="values have batch size 3"):
        replay.update(state, indices, {"latent": jnp.ones((3, 2, 3))})
    bad = random_step(np.random.default_rng(0), 2)
    bad["latent"] = bad["latent"].astype(np.float16)
    with pytest.raises(ValueError, match=r"leaf \['latent'\] is float16\[2, 3\]"):
        add_jit(state, bad)


@settings(max_examples=15, deadline=None)
@given(
    shards=st.sampled_from([2, 3]),
    per_shard=st.integers(1, 3),
    extra_adds=st.integers(0, 20),
    seed=st.integers(0, 2**31 - 1),
)
def test_sharded_windows_come_from_their_shards_envs_and_match_reference(
    shards, per_shard, extra_adds, seed
):
    num_envs, L, capacity = shards * per_shard, 3, 6
    config = ReplayConfig(capacity, num_envs, L, shards=shards)
    state, ref = fill(config, L + extra_adds, seed)
    rows = 4 * shards
    batch, (env, start) = sample_jit(state, jax.random.key(seed), rows, config)
    valid = ref.valid_starts(L)
    for b in range(rows):
        e, s = int(env[b]), int(start[b])
        assert e // per_shard == b // 4  # rows are shard-major, each from its own envs
        assert s in valid
        want = ref.window(e, s, L)
        for key in want:
            np.testing.assert_array_equal(np.asarray(batch[key][b]), want[key])


def test_sharded_sampling_is_uniform_within_each_shard():
    config = ReplayConfig(capacity=8, num_envs=4, sequence_length=3, shards=2)
    state, ref = fill(config, 13)
    n = 24_000
    _, (env, start) = sample_jit(state, jax.random.key(2), n, config)
    env, start = np.asarray(env), np.asarray(start)
    starts = sorted(ref.valid_starts(3))
    for g in range(2):
        rows = slice(g * n // 2, (g + 1) * n // 2)
        cells = [(e, s) for e in (2 * g, 2 * g + 1) for s in starts]
        pairs = list(zip(env[rows].tolist(), start[rows].tolist(), strict=True))
        counts = np.array([pairs.count(c) for c in cells])
        assert counts.sum() == n // 2  # nothing drawn outside the shard's envs or valid starts
        m, k = len(cells), n // 2
        assert np.max(np.abs(counts - k / m)) < 5 * np.sqrt(k / m * (1 - 1 / m))


def test_sharded_update_writes_what_the_unsharded_one_writes():
    """The same indices (one sharded sample) written back with ``shards`` and without: the
    sharded write uses group-local env indices, which must land on the same global envs."""
    config = ReplayConfig(capacity=9, num_envs=6, sequence_length=2, shards=3)
    state, _ = fill(config, 14, seed=4)
    # Windows that do not overlap, so that which of two writes wins is not in question.
    env = jnp.array([0, 1, 2, 3, 5, 4], jnp.int32)
    start = jnp.array([6, 9, 11, 8, 12, 10], jnp.int32)
    values = {"latent": np.random.default_rng(3).uniform(5, 6, (6, 2, 3)).astype(np.float32)}
    sharded = replay.update(state, (env, start), values, shards=3)
    plain = replay.update(state, (env, start), values)
    jax.tree.map(np.testing.assert_array_equal, sharded, plain)
    assert not np.array_equal(plain.data["latent"], state.data["latent"])
    with pytest.raises(ValueError, match="4 shards must divide the 6 envs and the batch size 6"):
        replay.update(state, (env, start), values, shards=4)


def test_shard_config_errors():
    with pytest.raises(ValueError, match=r"shards \(4\) must divide num_envs \(6\)"):
        ReplayConfig(capacity=4, num_envs=6, sequence_length=2, shards=4)
    with pytest.raises(ValueError, match="shards must be a positive int"):
        ReplayConfig(capacity=4, num_envs=6, sequence_length=2, shards=0)
    config = ReplayConfig(capacity=4, num_envs=6, sequence_length=2, shards=3)
    state, _ = fill(config, 3)
    with pytest.raises(ValueError, match="batch_size 4 does not split over the replay's 3 shards"):
        replay.sample(state, jax.random.key(0), 4, config)
