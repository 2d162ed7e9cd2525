"""Streaming record walkers for MCAP and ROS 1 bag files that need no index or summary.

rosbags' readers start from the index at the end of a file; a recording cut short (SIGKILL, full
disk, a partial copy) has none. These walkers read the records from the start of the file and
yield every complete message in file order, then stop at the end of the data or raise
:class:`StreamDamage` at the first record that is cut or does not parse (with its byte offset).
Chunks are checked against their CRC-32 when they carry one; a cut *uncompressed* chunk still
yields its complete message records (their content cannot be checked, since the CRC covers the
whole chunk).
"""

from __future__ import annotations

import bz2
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

MCAP_MAGIC = b"\x89MCAP0\r\n"
ROS1_MAGIC = b"#ROSBAG V2.0\n"


@dataclass(frozen=True, slots=True)
class RawMessage:
    """One serialized message: ``ros1`` True for ROS 1 serialization, else CDR."""

    topic: str
    msgtype: str  # ROS 2 style: pkg/msg/Name
    log_time_ns: int
    data: bytes | memoryview
    ros1: bool


class StreamDamage(Exception):
    """The file is cut or corrupt at byte ``offset``; ``reason`` says what was found."""

    def __init__(self, reason: str, offset: int) -> None:
        super().__init__(f"{reason} (at byte {offset})")
        self.reason, self.offset = reason, offset


class StreamEnd(Exception):
    """The data ended cleanly at a record boundary but without the closing index/footer."""


def _decompressor(name: str) -> Callable[[bytes, int], bytes]:
    if name in ("", "none"):
        return lambda data, size: data
    if name == "zstd":
        try:
            from compression import zstd  # type: ignore[import-not-found]  # Python >= 3.14
        except ImportError:
            from backports import zstd  # type: ignore[no-redef]  # installed with rosbags
        return lambda data, size: zstd.decompress(data)
    if name == "lz4":
        import lz4.frame

        return lambda data, size: lz4.frame.decompress(data)
    if name == "bz2":
        return lambda data, size: bz2.decompress(data)
    raise ValueError(f"unsupported chunk compression '{name}'")


# --- MCAP ------------------------------------------------------------------------------------

class _Buf:
    """Little-endian field reader over a bytes-like view; raises StreamDamage past its end."""

    def __init__(self, data: memoryview, base: int) -> None:
        self.data, self.pos, self.base = data, 0, base

    def take(self, n: int) -> memoryview:
        if n < 0 or self.pos + n > len(self.data):
            raise StreamDamage(f"field of {n} bytes runs past its record", self.base + self.pos)
        out = self.data[self.pos: self.pos + n]
        self.pos += n
        return out

    def u16(self) -> int:
        return int.from_bytes(self.take(2), "little")

    def u32(self) -> int:
        return int.from_bytes(self.take(4), "little")

    def u64(self) -> int:
        return int.from_bytes(self.take(8), "little")

    def string(self) -> str:
        try:
            return bytes(self.take(self.u32())).decode()
        except UnicodeDecodeError:
            raise StreamDamage("string field is not UTF-8", self.base + self.pos) from None


def stream_mcap(path: str | Path) -> Iterator[RawMessage]:
    """Yield the messages of an MCAP file (ROS 2 profile) in file order; see the module doc. The
    file is read record by record (memory: one chunk at a time)."""
    with Path(path).open("rb") as fh:
        if fh.read(8) != MCAP_MAGIC:
            raise ValueError("not an MCAP file (bad magic)")
        schemas: dict[int, str] = {}
        channels: dict[int, tuple[str, str]] = {}  # id -> (topic, msgtype)
        pos = 8
        while True:
            head = fh.read(9)
            if not head:
                raise StreamEnd("file ends without an MCAP footer (recording was not closed)")
            if len(head) < 9:
                raise StreamDamage("file cut inside a record header", pos)
            op, length = head[0], int.from_bytes(head[1:9], "little")
            body_start = pos + 9
            if op == 0 or 0x11 <= op < 0x80:
                raise StreamDamage(f"invalid MCAP record opcode 0x{op:02x}", pos)
            if op == 0x0F or op == 0x02:  # DataEnd or Footer: every message has been read
                return
            body = memoryview(fh.read(length))
            if len(body) < length:
                if op == 0x06:  # a cut chunk: recover its complete records when uncompressed
                    yield from _mcap_chunk(body, body_start, schemas, channels, cut=True)
                raise StreamDamage(f"file cut inside a record (opcode 0x{op:02x}, {length} bytes)", pos)
            if op == 0x06:
                yield from _mcap_chunk(body, body_start, schemas, channels, cut=False)
            else:
                msg = _mcap_record(op, body, body_start, schemas, channels)
                if msg is not None:
                    yield msg
            pos = body_start + length


