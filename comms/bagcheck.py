"""Integrity checks of rosbag2 storage files before anything is read from them.

MCAP has checksums, and ``rosbags`` does not verify them: a chunk damaged on disk decodes
into wrong messages (or is skipped) and a replay publishes the damage. ``verify_bag``
walks every MCAP file of a bag record by record and checks

- each Chunk's ``uncompressed_crc`` (CRC-32 of its records after decompression: none,
  zstd or lz4, the compressions rosbags writes),
- the DataEnd record's ``data_section_crc`` (CRC-32 of every byte before it),
- the Footer's ``summary_crc`` (the summary section through the footer's offsets),
- the record structure itself (lengths that stay inside the file, the closing magic),

(a stored CRC of 0 means "not computed" in MCAP and is skipped), and sqlite3 files with
``PRAGMA integrity_check`` (sqlite stores no checksum of the data itself: a damaged message
blob is caught later by the CDR decoder, not here). Any failure raises ``BagError`` naming
the file, the record and its offset.
"""

from __future__ import annotations

import logging
import sqlite3
import struct
import zlib
from pathlib import Path
from typing import BinaryIO

from .errors import BagError

__all__ = ["add_mcap_checksums", "check_bag", "verify_bag", "verify_mcap", "verify_sqlite3"]

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
_HEADER, _FOOTER, _CHUNK, _DATA_END = 0x01, 0x02, 0x06, 0x0F
_REC = struct.Struct("<BQ")
_MAX_RECORD = 1 << 34  # 16 GiB: a longer record is a damaged length field


def storage_files(bag: str | Path) -> list[Path]:
    """The storage files of a bag directory (or the file itself)."""
    p = Path(bag)
    if p.is_file():
        return [p]
    if not p.is_dir():
        raise BagError(f"cannot open bag {p}: no such file or directory")
    files = sorted([*p.glob("*.mcap"), *p.glob("*.db3")])
    if not files:
        raise BagError(f"bag {p} has no .mcap or .db3 storage file")
    return files


def verify_bag(bag: str | Path) -> int:
    """Check every storage file of ``bag``; returns the number of checksums verified.

    Raises
    ------
    BagError
        A checksum does not match, the structure is damaged, or sqlite reports corruption.
    """
    checked = 0
    for f in storage_files(bag):
        if f.suffix == ".mcap":
            checked += verify_mcap(f)
        elif f.suffix == ".db3":
            verify_sqlite3(f)
            checked += 1
    return checked


def check_bag(bag: str | Path) -> None:
    """``verify_bag`` before a replay: raises ``BagError`` on damage and warns when an MCAP
    bag carries no checksum at all (written by rosbags without ``darhp record``), since its
    damage cannot be detected."""
    files = storage_files(bag)
    if verify_bag(bag) == 0 and any(f.suffix == ".mcap" for f in files):
        log.warning(
            "bag %s has no MCAP checksums (all CRCs 0): damage inside it cannot be detected", bag
        )


def _decompress(kind: str, data: bytes, size: int, where: str) -> bytes:
    if kind == "":
        return data
    try:
        if kind == "zstd":
            try:
                from compression import zstd  # type: ignore[import-not-found]  # Python >= 3.14
            except ImportError:
                from backports import zstd  # type: ignore[no-redef]
            return bytes(zstd.decompress(data))
        if kind == "lz4":
            import lz4.frame

            return bytes(lz4.frame.decompress(data))
    except ImportError as exc:
        raise BagError(f"{where}: cannot check a {kind} chunk ({exc})") from exc
    except Exception as exc:  # noqa: BLE001 - any decoder failure means damaged data; re-raised as BagError
        raise BagError(
            f"{where}: {kind} chunk does not decompress ({type(exc).__name__}: {exc})"
        ) from exc
    raise BagError(f"{where}: unknown chunk compression {kind!r}")


def _read_exact(f: BinaryIO, n: int, where: str) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise BagError(f"{where}: truncated ({len(data)} of {n} bytes)")
    return data


