"""The TensorBoard event writer, checked against TensorBoard's own readers and protobuf classes,
hard-coded CRC32C vectors and an independent parse of the raw record framing."""

from __future__ import annotations

import math
import pathlib
import struct
import time

import numpy as np
import pytest
from tensorboard.backend.event_processing import event_accumulator, event_file_loader
from tensorboard.compat.proto import event_pb2, summary_pb2
from tensorboard.compat.tensorflow_stub import pywrap_tensorflow as tb_stub

from experiments.tensorboard import (
    FILE_VERSION,
    EventWriter,
    crc32c,
    encode_event,
    masked_crc32c,
    tf_record,
)

U32 = 0xFFFFFFFF


def _rng() -> tuple[np.random.Generator, int]:
    """A freshly seeded generator and its seed (printed in failure messages)."""
    seed = int(np.random.SeedSequence().entropy) % 2**63
    return np.random.default_rng(seed), seed


def _event_files(logdir: pathlib.Path) -> list[pathlib.Path]:
    return sorted(logdir.glob("events.out.tfevents.*"))


def _accumulate(logdir: pathlib.Path) -> event_accumulator.EventAccumulator:
    acc = event_accumulator.EventAccumulator(
        str(logdir),
        size_guidance={event_accumulator.SCALARS: 0},  # keep every point
    )
    acc.Reload()
    return acc


def _load_events(path: pathlib.Path) -> list[event_pb2.Event]:
    """Every Event in one file, via TensorBoard's loader (no read-time migration)."""
    return list(event_file_loader.LegacyEventFileLoader(str(path)).Load())


def _same_float32(got: float, want: float) -> bool:
    want32 = float(np.float32(want))
    return (math.isnan(got) and math.isnan(want32)) or got == want32


# --- Read back with TensorBoard --------------------------------------------------------------


def test_tensorboard_reads_back_tags_steps_values_and_wall_times(tmp_path):
    rng, seed = _rng()
    tags = ["loss", "train/return", "eval/return", "grad_norm"]
    steps = np.cumsum(rng.integers(1, 1000, size=6)).tolist()
    # Magnitudes from 1e-30 to 1e30 exercise float32 rounding; 0, inf and nan are kept as such.
    values = rng.standard_normal((len(steps), len(tags))) * 10.0 ** rng.uniform(-30, 30)
    values[0, 0], values[1, 1], values[2, 2], values[3, 3] = 0.0, np.inf, -np.inf, np.nan
    wall_times = 1.7e9 + np.sort(rng.uniform(0, 1e6, size=len(steps)))

    logdir = tmp_path / "run"
    with EventWriter(logdir) as writer:
        for i, step in enumerate(steps[:3]):  # one event per scalar, explicit wall time
            for j, tag in enumerate(tags):
                writer.scalar(tag, values[i, j], step, wall_time=wall_times[i])
        writer.flush()
        before = writer.path.stat().st_size
        assert before > 0
        lo = time.time()
        for i, step in enumerate(steps[3:], start=3):  # one event for all scalars, wall time now
            writer.scalars({tag: float(values[i, j]) for j, tag in enumerate(tags)}, step)
        hi = time.time()
    assert writer.closed

    [path] = _event_files(logdir)
    assert path.name.startswith("events.out.tfevents.") and path.name.endswith(".delayjax")
    events = _load_events(path)
    # A record failing its CRC check would be dropped silently by the loader: count them.
    assert len(events) == 1 + 3 * len(tags) + (len(steps) - 3), seed
    assert events[0].file_version == FILE_VERSION
    assert abs(events[0].wall_time - int(path.name.split(".")[3])) < 2

    acc = _accumulate(logdir)
    assert sorted(acc.Tags()["scalars"]) == sorted(tags)
    assert acc.file_version == 2.0
    for j, tag in enumerate(tags):
        points = acc.Scalars(tag)
        assert [p.step for p in points] == steps, (seed, tag)
        for i, point in enumerate(points):
            assert _same_float32(point.value, values[i, j]), (seed, tag, i, point, values[i, j])
            if i < 3:
                assert point.wall_time == wall_times[i], (seed, tag, i)
            else:
                assert lo <= point.wall_time <= hi, (seed, tag, i)


