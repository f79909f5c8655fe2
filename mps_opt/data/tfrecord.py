"""TFRecord framing without TensorFlow.

Each record is ``uint64 length | uint32 masked_crc32c(length) | data | uint32
masked_crc32c(data)``, little endian. The CRC32C is computed in C by ``google-crc32c``.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import Iterable, Iterator

import google_crc32c

from mps_opt.errors import InputError

_MASK_DELTA = 0xA282EAD8


def masked_crc32c(data: bytes) -> int:
    crc = google_crc32c.value(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def iter_records(path: str | os.PathLike, *, check_crc: bool = True) -> Iterator[bytes]:
    """Yield the payload of every record of a TFRecord file.

    Raises :class:`InputError` naming the file and the record index for an empty file,
    a truncated record, or a length/payload checksum mismatch.
    """
    path = Path(path)
    with _open(path) as f:
        index = 0
        while True:
            header = f.read(12)
            if not header:
                if index == 0:
                    raise InputError(path, "empty file, expected a TFRecord")
                return
            if len(header) < 12:
                raise InputError(path, "truncated record header", index)
            (length,) = struct.unpack("<Q", header[:8])
            (length_crc,) = struct.unpack("<I", header[8:])
            if check_crc and masked_crc32c(header[:8]) != length_crc:
                hint = " (not a TFRecord file?)" if index == 0 else ""
                raise InputError(path, f"corrupt record length checksum{hint}", index)
            data = f.read(length)
            if len(data) < length:
                raise InputError(path, f"truncated record: {len(data)} of {length} bytes", index)
            footer = f.read(4)
            if len(footer) < 4:
                raise InputError(path, "truncated record: missing payload checksum", index)
            if check_crc and masked_crc32c(data) != struct.unpack("<I", footer)[0]:
                raise InputError(path, "corrupt record payload checksum", index)
            yield data
            index += 1


_OFFSETS: dict[tuple, tuple[tuple[int, ...], InputError | None]] = {}


def record_offsets(path: str | os.PathLike) -> tuple[tuple[int, ...], InputError | None]:
    """(byte offsets of the records of a TFRecord file, the error of the first unreadable
    record or None). Reads only the 12-byte headers (length and its checksum) and seeks
    over the payloads: no payload is read or decoded. Cached per file (path, size,
    modification time), so a worker indexes each shard once."""
    path = Path(path)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    hit = _OFFSETS.get(key)
    if hit is not None:
        return hit
    offsets: list[int] = []
    error = None
    with _open(path) as f:
        pos = 0
        while pos < st.st_size:
            f.seek(pos)
            header = f.read(12)
            index = len(offsets)
            if len(header) < 12:
                error = InputError(path, "truncated record header", index)
                break
            (length,) = struct.unpack("<Q", header[:8])
            if masked_crc32c(header[:8]) != struct.unpack("<I", header[8:])[0]:
                hint = " (not a TFRecord file?)" if index == 0 else ""
                error = InputError(path, f"corrupt record length checksum{hint}", index)
                break
            if pos + 16 + length > st.st_size:
                error = InputError(path, "truncated record", index)
                break
            offsets.append(pos)
            pos += 16 + length
    if not offsets and error is None:
        error = InputError(path, "empty file, expected a TFRecord")
    if len(_OFFSETS) > 64:
        _OFFSETS.clear()
    _OFFSETS[key] = (tuple(offsets), error)
    return _OFFSETS[key]


def read_record(path: str | os.PathLike, index: int) -> bytes:
    """The payload of record ``index`` of a TFRecord file (checksums checked), by seeking
    to it through :func:`record_offsets`: O(1) records read, whatever the index."""
    offsets, error = record_offsets(path)
    if index >= len(offsets):
        if error is not None:  # records after a broken one cannot be located
            raise error
        raise InputError(path, f"has no scenario at record {index} ({len(offsets)} records)")
    with _open(Path(path)) as f:
        f.seek(offsets[index])
        (length,) = struct.unpack("<Q", f.read(12)[:8])  # its checksum was checked
        data = f.read(length)
        footer = f.read(4)
    if len(data) < length or len(footer) < 4:
        raise InputError(path, "truncated record", index)
    if masked_crc32c(data) != struct.unpack("<I", footer)[0]:
        raise InputError(path, "corrupt record payload checksum", index)
    return data


def _open(path: Path):
    try:
        return open(path, "rb")
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except IsADirectoryError:
        raise InputError(path, "is a directory, expected a TFRecord file") from None
    except OSError as e:
        raise InputError(path, f"cannot open: {e.strerror}") from None


def encode_record(data: bytes) -> bytes:
    header = struct.pack("<Q", len(data))
    return (
        header
        + struct.pack("<I", masked_crc32c(header))
        + data
        + struct.pack("<I", masked_crc32c(data))
    )


def write_records(path: str | os.PathLike, records: Iterable[bytes]) -> int:
    """Write records atomically (temp file + rename); return how many were written."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    n = 0
    with open(tmp, "wb") as f:
        for rec in records:
            f.write(encode_record(rec))
            n += 1
    os.replace(tmp, path)
    return n
