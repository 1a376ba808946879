"""Read an MCAP session file record by record, tolerating what a crash or a bad disk leaves behind.

Unlike a summary-based reader, this walks the data section from the start: a file cut short by a
SIGKILL (no summary, a partial last chunk) yields every message of every complete chunk; a chunk whose
CRC or compression is broken is skipped and reported, and the scan resynchronises on the next chunk
that validates. Problems are returned, never raised (the caller decides: `verify` fails on them,
`recover` and the reader carry on).
"""

from __future__ import annotations

import mmap
import struct
from collections.abc import Generator, Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk

from retarget.errors import WhirlError

MAGIC = b"\x89MCAP0\r\n"
_KNOWN = {int(o) for o in Opcode}
_U64 = struct.Struct("<Q")
#: The scan hands the pages of what it has read back every this many bytes: a file's map would otherwise keep the
#: whole file resident in the reader (4 GB of an 8 h session's, counted in its RSS, for `whirl sessions verify`).
RELEASE_BYTES = 32 << 20


def _release(mm: mmap.mmap, start: int, end: int) -> None:
    """Drop the map's pages of bytes [start, end) (page-aligned; the page cache keeps them for a next read)."""
    if hasattr(mm, "madvise") and hasattr(mmap, "MADV_DONTNEED") and end > start:
        mm.madvise(mmap.MADV_DONTNEED, start, end - start)


class SessionFileError(WhirlError):
    """A file is not an MCAP session file at all (missing, empty, wrong magic)."""


@dataclass
class ScanReport:
    path: Path
    size: int = 0
    complete: bool = False  # footer and trailing magic present
    truncated_at: int | None = None  # byte offset where the data stops making sense
    problems: list[str] = field(default_factory=list)
    chunks: int = 0
    bad_chunks: int = 0
    skipped_bytes: int = 0

    @property
    def ok(self) -> bool:
        return self.complete and not self.problems


@dataclass
class Records:
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: list[Metadata] = field(default_factory=list)


def _parse(opcode: int, body: bytes) -> object | None:
    s = ReadDataStream(BytesIO(body))
    if opcode == Opcode.CHUNK:
        return Chunk.read(s)
    if opcode == Opcode.MESSAGE:
        return Message.read(s, len(body))
    if opcode == Opcode.SCHEMA:
        return Schema.read(s)
    if opcode == Opcode.CHANNEL:
        return Channel.read(s)
    if opcode == Opcode.METADATA:
        return Metadata.read(s)
    if opcode == Opcode.HEADER:
        return Header.read(s)
    if opcode == Opcode.FOOTER:
        return Footer.read(s)
    if opcode == Opcode.DATA_END:
        return DataEnd.read(s)
    return None  # index and summary records: not needed to read the data


def _chunk_records(body: bytes) -> list[object]:
    chunk = Chunk.read(ReadDataStream(BytesIO(body)))
    return list(breakup_chunk(chunk, validate_crc=True))


def scan(
    path: str | Path, report: ScanReport | None = None, records: Records | None = None
) -> Generator[Message, None, None]:
    """Messages in file order. Schemas, channels and metadata go into `records` as they are met;
    problems into `report`."""
    path = Path(path)
    rep = report if report is not None else ScanReport(path)
    rec = records if records is not None else Records()
    try:
        f = open(path, "rb")  # closed by the with block below
    except OSError as exc:
        raise SessionFileError(f"cannot open session file {path}: {exc}") from exc
    with f:
        rep.size = size = f.seek(0, 2)
        if size < len(MAGIC):
            raise SessionFileError(f"{path} is empty or too short to be an MCAP file ({size} bytes)")
        mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        try:
            if mm[: len(MAGIC)] != MAGIC:
                raise SessionFileError(f"{path} is not an MCAP file (bad magic {bytes(mm[:8])!r})")
            yield from _walk(mm, size, rep, rec)
        finally:
            mm.close()


def _walk(mm: mmap.mmap, size: int, rep: ScanReport, rec: Records) -> Iterator[Message]:
    pos = len(MAGIC)
    released = 0  # the map's pages before this offset are handed back (`RELEASE_BYTES`)
    while pos < size:
        if pos - released >= RELEASE_BYTES:
            upto = pos - pos % mmap.PAGESIZE
            _release(mm, released, upto)
            released = upto
        if pos + 9 > size:
            rep.truncated_at = pos
            rep.problems.append(f"file ends inside a record header at byte {pos}")
            return
        opcode = mm[pos]
        (length,) = _U64.unpack_from(mm, pos + 1)
        if opcode not in _KNOWN:
            nxt = _resync(mm, pos + 1, size)
            rep.problems.append(f"unknown record opcode 0x{opcode:02x} at byte {pos} (corrupt); resync at {nxt}")
            if nxt is None:
                rep.truncated_at = pos
                return
            rep.skipped_bytes += nxt - pos
            pos = nxt
            continue
        end = pos + 9 + length
        if end > size:
            rep.truncated_at = pos
            rep.problems.append(f"file ends inside a {Opcode(opcode).name} record at byte {pos} (truncated)")
            return
        body = bytes(mm[pos + 9 : end])
        if opcode == Opcode.CHUNK:
            rep.chunks += 1
            try:
                inner = _chunk_records(body)
            except Exception as exc:
                rep.bad_chunks += 1
                rep.problems.append(f"corrupt chunk at byte {pos} ({type(exc).__name__}: {exc}); skipped")
                pos = end
                continue
            for r in inner:
                if isinstance(r, Message):
                    yield r
                elif isinstance(r, Schema):
                    rec.schemas[r.id] = r
                elif isinstance(r, Channel):
                    rec.channels[r.id] = r
            pos = end
            continue
        try:
            r = _parse(opcode, body)
        except Exception as exc:
            rep.problems.append(f"corrupt {Opcode(opcode).name} record at byte {pos} ({exc}); skipped")
            pos = end
            continue
        if isinstance(r, Message):
            yield r
        elif isinstance(r, Schema):
            rec.schemas[r.id] = r
        elif isinstance(r, Channel):
            rec.channels[r.id] = r
        elif isinstance(r, Metadata):
            rec.metadata.append(r)
        elif isinstance(r, Header):
            rec.header = r
        elif isinstance(r, Footer):
            rep.complete = mm[end : end + len(MAGIC)] == MAGIC
            if not rep.complete:
                rep.problems.append("footer without the trailing magic")
            return
        pos = end
    rep.truncated_at = pos
    rep.problems.append("no footer: the file was not closed (crash or kill); `whirl sessions recover` fixes it")


def _resync(mm: mmap.mmap, start: int, size: int) -> int | None:
    """The next offset where a chunk record that validates begins, or None."""
    pos = start
    while True:
        pos = mm.find(b"\x06", pos, size)
        if pos < 0 or pos + 9 > size:
            return None
        (length,) = _U64.unpack_from(mm, pos + 1)
        if 0 < length <= size - pos - 9:
            try:
                _chunk_records(bytes(mm[pos + 9 : pos + 9 + length]))
                return pos
            except Exception:
                pass
        pos += 1