def test_scalars_prefix_and_numpy_scalars(tmp_path):
    with EventWriter(tmp_path) as writer:
        writer.scalars(
            {"a": np.float32(1.5), "b": np.int64(-3), "c": np.array(2.25), "d": True},
            step=7,
            prefix="train/",
        )
    acc = _accumulate(tmp_path)
    got = {tag: [(p.step, p.value) for p in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}
    assert got == {
        "train/a": [(7, 1.5)],
        "train/b": [(7, -3.0)],
        "train/c": [(7, 2.25)],
        "train/d": [(7, 1.0)],
    }


def test_encoding_matches_protobuf_serialization():
    """Byte-for-byte the same as protobuf's serializer, including multi-byte varints (long tags,
    large summaries, large and negative steps), UTF-8 tags and a 0.0 value (a oneof member, so it
    must be written)."""
    rng, seed = _rng()
    cases = [
        (1.5, 0, {"x": 0.0}),
        (1.7e9 + 0.125, 1, {"loss": 0.25, "é/∑": -1e-3}),
        (0.0, 2**63 - 1, {"t" * 200: 3.0}),
        (123.0, -5, {f"tag{i}": float(v) for i, v in enumerate(rng.standard_normal(40))}),
        (1e9, 300, {"big": 1e39, "small": -1e39}),  # beyond float32: +-inf
    ]
    for wall_time, step, values in cases:
        ours = encode_event(wall_time, step=step, summary=values)
        summary = summary_pb2.Summary(
            value=[summary_pb2.Summary.Value(tag=t, simple_value=v) for t, v in values.items()]
        )
        reference = event_pb2.Event(wall_time=wall_time, step=step, summary=summary)
        assert ours == reference.SerializeToString(deterministic=True), (seed, step)
        parsed = event_pb2.Event.FromString(ours)
        assert parsed.step == step and parsed.wall_time == wall_time
    empty = event_pb2.Event(wall_time=-0.0, summary=summary_pb2.Summary())  # -0.0 is written
    assert encode_event(-0.0, summary={}) == empty.SerializeToString()
    version = event_pb2.Event(wall_time=2.0, file_version=FILE_VERSION)
    assert encode_event(2.0, file_version=FILE_VERSION) == version.SerializeToString()


# --- CRC32C ------------------------------------------------------------------------------------

# Published CRC32C check values: the CRC catalogue ("123456789") and RFC 3720, appendix B.4.
CRC32C_VECTORS = [
    (b"", 0x00000000),
    (b"a", 0xC1D04330),
    (b"123456789", 0xE3069283),
    (bytes(32), 0x8A9136AA),
    (b"\xff" * 32, 0x62A8AB43),
    (bytes(range(32)), 0x46DD794E),
    (bytes(range(31, -1, -1)), 0x113FDB5C),
]


@pytest.mark.parametrize(("data", "expected"), CRC32C_VECTORS)
def test_crc32c_known_vectors(data, expected):
    assert crc32c(data) == expected


def test_crc32c_matches_other_implementations():
    google_crc32c = pytest.importorskip("google_crc32c")
    rng, seed = _rng()
    for n in [1, 2, 3, 7, 8, 255, 256, 1000, 4099]:
        data = rng.integers(0, 256, size=n, dtype=np.uint8).tobytes()
        assert crc32c(data) == google_crc32c.value(data), (seed, n)
        assert crc32c(data) == tb_stub.crc32c(data), (seed, n)


def test_masked_crc32c():
    assert masked_crc32c(b"") == 0xA282EAD8  # crc 0: only the delta
    assert masked_crc32c(b"123456789") == 0xC78AB0E5
    rng, seed = _rng()
    for n in [0, 1, 8, 100]:
        data = rng.integers(0, 256, size=n, dtype=np.uint8).tobytes()
        assert masked_crc32c(data) == tb_stub.masked_crc32c(data), (seed, n)


# --- Record framing, parsed independently ---------------------------------------------------


def _mask(crc: int) -> int:
    rotated = ((crc >> 15) | (crc << 17)) & U32
    return (rotated + 0xA282EAD8) & U32


def _reference_crc32c(data: bytes) -> int:
    """Bitwise CRC32C, no table: an implementation independent of the module's."""
    crc = U32
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0x82F63B78 & -(crc & 1))
    return crc ^ U32


