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
    try:
        f = open(path, "rb")
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except IsADirectoryError:
        raise InputError(path, "is a directory, expected a TFRecord file") from None
    except OSError as e:
        raise InputError(path, f"cannot open: {e.strerror}") from None
    with f:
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
