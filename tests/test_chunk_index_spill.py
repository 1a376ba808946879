"""The MCAP writer's chunk indexes on disk: the same file, byte for byte, and no index kept in memory."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from teleop.record.chunk_index_spill import SpilledChunkIndexes, spill_chunk_indexes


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


def test_the_recorders_memory_does_not_grow_with_its_chunks(tmp_path, monkeypatch) -> None:
    import teleop.record.recorder as R
    from tools.bench_record import writer_memory

    m = writer_memory(tmp_path, chunks=400)  # (what `whirl bench record` reports)
    assert m["index_on_disk"] and m["chunks"] > 300 and m["index_bytes_on_disk"] > 50 * m["chunks"]
    assert m["bytes_per_chunk"] < 40
    summary = make_reader(open(tmp_path / "memory.mcap", "rb")).get_summary()
    assert summary is not None and summary.statistics is not None
    assert len(summary.chunk_indexes) == summary.statistics.chunk_count > m["chunks"]
    assert [p.name for p in tmp_path.iterdir()] == ["memory.mcap"]  # (the spill file is gone)
    # the in-memory index it replaces, measured the same way (the bench's figure where mcap offers no place)
    (tmp_path / "memory.mcap").unlink()
    monkeypatch.setattr(R, "spill_chunk_indexes", lambda writer, directory: None)
    kept = writer_memory(tmp_path, chunks=400)
    assert not kept["index_on_disk"] and kept["chunks"] > 300 and kept["bytes_per_chunk"] > 300


def test_a_spill_file_cut_short_is_an_error_not_a_hang(tmp_path) -> None:
    _, spilled = _write(tmp_path, 5)
    assert spilled is not None
    spilled._file.truncate(30)
    spilled._file.seek(30)
    with pytest.raises(OSError, match="ended early"):
        list(spilled)


def test_a_chunk_index_file_that_cannot_be_created_is_a_typed_error_and_leaves_no_session_file(
    tmp_path, monkeypatch
) -> None:
    import tempfile

    from teleop.record.recorder import RecordingError, SessionMetadata, SessionRecorder

    def refuse(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(tempfile, "TemporaryFile", refuse)
    rec = SessionRecorder(tmp_path / "s.mcap", SessionMetadata(task="pick_cube", robot="sim"))
    with pytest.raises(RecordingError, match=r"cannot create the chunk index file beside .*s\.mcap: .*No space left"):
        rec.start()
    assert list(tmp_path.iterdir()) == []
    rec.stop()  # (nothing started: a no-op)