def verify_mcap(path: str | Path) -> int:
    """Verify one MCAP file (see the module docstring); returns the checksums verified."""
    path = Path(path)
    size = path.stat().st_size
    checked = 0
    with path.open("rb") as f:
        magic = f.read(len(MCAP_MAGIC))
        if magic != MCAP_MAGIC:
            raise BagError(f"{path}: not an MCAP file (bad leading magic)")
        data_crc = zlib.crc32(magic)
        summary_crc = 0
        summary_start: int | None = None
        in_data = True
        while True:
            offset = f.tell()
            head = f.read(_REC.size)
            if len(head) < _REC.size:
                raise BagError(f"{path}: ends at byte {offset} without a footer and closing magic")
            opcode, length = _REC.unpack(head)
            where = f"{path}: record 0x{opcode:02x} at byte {offset}"
            if length > _MAX_RECORD or offset + _REC.size + length > size:
                raise BagError(
                    f"{where}: length {length} runs past the end of the file ({size} bytes)"
                )
            body = _read_exact(f, length, where)
            if opcode == _DATA_END:
                (stored,) = struct.unpack_from("<I", body, 0)
                if stored and stored != data_crc:
                    raise BagError(
                        f"{where}: data section CRC mismatch (stored {stored:#010x}, "
                        f"computed {data_crc:#010x}): the file is damaged"
                    )
                checked += bool(stored)
                in_data = False
                continue
            if in_data:
                data_crc = zlib.crc32(body, zlib.crc32(head, data_crc))
            elif opcode != _FOOTER:
                if summary_start is None:
                    summary_start = offset
                summary_crc = zlib.crc32(body, zlib.crc32(head, summary_crc))
            if opcode == _CHUNK:
                checked += _check_chunk(body, where)
            elif opcode == _FOOTER:
                start, _offset_start, stored = struct.unpack_from("<QQI", body, 0)
                if stored and start:
                    crc = zlib.crc32(head + body[:16], summary_crc if summary_start == start else 0)
                    if summary_start != start:
                        raise BagError(
                            f"{where}: footer's summary_start {start} is not where the "
                            f"summary begins ({summary_start})"
                        )
                    if crc != stored:
                        raise BagError(
                            f"{where}: summary CRC mismatch (stored {stored:#010x}, "
                            f"computed {crc:#010x}): the file is damaged"
                        )
                    checked += 1
                tail = f.read(len(MCAP_MAGIC) + 1)
                if tail != MCAP_MAGIC:
                    raise BagError(
                        f"{path}: no closing magic after the footer (damaged or truncated)"
                    )
                return checked


def _check_chunk(body: bytes, where: str) -> int:
    try:
        _t0, _t1, usize, crc, clen = struct.unpack_from("<QQQII", body, 0)
        pos = 8 * 3 + 4 + 4
        compression = body[pos : pos + clen].decode()
        pos += clen
        (rlen,) = struct.unpack_from("<Q", body, pos)
        pos += 8
    except (struct.error, UnicodeDecodeError) as exc:
        raise BagError(f"{where}: malformed chunk header ({exc})") from exc
    if pos + rlen != len(body):
        raise BagError(f"{where}: chunk records length {rlen} does not fit the chunk")
    records = _decompress(compression, body[pos:], usize, where)
    if len(records) != usize:
        raise BagError(f"{where}: chunk decompresses to {len(records)} bytes, header says {usize}")
    if crc == 0:
        return 0
    got = zlib.crc32(records)
    if got != crc:
        raise BagError(
            f"{where}: chunk CRC mismatch (stored {crc:#010x}, computed {got:#010x}): "
            "the chunk is damaged"
        )
    return 1


def add_mcap_checksums(path: str | Path) -> int:
    """Write the CRCs an MCAP writer left at 0 (rosbags writes none): every chunk's
    ``uncompressed_crc``, the DataEnd ``data_section_crc`` and the footer's ``summary_crc``,
    in place, one pass. ``darhp record`` calls it on every file it closes. Returns the
    number of CRCs written."""
    path = Path(path)
    size = path.stat().st_size
    written = 0
    with path.open("r+b") as f:
        magic = f.read(len(MCAP_MAGIC))
        if magic != MCAP_MAGIC:
            raise BagError(f"{path}: not an MCAP file (bad leading magic)")
        data_crc = zlib.crc32(magic)
        summary_crc = 0
        in_data = True
        while True:
            offset = f.tell()
            head = _read_exact(f, _REC.size, f"{path}: byte {offset}")
            opcode, length = _REC.unpack(head)
            where = f"{path}: record 0x{opcode:02x} at byte {offset}"
            if length > _MAX_RECORD or offset + _REC.size + length > size:
                raise BagError(f"{where}: length {length} runs past the end of the file")
            body = bytearray(_read_exact(f, length, where))
            if opcode == _CHUNK:
                _t0, _t1, usize, crc, clen = struct.unpack_from("<QQQII", body, 0)
                pos = 32 + clen + 8
                records = _decompress(
                    body[32 : 32 + clen].decode(), bytes(body[pos:]), usize, where
                )
                struct.pack_into("<I", body, 24, zlib.crc32(records))
                written += 1
            elif opcode == _DATA_END:
                struct.pack_into("<I", body, 0, data_crc)
                written += 1
                in_data = False
            elif opcode == _FOOTER:
                struct.pack_into("<I", body, 16, zlib.crc32(head + body[:16], summary_crc))
                written += 1
            f.seek(offset + _REC.size)
            f.write(body)
            if opcode == _FOOTER:
                return written
            if in_data:
                data_crc = zlib.crc32(body, zlib.crc32(head, data_crc))
            elif opcode != _DATA_END:
                summary_crc = zlib.crc32(body, zlib.crc32(head, summary_crc))


def verify_sqlite3(path: str | Path) -> None:
    """``PRAGMA integrity_check`` of a rosbag2 sqlite3 file (opened read-only)."""
    path = Path(path)
    try:
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as db:
            rows = [r[0] for r in db.execute("PRAGMA integrity_check").fetchall()]
    except sqlite3.DatabaseError as exc:
        raise BagError(f"{path}: sqlite3 reports the database as damaged ({exc})") from exc
    if rows != ["ok"]:
        raise BagError(f"{path}: sqlite3 integrity check failed: {'; '.join(rows[:5])}")