def _parse_records(raw: bytes) -> list[bytes]:
    """Splits TFRecord bytes into payloads, checking both masked CRCs of every record."""
    records, pos = [], 0
    while pos < len(raw):
        assert len(raw) - pos >= 12, "truncated header"
        header = raw[pos : pos + 8]
        (length,) = struct.unpack("<Q", header)
        (length_crc,) = struct.unpack("<I", raw[pos + 8 : pos + 12])
        assert length_crc == _mask(_reference_crc32c(header))
        data = raw[pos + 12 : pos + 12 + length]
        assert len(data) == length, "truncated data"
        (data_crc,) = struct.unpack("<I", raw[pos + 12 + length : pos + 16 + length])
        assert data_crc == _mask(_reference_crc32c(data))
        records.append(data)
        pos += 16 + length
    assert pos == len(raw)
    return records


def test_reference_crc_matches_vectors():
    for data, expected in CRC32C_VECTORS:
        assert _reference_crc32c(data) == expected


def test_record_framing_parsed_from_raw_bytes(tmp_path):
    assert _parse_records(tf_record(b"")) == [b""]
    assert tf_record(b"") == bytes(8) + struct.pack("<I", _mask(_reference_crc32c(bytes(8)))) + (
        struct.pack("<I", 0xA282EAD8)
    )
    payload = bytes(range(256)) * 3
    assert _parse_records(tf_record(payload)) == [payload]

    with EventWriter(tmp_path) as writer:
        writer.scalar("a", 1.0, 1, wall_time=10.0)
        writer.scalars({"b": 2.0, "c": -0.5}, 2)
    [path] = _event_files(tmp_path)
    events = [event_pb2.Event.FromString(r) for r in _parse_records(path.read_bytes())]
    assert len(events) == 3
    assert events[0].file_version == FILE_VERSION and not events[0].HasField("summary")
    assert events[1].wall_time == 10.0 and events[1].step == 1
    assert [(v.tag, v.simple_value) for v in events[1].summary.value] == [("a", 1.0)]
    assert events[2].step == 2
    assert [(v.tag, v.simple_value) for v in events[2].summary.value] == [("b", 2.0), ("c", -0.5)]


# --- Bad input ---------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", ["1.0", None, [1.0], np.zeros(2), 1j, b"x"])
def test_non_numeric_value_is_a_type_error_naming_the_tag(tmp_path, bad):
    with EventWriter(tmp_path) as writer:
        with pytest.raises(TypeError, match="'loss'"):
            writer.scalar("loss", bad, 1)
        with pytest.raises(TypeError, match="'train/bad'"):
            writer.scalars({"ok": 1.0, "bad": bad}, 1, prefix="train/")
    [path] = _event_files(tmp_path)
    assert len(_parse_records(path.read_bytes())) == 1  # only the version record


def test_bad_step_tag_and_closed_writer(tmp_path):
    writer = EventWriter(tmp_path)
    with pytest.raises(TypeError, match="step"):
        writer.scalar("a", 1.0, 1.5)
    with pytest.raises(ValueError, match="int64"):
        writer.scalar("a", 1.0, 2**63)
    with pytest.raises(TypeError, match="tag"):
        writer.scalars({1: 1.0}, 0)
    writer.close()
    writer.close()  # idempotent
    with pytest.raises(ValueError, match="closed"):
        writer.scalar("a", 1.0, 1)


# --- Resume ------------------------------------------------------------------------------------


def test_two_writers_in_one_directory_are_merged(tmp_path):
    rng, seed = _rng()
    values = rng.standard_normal(10)
    with EventWriter(tmp_path) as first:
        for step in range(5):
            first.scalar("loss", values[step], step)
    with EventWriter(tmp_path) as second:  # the resumed run: a second file, same directory
        for step in range(5, 10):
            second.scalar("loss", values[step], step)
    files = _event_files(tmp_path)
    assert len(files) == 2 and first.path != second.path
    assert all(len(_load_events(f)) == 6 for f in files)

    points = _accumulate(tmp_path).Scalars("loss")
    assert [p.step for p in points] == list(range(10)), seed
    assert all(_same_float32(p.value, v) for p, v in zip(points, values, strict=True)), seed
