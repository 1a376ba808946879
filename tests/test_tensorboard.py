"""The hand-written TensorBoard event writer, read back by tensorboard's own loader."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from learning.tensorboard import ScalarWriter, crc32c, encode_event, masked_crc32c


def test_crc32c_known_vectors() -> None:
    assert crc32c(b"") == 0
    assert crc32c(b"123456789") == 0xE3069283  # the CRC-32C check value (RFC 3720 / iSCSI)
    assert crc32c(bytes(32)) == 0x8A9136AA  # RFC 3720 B.4: 32 bytes of zeros
    assert masked_crc32c(b"") == 0xA282EAD8


def test_event_protobuf_matches_tensorflow_schema() -> None:
    pb = pytest.importorskip("tensorboard.compat.proto.event_pb2")
    raw = encode_event(12.5, 7, scalars={"loss/critic": 0.25, "rho": -1.5})
    ev = pb.Event.FromString(raw)
    assert ev.wall_time == 12.5 and ev.step == 7
    assert [(v.tag, v.simple_value) for v in ev.summary.value] == [("loss/critic", 0.25), ("rho", -1.5)]
    assert pb.Event.FromString(encode_event(1.0, file_version="brain.Event:2")).file_version == "brain.Event:2"
    assert pb.Event.FromString(encode_event(1.0, -3)).step == -3


def test_tensorboard_reads_the_file(tmp_path: Path) -> None:
    ea = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    with ScalarWriter(tmp_path) as w:
        for step in range(1, 51):
            w.add(step, {"critic": 1.0 / step, "updates_per_s": 30.0, "skip_inf": math.inf})
    acc = ea.EventAccumulator(str(tmp_path))
    acc.Reload()
    assert set(acc.Tags()["scalars"]) == {"critic", "updates_per_s"}
    events = acc.Scalars("critic")
    assert [e.step for e in events] == list(range(1, 51))
    assert events[9].value == pytest.approx(0.1, rel=1e-6)


def test_closed_writer_refuses(tmp_path: Path) -> None:
    w = ScalarWriter(tmp_path)
    w.close()
    with pytest.raises(ValueError, match="closed"):
        w.add(1, {"x": 1.0})


def test_two_writers_in_one_second_keep_both_files(tmp_path: Path) -> None:
    """`whirl train` then an online learner in one process and second: the second writer truncated the first's file."""
    with ScalarWriter(tmp_path) as a:
        a.add(1, {"x": 1.0})
    with ScalarWriter(tmp_path) as b:
        b.add(2, {"x": 2.0})
    assert a.path != b.path and a.path.stat().st_size == b.path.stat().st_size > 0  # (one event each)
