"""TensorBoard scalars without TensorFlow or the tensorboard package: a writer of the event-file format.

An event file (`events.out.tfevents.<time>.<host>.whirl`) is a TFRecord stream: per record a little-endian
uint64 length, the masked CRC-32C of those 8 bytes, the payload, the masked CRC-32C of the payload. Each
payload is a serialized `tensorflow.Event` protobuf; the first carries `file_version = "brain.Event:2"`,
the others `wall_time`, `step` and a `Summary` with one `simple_value` per tag. The few protobuf fields
needed are encoded by hand here (field numbers from tensorflow/core/util/event.proto and summary.proto):

    Event:   wall_time = 1 (double), step = 2 (int64), file_version = 3 (string), summary = 5 (Summary),
             session_log = 7 (SessionLog)
    Summary: value = 1 (repeated Value);  Value: tag = 1 (string), simple_value = 2 (float)
    SessionLog: status = 1 (enum; START = 1)

A resumed run's writer begins with a SessionLog START at the step it resumes after (`ScalarWriter(restart_step=)`):
TensorBoard then drops the earlier files' events at and past that step (logged after the checkpoint the run went
back to, and logged again now), as it does for TensorFlow's own restarted writers.

`tensorboard --logdir RUN` reads it; tests/test_tensorboard.py reads it back with tensorboard's own loader.
"""

from __future__ import annotations

import itertools
import math
import os
import socket
import struct
import time
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import BinaryIO, Self


def _crc32c_table() -> list[int]:
    poly = 0x82F63B78  # Castagnoli, reflected
    table = []
    for n in range(256):
        c = n
        for _ in range(8):
            c = (c >> 1) ^ poly if c & 1 else c >> 1
        table.append(c)
    return table


_TABLE = _crc32c_table()


def crc32c(data: bytes) -> int:
    crc = 0xFFFFFFFF
    for b in data:
        crc = _TABLE[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def masked_crc32c(data: bytes) -> int:
    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def _varint(n: int) -> bytes:
    if n < 0:
        n += 1 << 64  # int64 two's complement, as protobuf encodes negative varints
    out = bytearray()
    while True:
        byte = n & 0x7F
        n >>= 7
        if n:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def _key(field: int, wire: int) -> bytes:
    return _varint(field << 3 | wire)


def _bytes_field(field: int, data: bytes) -> bytes:
    return _key(field, 2) + _varint(len(data)) + data


def encode_event(wall_time: float, step: int | None = None, *, file_version: str | None = None,
                 scalars: Mapping[str, float] | None = None, session_start: bool = False) -> bytes:  # fmt: skip
    """A serialized `Event` protobuf."""
    out = _key(1, 1) + struct.pack("<d", wall_time)
    if step is not None:
        out += _key(2, 0) + _varint(int(step))
    if file_version is not None:
        out += _bytes_field(3, file_version.encode())
    if session_start:
        out += _bytes_field(7, _key(1, 0) + _varint(1))
    if scalars:
        values = b"".join(
            _bytes_field(1, _bytes_field(1, tag.encode()) + _key(2, 5) + struct.pack("<f", float(v)))
            for tag, v in scalars.items()
        )
        out += _bytes_field(5, values)
    return out


def encode_record(payload: bytes) -> bytes:
    header = struct.pack("<Q", len(payload))
    return header + struct.pack("<I", masked_crc32c(header)) + payload + struct.pack("<I", masked_crc32c(payload))


class ScalarWriter:
    """Appends scalars to a new event file in `logdir`; `add(step, {"tag": value})`. A NaN is written as it is
    (TensorBoard shows it), an infinity and a value that is no number are left out; call `flush()` or close it to
    make them visible."""

    def __init__(self, logdir: str | Path, flush_every: int = 20, restart_step: int | None = None) -> None:
        """`restart_step`: the run resumes from this step (its checkpoint's): events of earlier files past it are
        dropped by TensorBoard (the module docstring)."""
        self.logdir = Path(logdir)
        self.logdir.mkdir(parents=True, exist_ok=True)
        stem = f"events.out.tfevents.{int(time.time())}.{socket.gethostname()}.{os.getpid()}"
        for n in itertools.count():  # (a second writer in the same second and process: another name, never over it)
            self.path = self.logdir / (f"{stem}.whirl" if n == 0 else f"{stem}.whirl.{n:03d}")  # (read in name order)
            try:
                f = open(self.path, "xb")
                break
            except FileExistsError:
                continue
        self._pending = 0
        self.flush_every = flush_every
        f.write(encode_record(encode_event(time.time(), file_version="brain.Event:2")))
        if restart_step is not None:  # (TensorBoard keeps the events of steps < this one's)
            f.write(encode_record(encode_event(time.time(), restart_step + 1, session_start=True)))
        f.flush()
        self._f: BinaryIO | None = f

    def add(self, step: int, scalars: Mapping[str, float], wall_time: float | None = None) -> None:
        if self._f is None:
            raise ValueError(f"ScalarWriter for {self.path} is closed")
        clean = {k: float(v) for k, v in scalars.items() if isinstance(v, int | float) and not math.isinf(v)}
        self._f.write(encode_record(encode_event(time.time() if wall_time is None else wall_time, step, scalars=clean)))
        self._pending += 1
        if self._pending >= self.flush_every:
            self.flush()

    def flush(self) -> None:
        if self._f is not None:
            self._f.flush()
            self._pending = 0

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
