"""The MCAP writer's chunk indexes, kept on disk instead of in memory until the file's summary is written.

`mcap.writer.Writer` keeps one `ChunkIndex` object per chunk for the summary it writes at `finish()`. The
recorder closes a chunk every 0.2 s, so in memory that list grows without bound (measured with tracemalloc: 0.54 kB
a chunk of two channels, 1.1 kB in a scripted teleop session, 0.32 MB a minute: ~150 MB over 8 h).
`SpilledChunkIndexes` takes the list's place: each index is serialised as the summary's record when it is appended,
written to an anonymous temporary file, and read back as those bytes when `finish()` iterates over it, so the summary
is byte for byte the one the list would give.

`spill_chunk_indexes(writer, directory)` installs it on a writer that has not written a chunk yet, and returns
it (None when this mcap version keeps its indexes elsewhere: the writer then keeps them in memory, as before).
"""

from __future__ import annotations

import struct
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from mcap.data_stream import RecordBuilder
from mcap.records import ChunkIndex

_HEADER = struct.Struct("<BQ")  # a record's opcode and content length [bytes]
_READ_BLOCK = 1 << 20  # [bytes]

_ATTRIBUTE = "_Writer__chunk_indices"  # (mcap.writer.Writer's private list, which `finish()` iterates over)


class _RawRecord:
    """An already-serialised record: `write` appends its bytes, as `ChunkIndex.write` would have written them."""

    __slots__ = ("data",)

    def __init__(self, data: bytes) -> None:
        self.data = data

    def write(self, stream: RecordBuilder) -> None:
        stream.write(self.data)


class SpilledChunkIndexes:
    """The list the writer appends its chunk indexes to, on disk: `append`, `len` and iteration (in order)."""

    def __init__(self, directory: Path | None = None) -> None:
        # An unlinked file: nothing is left behind when the process dies, and it lives on the session's disk.
        self._file = tempfile.TemporaryFile(prefix=".whirl-chunk-index-", dir=directory)
        self._count = 0
        self.bytes = 0  # written so far

    def append(self, index: ChunkIndex) -> None:
        builder = RecordBuilder()
        index.write(builder)
        data = builder.end()
        self._file.write(data)
        self._count += 1
        self.bytes += len(data)

    def __len__(self) -> int:
        return self._count

    def __iter__(self) -> Iterator[_RawRecord]:
        f = self._file
        f.flush()
        end = f.tell()
        f.seek(0)
        buf, pos = b"", 0

        def have(n: int) -> None:  # at least n bytes of buf from pos on
            nonlocal buf, pos
            while len(buf) - pos < n:
                more = f.read(_READ_BLOCK)
                if not more:
                    raise OSError(f"the chunk index file ended early ({self._count} records, {end} bytes written)")
                buf, pos = buf[pos:] + more, 0

        try:
            for _ in range(self._count):
                have(_HEADER.size)
                size = _HEADER.size + _HEADER.unpack_from(buf, pos)[1]
                have(size)
                yield _RawRecord(buf[pos : pos + size])
                pos += size
        finally:
            f.seek(end)  # (further appends go after what is there, whether or not the iteration ran to its end)

    def close(self) -> None:
        self._file.close()


def spill_chunk_indexes(writer: Any, directory: Path | None = None) -> SpilledChunkIndexes | None:
    """Replace `writer`'s in-memory chunk index list by a `SpilledChunkIndexes`; None if this mcap has no such list
    or the writer has already indexed a chunk (the writer is then left as it is)."""
    current = getattr(writer, _ATTRIBUTE, None)
    if not isinstance(current, list) or current:
        return None
    spilled = SpilledChunkIndexes(directory)
    setattr(writer, _ATTRIBUTE, spilled)
    return spilled
