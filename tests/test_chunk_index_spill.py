"""The MCAP writer's chunk indexes on disk: the same file, byte for byte, and no index kept in memory."""

from __future__ import annotations

import io
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from teleop.interfaces import HandState
from teleop.record.chunk_index_spill import SpilledChunkIndexes, spill_chunk_indexes
from teleop.record.recorder import RecorderConfig, SessionMetadata, SessionRecorder


def _write(spill_dir: Path | None, chunks: int) -> tuple[bytes, SpilledChunkIndexes | None]:
    out = io.BytesIO()
    w = Writer(out, chunk_size=1 << 20, compression=CompressionType.LZ4)
    spilled = spill_chunk_indexes(w, spill_dir) if spill_dir is not None else None
    w.start(profile="", library="test")
    sid = w.register_schema("s", "jsonschema", b"{}")
    channels = [w.register_channel(f"/c{i}", "json", sid) for i in range(3)]
    rng = np.random.default_rng(0)
    t = 0
    for k in range(chunks):
        for _ in range(int(rng.integers(1, 6))):
            c = channels[int(rng.integers(0, 3))]
            t += int(rng.integers(1, 10_000_000))
            w.add_message(c, t, b'{"k": %d}' % k, t)
        w.flush()  # one chunk per round, as the recorder's flushes make them
    w.finish()
    return out.getvalue(), spilled


def test_a_spilled_index_writes_the_same_file_byte_for_byte(tmp_path) -> None:
    plain, _ = _write(None, 700)
    spilled_file, spilled = _write(tmp_path, 700)
    assert spilled is not None and len(spilled) == 700 and spilled.bytes > 700 * 50
    assert spilled_file == plain
    summary = make_reader(io.BytesIO(spilled_file)).get_summary()
    assert summary is not None and len(summary.chunk_indexes) == 700
    # the index is usable: a seeking read of one channel in a time window through it
    window = [m.log_time for _, _, m in make_reader(io.BytesIO(spilled_file)).iter_messages(topics=["/c1"])]
    assert window == sorted(window) and len(window) > 100
    assert list(tmp_path.iterdir()) == []  # (the spill file is unlinked: nothing on disk to clean up)


def test_reading_the_index_back_in_small_blocks_keeps_every_record_whole(tmp_path, monkeypatch) -> None:
    import teleop.record.chunk_index_spill as m

    monkeypatch.setattr(m, "_READ_BLOCK", 7)  # (records cross every block boundary)
    plain, _ = _write(None, 40)
    spilled_file, spilled = _write(tmp_path, 40)
    assert spilled_file == plain
    assert spilled is not None
    twice = [r.data for r in spilled] + [r.data for r in spilled]  # (iterating again reads it again)
    assert twice[:40] == twice[40:]


def test_a_writer_that_has_indexed_a_chunk_is_left_as_it_is(tmp_path) -> None:
    w = Writer(io.BytesIO())
    w.start()
    sid = w.register_schema("s", "jsonschema", b"{}")
    w.add_message(w.register_channel("/c", "json", sid), 1, b"{}", 1)
    w.flush()
    assert spill_chunk_indexes(w, tmp_path) is None
    assert spill_chunk_indexes(object(), tmp_path) is None  # (an mcap whose writer keeps no such list)


def test_the_recorders_memory_does_not_grow_with_its_chunks(tmp_path) -> None:
    config = RecorderConfig(flush_interval_s=1e-4, fsync_interval_s=10.0)  # a chunk per tick
    rec = SessionRecorder(tmp_path / "s.mcap", SessionMetadata(task="pick_cube", robot="sim"), config)
    q = np.zeros(16)

    def ticks(first: int, n: int) -> None:
        for k in range(first, first + n):
            t = k / 120
            rec.hand_command(t, q)
            rec.hand_state(HandState(t=t, q=q, dq=q, current_ma=q))
            rec.end_tick()
            time.sleep(0.0005)
        time.sleep(0.2)

    with rec:
        ticks(0, 100)
        assert rec._chunk_indexes is not None
        tracemalloc.start()
        try:
            before, n0 = tracemalloc.get_traced_memory()[0], len(rec._chunk_indexes)
            ticks(100, 600)
            grown, chunks = tracemalloc.get_traced_memory()[0] - before, len(rec._chunk_indexes) - n0
        finally:
            tracemalloc.stop()
    assert chunks > 200
    assert grown < 40 * chunks  # (in memory the indexes took ~570 B a chunk here)
    summary = make_reader(open(tmp_path / "s.mcap", "rb")).get_summary()
    assert summary is not None and summary.statistics is not None
    assert len(summary.chunk_indexes) == summary.statistics.chunk_count > 300
    assert [p.name for p in tmp_path.iterdir()] == ["s.mcap"]


def test_a_spill_file_cut_short_is_an_error_not_a_hang(tmp_path) -> None:
    _, spilled = _write(tmp_path, 5)
    assert spilled is not None
    spilled._file.truncate(30)
    spilled._file.seek(30)
    with pytest.raises(OSError, match="ended early"):
        list(spilled)