def _mcap_record(op: int, body: memoryview, base: int, schemas: dict[int, str],
                 channels: dict[int, tuple[str, str]]) -> RawMessage | None:
    buf = _Buf(body, base)
    if op == 0x03:  # Schema
        sid = buf.u16()
        schemas[sid] = buf.string()
    elif op == 0x04:  # Channel
        cid, sid = buf.u16(), buf.u16()
        topic = buf.string()
        encoding = buf.string()
        if sid not in schemas and sid != 0:
            raise StreamDamage(f"channel {cid} refers to unknown schema {sid}", base)
        channels[cid] = (topic, schemas.get(sid, "") if encoding == "cdr" else "")
    elif op == 0x05:  # Message
        cid = buf.u16()
        buf.u32()  # sequence
        log_time = buf.u64()
        buf.u64()  # publish time
        if cid not in channels:
            raise StreamDamage(f"message on unknown channel {cid}", base)
        topic, msgtype = channels[cid]
        return RawMessage(topic, msgtype, log_time, buf.data[buf.pos:], ros1=False)
    return None


def _mcap_chunk(body: memoryview, base: int, schemas: dict[int, str],
                channels: dict[int, tuple[str, str]], cut: bool) -> Iterator[RawMessage]:
    buf = _Buf(body, base)
    try:
        buf.u64(), buf.u64()  # message start / end time
        size, crc = buf.u64(), buf.u32()
        compression = buf.string()
        records_len = buf.u64()
        if cut and compression:
            return  # a cut compressed chunk cannot be decoded; the caller reports the cut
        records = buf.data[buf.pos: buf.pos + records_len] if cut else buf.take(records_len)
        raw = memoryview(_decompressor(compression)(bytes(records), size)) if compression else records
    except StreamDamage:
        if cut:
            return
        raise
    except Exception as exc:  # noqa: BLE001 - any decompressor failure is damage here
        raise StreamDamage(f"chunk does not decompress: {exc}", base) from None
    if not cut and (len(raw) != size or (crc and zlib.crc32(raw) != crc)):
        raise StreamDamage("chunk CRC-32 or size mismatch (corrupt data)", base)
    pos, rec_base = 0, base + buf.pos
    while pos + 9 <= len(raw):
        op, length = raw[pos], int.from_bytes(raw[pos + 1: pos + 9], "little")
        if pos + 9 + length > len(raw):
            if cut:
                return
            raise StreamDamage(f"record inside chunk overruns it (opcode 0x{op:02x})", rec_base + pos)
        msg = _mcap_record(op, raw[pos + 9: pos + 9 + length], rec_base + pos + 9, schemas, channels)
        if msg is not None:
            yield msg
        pos += 9 + length
    if pos != len(raw) and not cut:
        raise StreamDamage("trailing bytes inside chunk", rec_base + pos)


# --- ROS 1 bag v2.0 --------------------------------------------------------------------------

def _ros1_header(raw: memoryview, base: int) -> dict[str, bytes]:
    fields, pos = {}, 0
    while pos < len(raw):
        if pos + 4 > len(raw):
            raise StreamDamage("ROS 1 record header field cut", base + pos)
        n = int.from_bytes(raw[pos: pos + 4], "little")
        item = bytes(raw[pos + 4: pos + 4 + n])
        if n == 0 or len(item) != n or b"=" not in item:
            raise StreamDamage("malformed ROS 1 record header field", base + pos)
        key, _, value = item.partition(b"=")
        fields[key.decode(errors="replace")] = value
        pos += 4 + n
    return fields


def _ros1_records(data: memoryview, base: int) -> Iterator[tuple[dict[str, bytes], memoryview, int, bool]]:
    """Yield (header fields, data, offset, complete) per record. A record cut by the end of
    ``data`` is yielded once with ``complete`` False and the bytes that exist, then the walk stops."""
    pos = 0
    while pos < len(data):
        if pos + 4 > len(data):
            raise StreamDamage("file cut inside a record header", base + pos)
        hlen = int.from_bytes(data[pos: pos + 4], "little")
        if pos + 4 + hlen + 4 > len(data):
            raise StreamDamage(f"file cut inside a record ({hlen}-byte header)", base + pos)
        header = _ros1_header(data[pos + 4: pos + 4 + hlen], base + pos + 4)
        dpos = pos + 4 + hlen
        dlen = int.from_bytes(data[dpos: dpos + 4], "little")
        if dpos + 4 + dlen > len(data):
            yield header, data[dpos + 4:], base + pos, False
            raise StreamDamage(f"file cut inside a record ({dlen} data bytes)", base + pos)
        yield header, data[dpos + 4: dpos + 4 + dlen], base + pos, True
        pos = dpos + 4 + dlen


def _ros1_type(name: str) -> str:
    pkg, _, typ = name.partition("/")
    return f"{pkg}/msg/{typ}" if "/msg/" not in name else name


