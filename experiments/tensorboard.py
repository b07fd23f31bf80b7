"""A minimal TensorBoard scalar writer with no TensorFlow, PyTorch or protobuf dependency.

``EventWriter(run_dir)`` writes one event file, ``events.out.tfevents.<unix
time>.<hostname>.<pid>.delayjax``, in ``run_dir``: TFRecord-framed ``Event`` protocol buffers,
hand-encoded here. The first record carries ``file_version = "brain.Event:2"``; every later one
holds a ``Summary`` of ``simple_value`` scalars at one step. View with::

    tensorboard --logdir RUN_DIR

(or the parent of several run directories, to compare runs). Resuming a run: a new writer in an
existing directory starts a new file beside the old ones and TensorBoard merges all files of a
directory into one run, read in file-name order (the name starts with the creation time). Where a
resumed run logs again steps already logged, TensorBoard's Python loader (``EventAccumulator``)
drops the older points from the first repeated step on; other loaders may show both.

Only what scalars need is encoded. The record framing is TFRecord's: the data length as uint64
little-endian, the masked CRC32C of those 8 bytes (uint32 little-endian), the data, and the masked
CRC32C of the data. The messages (from TensorBoard's ``event.proto`` and ``summary.proto``)::

    Event         { double wall_time = 1; int64 step = 2; string file_version = 3;
                    Summary summary = 5; }
    Summary       { repeated Value value = 1; }
    Summary.Value { string tag = 1; float simple_value = 2; }  // simple_value is in a oneof
"""

from __future__ import annotations

import math
import numbers
import operator
import os
import pathlib
import socket
import struct
import time
from collections.abc import Mapping
from types import TracebackType

__all__ = ["FILE_VERSION", "EventWriter", "crc32c", "encode_event", "masked_crc32c", "tf_record"]

FILE_VERSION = "brain.Event:2"

# --- CRC32C (Castagnoli), for the TFRecord checksums -----------------------------------------

_CRC32C_POLY = 0x82F63B78  # 0x1EDC6F41 bit-reversed: the CRC is computed LSB first
_MASK_DELTA = 0xA282EAD8
_U32 = 0xFFFFFFFF
_U64 = 0xFFFFFFFFFFFFFFFF


def _crc32c_table() -> tuple[int, ...]:
    """The 256 CRC32C remainders of one byte, for the byte-at-a-time loop of ``crc32c``."""
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ _CRC32C_POLY if crc & 1 else crc >> 1
        table.append(crc)
    return tuple(table)


_CRC32C_TABLE = _crc32c_table()


