"""Training logs: a CSV file and TensorBoard event files, written without TensorBoard.

An event file is a TFRecord stream of ``Event`` protocol buffers. A record is
``uint64 length | uint32 masked_crc32c(length) | data | uint32 masked_crc32c(data)`` (little
endian); the first event carries ``file_version = "brain.Event:2"``, then a ``SessionLog``
START at the step the run (re)starts from, which makes TensorBoard hide what earlier files of
the folder logged from that step on (a resumed run's stale steps), then ``Summary`` events of
``simple_value`` scalars. The few protobuf fields needed are encoded by hand below, so
``tensorboard --logdir RUN`` reads them and no dependency is added.
"""
from __future__ import annotations

import csv
import os
import socket
import struct
import time
from pathlib import Path
from typing import Iterator, Sequence

FILE_VERSION = "brain.Event:2"


def _crc32c_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0x82F63B78 if crc & 1 else crc >> 1  # Castagnoli polynomial, reflected
        table.append(crc)
    return table


_CRC_TABLE = _crc32c_table()


def crc32c(data: bytes) -> int:
    crc = 0xFFFFFFFF
    for byte in data:
        crc = _CRC_TABLE[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def masked_crc32c(data: bytes) -> int:
    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte, value = value & 0x7F, value >> 7
        out.append(byte | (0x80 if value else 0))
        if not value:
            return bytes(out)


def _length_delimited(field: int, payload: bytes) -> bytes:
    return _varint(field << 3 | 2) + _varint(len(payload)) + payload


SESSION_START = 1  # SessionLog.SessionStatus.START


def _event(wall_time: float, step: int, file_version: str | None = None, scalars: dict | None = None,
           session_start: bool = False) -> bytes:
    """Event{1: double wall_time, 2: int64 step, 3: string file_version | 5: Summary |
    7: SessionLog}, with Summary{1: repeated Value}, Value{1: string tag, 2: float simple_value}
    and SessionLog{1: enum status}."""
    out = _varint(1 << 3 | 1) + struct.pack("<d", wall_time) + _varint(2 << 3 | 0) + _varint(step)
    if file_version is not None:
        out += _length_delimited(3, file_version.encode())
    if session_start:
        out += _length_delimited(7, _varint(1 << 3 | 0) + _varint(SESSION_START))
    if scalars:
        values = b"".join(
            _length_delimited(1, _length_delimited(1, tag.encode()) + _varint(2 << 3 | 5) + struct.pack("<f", value))
            for tag, value in scalars.items())
        out += _length_delimited(5, values)
    return out


class EventWriter:
    """Appends scalar summaries to ``events.out.tfevents.<time>.<host>.<pid>`` in ``log_dir``.
    Scalars that earlier event files of ``log_dir`` hold at ``start_step`` or later are hidden
    from TensorBoard (the run restarts there)."""

    def __init__(self, log_dir, start_step: int = 1):
        log_dir = Path(log_dir)
        log_dir.mkdir(parents=True, exist_ok=True)
        self.path = log_dir / f"events.out.tfevents.{int(time.time())}.{socket.gethostname()}.{os.getpid()}"
        self._file = open(self.path, "ab")
        self._write(_event(time.time(), 0, file_version=FILE_VERSION))
        self._write(_event(time.time(), start_step, session_start=True))

    def _write(self, data: bytes) -> None:
        length = struct.pack("<Q", len(data))
        self._file.write(length + struct.pack("<I", masked_crc32c(length)) + data
                         + struct.pack("<I", masked_crc32c(data)))

    def scalars(self, step: int, values: dict) -> None:
        self._write(_event(time.time(), step, scalars={k: float(v) for k, v in values.items()}))
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def _fields(data: bytes) -> Iterator[tuple[int, int, object]]:
    """(field number, wire type, value) of one protobuf message (varint, 64-bit, bytes, 32-bit)."""
    pos = 0
    while pos < len(data):
        key, pos = _read_varint(data, pos)
        field, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _read_varint(data, pos)
        elif wire == 1:
            value, pos = data[pos:pos + 8], pos + 8
        elif wire == 2:
            size, pos = _read_varint(data, pos)
            value, pos = data[pos:pos + size], pos + size
        elif wire == 5:
            value, pos = data[pos:pos + 4], pos + 4
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        yield field, wire, value


def _read_varint(data: bytes, pos: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        byte = data[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if not byte & 0x80:
            return value, pos


def read_events(path) -> list[tuple[int, dict]]:
    """(step, {tag: value}) of the scalar summaries that TensorBoard shows for an event file, or
    for a folder's event files read in name order: a SessionLog START at step s drops the
    summaries read before it at steps >= s. Checks both CRCs."""
    path = Path(path)
    if path.is_dir():
        events = []
        for file in sorted(path.glob("events.out.tfevents.*")):
            events = _read_event_file(file, events)
        return events
    return _read_event_file(path, [])


def _read_event_file(path: Path, events: list) -> list[tuple[int, dict]]:
    data = path.read_bytes()
    pos = 0
    while pos < len(data):
        header = data[pos:pos + 8]
        (length,) = struct.unpack("<Q", header)
        (length_crc,) = struct.unpack("<I", data[pos + 8:pos + 12])
        record = data[pos + 12:pos + 12 + length]
        (data_crc,) = struct.unpack("<I", data[pos + 12 + length:pos + 16 + length])
        if length_crc != masked_crc32c(header) or data_crc != masked_crc32c(record):
            raise ValueError(f"{path}: corrupt record at byte {pos}")
        pos += 16 + length
        step, scalars, session_start = 0, {}, False
        for field, _, value in _fields(record):
            if field == 2:
                step = value
            elif field == 5:
                for _, _, item in _fields(value):
                    parts = {f: v for f, _, v in _fields(item)}
                    scalars[parts[1].decode()] = struct.unpack("<f", parts[2])[0]
            elif field == 7:
                session_start = {f: v for f, _, v in _fields(value)}.get(1) == SESSION_START
        if session_start:
            events = [(s, v) for s, v in events if s < step]
        if scalars:
            events.append((step, scalars))
    return events


class CSVLog:
    """One row per logged step. Reopening a log keeps the rows up to ``keep_until`` (the
    step a resumed run restarts from) and drops later ones, so a resumed log has no repeats."""

    def __init__(self, path, columns: Sequence[str], keep_until: int | None = None):
        self.path, self.columns = Path(path), list(columns)
        kept = []
        if keep_until is not None and self.path.is_file():
            with open(self.path, newline="") as f:
                kept = [row for row in csv.DictReader(f) if int(row["step"]) <= keep_until]
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "w", newline="")
        self._writer = csv.DictWriter(self._file, fieldnames=self.columns, extrasaction="ignore")
        self._writer.writeheader()
        self._writer.writerows(kept)
        self._file.flush()

    def write(self, row: dict) -> None:
        self._writer.writerow(row)
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def read_csv_log(path) -> list[dict]:
    with open(path, newline="") as f:
        return [{k: float(v) if k != "step" else int(v) for k, v in row.items()} for row in csv.DictReader(f)]