def stream_rosbag1(path: str | Path) -> Iterator[RawMessage]:
    """Yield the messages of a ROS 1 bag (v2.0) in file order; see the module doc."""
    data = memoryview(Path(path).read_bytes())
    if bytes(data[: len(ROS1_MAGIC)]) != ROS1_MAGIC:
        raise ValueError("not a ROS 1 bag v2.0 (bad magic)")
    conns: dict[int, tuple[str, str]] = {}

    def handle(header: dict[str, bytes], body: memoryview, offset: int, inside: bool) -> Iterator[RawMessage]:
        op = header.get("op", b"")
        if len(op) != 1:
            raise StreamDamage("ROS 1 record without a valid op field", offset)
        if op == b"\x07":  # connection: data is the connection header (type, md5sum, definition)
            conn = struct.unpack("<I", header["conn"])[0] if len(header.get("conn", b"")) == 4 else None
            info = _ros1_header(body, offset)
            if conn is None or "type" not in info:
                raise StreamDamage("malformed ROS 1 connection record", offset)
            conns[conn] = (header.get("topic", b"").decode(errors="replace"), _ros1_type(info["type"].decode()))
        elif op == b"\x02":  # message data
            if len(header.get("conn", b"")) != 4 or len(header.get("time", b"")) != 8:
                raise StreamDamage("malformed ROS 1 message record", offset)
            conn = struct.unpack("<I", header["conn"])[0]
            sec, nsec = struct.unpack("<II", header["time"])
            if conn not in conns:
                raise StreamDamage(f"message on unknown connection {conn}", offset)
            topic, msgtype = conns[conn]
            yield RawMessage(topic, msgtype, sec * 1_000_000_000 + nsec, body, ros1=True)
        elif op == b"\x05" and not inside:  # chunk
            yield from chunk(header, body, offset, cut=False)
        elif op == b"\x06" and not inside:  # chunk info: the index section has begun
            seen_index[0] = True
        elif op not in (b"\x03", b"\x04") or inside and op != b"\x04":
            raise StreamDamage(f"unexpected ROS 1 record op 0x{op[0]:02x}", offset)

    def chunk(header: dict[str, bytes], body: memoryview, offset: int, cut: bool) -> Iterator[RawMessage]:
        compression = header.get("compression", b"none").decode(errors="replace")
        if cut and compression != "none":
            return
        try:
            raw = memoryview(_decompressor(compression)(bytes(body), 0)) if compression != "none" else body
        except Exception as exc:  # noqa: BLE001 - any decompressor failure is damage here
            raise StreamDamage(f"chunk does not decompress: {exc}", offset) from None
        try:
            for h, b, off, complete in _ros1_records(raw, offset):
                if not complete:
                    break
                yield from handle(h, b, off, inside=True)
        except StreamDamage:
            if not cut:
                raise

    seen_index = [False]
    pos = len(ROS1_MAGIC)
    for header, body, offset, complete in _ros1_records(data[pos:], pos):
        if complete:
            yield from handle(header, body, offset, inside=False)
        elif header.get("op") == b"\x05":  # cut chunk: recover its complete records
            yield from chunk(header, body, offset, cut=True)
    if not seen_index[0]:
        raise StreamEnd("bag ends without its index (recording was not closed)")


# --- MCAP summary (index facts without reading the data) --------------------------------------

@dataclass(frozen=True)
class McapSummary:
    """The Statistics of an MCAP file's summary section: message count, log time span (ns),
    messages and message type per topic."""

    total: int
    start_ns: int
    end_ns: int
    counts: dict[str, int]
    types: dict[str, str]


def mcap_summary(path: str | Path) -> McapSummary | None:
    """The summary of a closed MCAP file (footer -> summary section -> Statistics record), or None
    when the file has no intact footer, summary or Statistics (cut, still open, corrupt)."""
    with Path(path).open("rb") as fh:
        size = fh.seek(0, 2)
        if size < 8 + 37:
            return None
        fh.seek(size - 37)
        tail = fh.read(37)
        if tail[29:] != MCAP_MAGIC or tail[0] != 0x02 or int.from_bytes(tail[1:9], "little") != 20:
            return None
        start = int.from_bytes(tail[9:17], "little")
        if not 8 <= start < size - 37:
            return None
        fh.seek(start)
        data = memoryview(fh.read(size - 37 - start))
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}
    stats, pos = None, 0
    try:
        while pos + 9 <= len(data):
            op, length = data[pos], int.from_bytes(data[pos + 1: pos + 9], "little")
            body = data[pos + 9: pos + 9 + length]
            if len(body) != length:
                return None
            if op in (0x03, 0x04):
                _mcap_record(op, body, start + pos + 9, schemas, channels)
            elif op == 0x0B:
                stats = _Buf(body, start + pos + 9)
            pos += 9 + length
        if stats is None:
            return None
        total = stats.u64()
        stats.u16(), stats.u32(), stats.u32(), stats.u32(), stats.u32()  # schema .. chunk counts
        t0, t1 = stats.u64(), stats.u64()
        per = _Buf(stats.take(stats.u32()), 0)
        counts: dict[str, int] = {}
        while per.pos < len(per.data):
            cid, n = per.u16(), per.u64()
            if cid in channels:
                counts[channels[cid][0]] = counts.get(channels[cid][0], 0) + n
    except StreamDamage:
        return None
    return McapSummary(total, t0, t1, counts, {topic: typ for topic, typ in channels.values()})