def crc32c(data: bytes) -> int:
    """CRC32C (Castagnoli) of ``data``, an unsigned 32-bit int; ``b"123456789"`` -> 0xE3069283."""
    crc = _U32
    table = _CRC32C_TABLE
    for byte in data:
        crc = table[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ _U32


def masked_crc32c(data: bytes) -> int:
    """TFRecord's masked CRC32C: the CRC rotated right by 15 bits plus 0xA282EAD8, mod 2**32."""
    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & _U32


def tf_record(data: bytes) -> bytes:
    """``data`` framed as one TFRecord: length, masked CRC of the length, data, masked CRC."""
    length = struct.pack("<Q", len(data))
    return b"".join(
        (
            length,
            struct.pack("<I", masked_crc32c(length)),
            data,
            struct.pack("<I", masked_crc32c(data)),
        )
    )


# --- Protocol buffer wire format -------------------------------------------------------------

_VARINT, _FIXED64, _LENGTH_DELIMITED, _FIXED32 = 0, 1, 2, 5  # wire types


def _varint(value: int) -> bytes:
    """Base-128 varint of a non-negative int: 7 bits a byte, least significant first."""
    out = bytearray()
    while value > 0x7F:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def _key(field: int, wire_type: int) -> bytes:
    """A field's key: the varint of ``field << 3 | wire_type``."""
    return _varint(field << 3 | wire_type)


def _int64_field(field: int, value: int) -> bytes:
    """An int64 field; negative values are sent as their 64-bit two's complement (10 bytes)."""
    return _key(field, _VARINT) + _varint(value & _U64)


def _double_field(field: int, value: float) -> bytes:
    """A double field: fixed64, IEEE 754 binary64 little-endian."""
    return _key(field, _FIXED64) + struct.pack("<d", value)


def _float_field(field: int, value: float) -> bytes:
    """A float field: fixed32, ``value`` rounded to IEEE 754 binary32 (overflow gives +-inf)."""
    try:
        packed = struct.pack("<f", value)
    except OverflowError:  # finite, but rounds past the largest float32
        packed = struct.pack("<f", math.copysign(math.inf, value))
    return _key(field, _FIXED32) + packed


def _bytes_field(field: int, value: bytes) -> bytes:
    """A length-delimited field (string, bytes or embedded message): key, varint length, data."""
    return _key(field, _LENGTH_DELIMITED) + _varint(len(value)) + value


def _string_field(field: int, value: str) -> bytes:
    """A string field, UTF-8 encoded."""
    return _bytes_field(field, value.encode("utf-8"))


def encode_summary_value(tag: str, value: float) -> bytes:
    """``Summary.Value{tag, simple_value}``; ``simple_value`` is written even when 0.0, since it
    is a oneof member (left out, TensorBoard would not see a scalar)."""
    return _string_field(1, tag) + _float_field(2, value)


def encode_summary(values: Mapping[str, float]) -> bytes:
    """``Summary{value: [...]}``, one ``Summary.Value`` per (tag, scalar), in order."""
    return b"".join(_bytes_field(1, encode_summary_value(t, v)) for t, v in values.items())


def encode_event(
    wall_time: float,
    step: int = 0,
    file_version: str | None = None,
    summary: Mapping[str, float] | None = None,
) -> bytes:
    """An ``Event``: ``wall_time``, ``step`` and either ``file_version`` or a ``summary`` of
    scalars. As protobuf does, a ``wall_time`` of +0.0 and a ``step`` of 0 (proto3 defaults) are
    left out, so the bytes are those of protobuf's own serializer."""
    out = b""
    if struct.pack("<d", wall_time) != bytes(8):
        out += _double_field(1, wall_time)
    if step:
        out += _int64_field(2, step)
    if file_version is not None:
        out += _string_field(3, file_version)
    if summary is not None:
        out += _bytes_field(5, encode_summary(summary))
    return out


# --- The writer ------------------------------------------------------------------------------


_REAL_KINDS = ("b", "i", "u", "f")  # NumPy dtype kinds: bool, signed, unsigned, floating


def _as_float(tag: str, value: object) -> float:
    """``value`` as a float, or a ``TypeError`` naming ``tag``. Accepts real numbers (Python,
    NumPy) and 0-d arrays of bool/int/float dtype (NumPy, JAX); NaN and inf pass unchanged."""
    dtype = getattr(value, "dtype", None)
    is_0d = getattr(value, "shape", None) == () and getattr(dtype, "kind", None) in _REAL_KINDS
    if not (isinstance(value, numbers.Real) or is_0d):
        raise TypeError(
            f"scalar {tag!r}: expected a real number, got {type(value).__name__} {value!r:.80}"
        )
    try:
        return float(value)  # type: ignore[arg-type]
    except OverflowError:  # an int beyond the double range
        return math.copysign(math.inf, value)  # type: ignore[arg-type]


def _check_tag(tag: object) -> str:
    if not isinstance(tag, str):
        raise TypeError(f"scalar tag must be a str, got {type(tag).__name__} {tag!r:.80}")
    return tag


def _check_step(step: object) -> int:
    try:
        step = operator.index(step)  # type: ignore[arg-type]
    except TypeError:
        raise TypeError(f"step must be an int, got {type(step).__name__} {step!r:.80}") from None
    if not -(2**63) <= step < 2**63:
        raise ValueError(f"step {step} does not fit in an int64")
    return step


class EventWriter:
    """Writes scalars to a new TensorBoard event file in ``logdir`` (created if missing).

    >>> with EventWriter("runs/example") as writer:  # doctest: +SKIP
    ...     writer.scalar("loss", 0.5, step=10)
    ...     writer.scalars({"return": 12.0, "length": 100}, step=10, prefix="eval/")

    Records are buffered; ``flush`` (or ``close``, or leaving the ``with`` block) writes them
    out. Values are stored as float32, as TensorBoard's ``simple_value``.
    """

    def __init__(self, logdir: str | pathlib.Path) -> None:
        self.logdir = pathlib.Path(logdir)
        self.logdir.mkdir(parents=True, exist_ok=True)
        now = time.time()
        name = f"events.out.tfevents.{int(now)}.{socket.gethostname()}.{os.getpid()}.delayjax"
        # Exclusive creation: a second writer opened by this process in the same second must not
        # truncate the first file, so it gets a ".1", ".2", ... suffix instead.
        self.path = self.logdir / name
        for n in range(1, 1000):
            try:
                self._file = self.path.open("xb")
                break
            except FileExistsError:
                self.path = self.logdir / f"{name}.{n}"
        else:
            raise FileExistsError(f"too many event files named {name}* in {self.logdir}")
        self._write(encode_event(now, file_version=FILE_VERSION))

    def scalar(self, tag: str, value: float, step: int, wall_time: float | None = None) -> None:
        """Logs one scalar at ``step`` (``wall_time`` defaults to now, in seconds since epoch)."""
        self._summary({_check_tag(tag): _as_float(tag, value)}, step, wall_time)

    def scalars(self, values: Mapping[str, float], step: int, prefix: str = "") -> None:
        """Logs several scalars at ``step`` in one event, tagged ``prefix + name`` (e.g.
        ``prefix="train/"``). Nothing is written if any value is not a real number."""
        summary = {}
        for name, value in values.items():
            tag = prefix + _check_tag(name)
            summary[tag] = _as_float(tag, value)
        self._summary(summary, step, None)

    def flush(self) -> None:
        """Writes buffered records to the operating system."""
        self._file.flush()

    def close(self) -> None:
        """Flushes and closes the file; calling it again does nothing."""
        self._file.close()

    @property
    def closed(self) -> bool:
        return self._file.closed

    def __enter__(self) -> EventWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()

    def _summary(self, summary: dict[str, float], step: int, wall_time: float | None) -> None:
        step = _check_step(step)
        wall_time = time.time() if wall_time is None else float(wall_time)
        self._write(encode_event(wall_time, step=step, summary=summary))

    def _write(self, event: bytes) -> None:
        if self._file.closed:
            raise ValueError(f"EventWriter for {self.path} is closed")
        self._file.write(tf_record(event))
