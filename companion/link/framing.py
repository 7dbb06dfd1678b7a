"""MAVLink framing for the live link, with a fast decoder for the few messages read at rate.

pymavlink's parser costs some 13 µs per message in Python (byte-wise framing, then one object
per field); the live loop receives RAW_IMU, SCALED_IMU2/3 and ATTITUDE at up to 400 Hz each.
:class:`Framer` cuts the byte stream into frames itself (``bytes.find`` for the markers, the
length from the header), checks every frame's CRC (CRC-16/MCRF4XX over the bytes after the
marker up to the end of the payload, then the message's CRC_EXTRA: mavlink.io serialization),
and decodes the messages of :data:`FAST` (those the collector reads) with one ``struct.unpack_from`` into a
:class:`FastMessage` — a named tuple with pymavlink's field names and accessors
(``get_type``, ``get_srcSystem``, ...). Every other frame, and every signed frame whose
signature does not check, is handed whole to pymavlink's parser, so what it decodes and how it
rejects (BAD_DATA, ``Invalid signature``) are unchanged — unless :attr:`Framer.decoded` names
the ids worth decoding: a frame of another id is then only CRC-checked and counted. The
framing follows pymavlink's robust parsing: a frame whose CRC fails (counted ``crc_errors``)
or whose flags are unknown (``bad_data``) is skipped one byte at a time, garbage before a
marker is one ``bad_data``, and an incomplete frame waits for the next bytes.

Frame layouts (the 8-byte tlog stamp aside, as :mod:`companion.sources.fasttlog` reads them):
MAVLink 1 ``FE len seq sys comp msgid payload crc[2]``; MAVLink 2 ``FD len incompat compat seq
sys comp msgid[3] payload crc[2] [signature 13]``, its payload cut of trailing zeros on the
wire (zero-padded back to the message's length here).

With :attr:`Framer.blocked` set (the live service's inbox, :meth:`MavlinkLink.deliver_blocks`),
a read of at least ``BLOCK_MIN_BYTES`` hands its RAW_IMU, SCALED_IMUn and ATTITUDE frames over
as :class:`RowBlock` items instead, undecoded: the collector takes a block's rows at once. A
frame only counted (:attr:`Framer.decoded`) comes as a :class:`Skipped` item in its place, so
that the link counts every frame in the order it came.
"""

from __future__ import annotations

import collections
import struct
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from companion.sources.fasttlog import (CRC_EXTRA, DTYPES, HEADER_V1, HEADER_V2, IFLAG_SIGNED,
                                        MARKER_V1, MARKER_V2, SIGNATURE_LEN, mavlink)

try:  # pymavlink's own fast CRC (its dependency); the pure-Python one otherwise
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx

    def crc16(data: bytes) -> int:
        return int(_mcrf4xx(data, 0xFFFF))
except ImportError:  # pragma: no cover - fastcrc comes with pymavlink
    def crc16(data: bytes) -> int:
        return int(mavlink.x25crc(data).crc)

FAST = ("RAW_IMU", "SCALED_IMU2", "SCALED_IMU3", "ATTITUDE", "GPS_RAW_INT", "GLOBAL_POSITION_INT",
        "SYSTEM_TIME")  # what the collector reads; pymavlink decodes any other in ~20 µs
_CRC_EXTRA = [int(x) for x in CRC_EXTRA]  # per msgid, -1: not in the dialect
_MARKERS = (MARKER_V1, MARKER_V2)


class _Fast:
    """pymavlink's accessors for a decoded :class:`FastMessage` (the fields are tuple items)."""

    __slots__ = ()
    _type: str
    _id: int
    _header: tuple[int, int, int]  # seq, system, component (set per instance)
    _msgbuf: bytes

    def get_type(self) -> str:
        return self._type

    def get_msgId(self) -> int:  # noqa: N802 - pymavlink's name
        return self._id

    def get_seq(self) -> int:
        return self._header[0]

    def get_srcSystem(self) -> int:  # noqa: N802
        return self._header[1]

    def get_srcComponent(self) -> int:  # noqa: N802
        return self._header[2]

    def get_msgbuf(self) -> bytes:
        return self._msgbuf

    def to_dict(self) -> dict[str, Any]:
        return {"mavpackettype": self._type, **self._asdict()}  # type: ignore[attr-defined]


def _message_class(name: str) -> tuple[type, struct.Struct]:
    cls = next(c for c in mavlink.mavlink_map.values() if c.msgname == name)
    base = NamedTuple(name, [(f, Any) for f in cls.ordered_fieldnames])  # type: ignore[misc]
    fast = type(f"Fast_{name}", (_Fast, base), {"_type": name, "_id": int(cls.id)})
    return fast, cls.unpacker


FastMessage = _Fast  # the type of what the fast path decodes
_DECODERS: dict[int, tuple[type, struct.Struct]] = {}
for _name in FAST:
    _cls, _unpacker = _message_class(_name)
    _DECODERS[int(_cls._id)] = (_cls, _unpacker)


BLOCKED = ("RAW_IMU", "SCALED_IMU2", "SCALED_IMU3", "ATTITUDE")  # what may come as RowBlocks
BLOCK_MIN_BYTES = 2048  # a shorter read (some 50 frames) is decoded a message each: numpy's
# cost per block (some 100 µs on this machine) outweighs what it saves below that
_BLOCKED_NAMES = {int(_message_class(n)[0]._id): n for n in BLOCKED}  # by message id
_BLOCKED_DTYPES = {mid: DTYPES[n] for mid, n in _BLOCKED_NAMES.items()}
_BLOCKED_SIZES = {mid: dtype.itemsize for mid, dtype in _BLOCKED_DTYPES.items()}
BLOCKED_IDS = frozenset(_BLOCKED_NAMES)


class Skipped(NamedTuple):
    """A frame of a type nobody reads (:attr:`Framer.decoded`): to be counted, not decoded."""

    msgid: int
    seq: int
    system: int
    component: int


def frame_header(frame: bytes) -> tuple[int, int, int]:
    """Sequence number, system and component of a frame."""
    h = 4 if frame[0] == MARKER_V2 else 2
    return frame[h], frame[h + 1], frame[h + 2]


class RowBlock:
    """Frames of :data:`BLOCKED` types that came one after another in a read (no other frame
    decoded between them), kept as their payloads (zero-padded to the message's length) and
    frames, in order, with the headers of all the frames the block stands for (its rows', and
    those of types nobody reads that came between them, to be counted), for a consumer that
    takes the rows with numpy (:attr:`Framer.blocked`): a Python object and a score of calls
    per message were most of the live loop's CPU at 400 Hz. ``arrival_s`` is set by the
    link."""

    __slots__ = ("order", "payloads", "frames", "headers", "source", "arrival_s", "_columns")

    def __init__(self) -> None:
        self.order: list[int] = []  # message id of each row
        self.payloads: dict[int, list[bytes]] = {}  # by message id, in order
        self.frames: list[bytes] = []  # each row's whole frame
        # (msgid, seq, system, component) of every frame the block stands for, in order: its
        # rows and the frames of types nobody reads that came between them (Framer.decoded)
        self.headers: list[tuple[int, int, int, int]] = []
        self.source: tuple[int, int] | None = None  # every such frame's sender, if one
        self.arrival_s = float("nan")
        self._columns: dict[str, tuple[Any, Any]] | None = None

    def __len__(self) -> int:
        return len(self.order)

    def columns(self) -> dict[str, tuple[Any, Any]]:
        """By message name: (the rows' places in the block (k,), their fields as a numpy
        structured array (k,)); made once."""
        if self._columns is None:
            order = np.array(self.order) if len(self.payloads) > 1 else None
            self._columns = {
                _BLOCKED_NAMES[mid]: (np.arange(len(rows)) if order is None else
                                      np.flatnonzero(order == mid),
                                      np.frombuffer(b"".join(rows), _BLOCKED_DTYPES[mid]))
                for mid, rows in self.payloads.items()}
        return self._columns

    def sources(self) -> Any:
        """(n, 2): each row's system and component."""
        return np.array([frame_header(f)[1:] for f in self.frames], np.int64).reshape(-1, 2)

    def messages(self) -> list[Any]:
        """The rows as the messages the framer would have decoded (in order), for a consumer
        that takes them one by one."""
        out, at = [], {mid: 0 for mid in self.payloads}
        for mid, frame in zip(self.order, self.frames):
            cls, unpacker = _DECODERS[mid]
            payload = self.payloads[mid][at[mid]]
            at[mid] += 1
            msg = cls._make(unpacker.unpack(payload))
            msg._header = frame_header(frame)
            msg._msgbuf = frame
            msg._timestamp = self.arrival_s
            out.append(msg)
        return out


class Framer:
    """Bytes in, messages out (see the module doc). ``slow`` parses one whole frame the way
    pymavlink does (the link's parser); ``check_signature(frame, system, component)`` verifies
    a signed frame (None: signing off, signed frames go to ``slow``); ``counts`` receives
    ``crc_errors`` and ``bad_data``."""

    def __init__(self, slow: Callable[[bytes], list[Any] | None],
                 counts: collections.Counter[str],
                 check_signature: Callable[[bytes, int, int], bool] | None = None,
                 signing_required: bool = False,
                 skipped: bool = False) -> None:
        self._slow = slow
        self._counts = counts
        self._check_signature = check_signature
        self._signing_required = signing_required
        self._buf = b""
        # the message ids ``slow`` decodes (None: all); with ``skipped``, a frame of another id
        # that is not in FAST is only CRC-checked and given as a Skipped item in its place (in
        # the RowBlock then open, if one is: a block is not split by it), for the consumer to
        # count in order with the others
        self.decoded: set[int] | None = None
        self._skipped = skipped
        # the ids of BLOCKED cut into RowBlocks, not decoded (None: none), in a read of at
        # least BLOCK_MIN_BYTES: an unsigned frame of one not from ``own`` (system, component:
        # ours, echoed by a router) goes in the RowBlock at the end of what feed returns, or in
        # a new one there; not decoded, and counted by the consumer with the block
        self.blocked: frozenset[int] | None = None
        self.own: tuple[int, int] | None = None

    def feed(self, data: bytes) -> list[Any]:
        buf = self._buf + data if self._buf else bytes(data)
        out: list[Any] = []
        n, i = len(buf), 0
        find, crc_extra, decoders = buf.find, _CRC_EXTRA, _DECODERS
        blocked = self.blocked if len(buf) >= BLOCK_MIN_BYTES else None
        own = self.own
        while i < n:
            b = buf[i]
            if b != MARKER_V2 and b != MARKER_V1:
                j2, j1 = find(b"\xfd", i), find(b"\xfe", i)
                j = min(j for j in (j2, j1, n) if j >= 0)
                self._counts["bad_data"] += 1  # pymavlink: one BAD_DATA for the run
                i = j
                continue
            v2 = b == MARKER_V2
            header = HEADER_V2 if v2 else HEADER_V1
            if i + header > n:
                break
            length = buf[i + 1]
            if v2:
                flags = buf[i + 2]
                if flags & ~IFLAG_SIGNED:
                    self._counts["bad_data"] += 1
                    i += 1
                    continue
                msgid = buf[i + 7] | buf[i + 8] << 8 | buf[i + 9] << 16
                end = i + header + length + 2 + (SIGNATURE_LEN if flags & IFLAG_SIGNED else 0)
            else:
                flags, msgid = 0, buf[i + 5]
                end = i + header + length + 2
            if end > n:
                break
            extra = crc_extra[msgid] if msgid < len(crc_extra) else -1
            decoded = self.decoded
            if extra < 0:  # not in the dialect: pymavlink says what it is (UNKNOWN_...)
                if decoded is None or self._skipped is None:
                    out += self._slow(buf[i:end]) or ()
                i = end
                continue
            body_end = i + header + length
            crc = buf[body_end] | buf[body_end + 1] << 8
            if crc16(buf[i + 1:body_end] + bytes((extra,))) != crc:
                self._counts["crc_errors"] += 1
                i += 1  # resynchronise on the next marker, as pymavlink does
                continue
            if blocked is not None and msgid in blocked and not flags & IFLAG_SIGNED:
                h = i + 4 if v2 else i + 2
                src = (buf[h + 1], buf[h + 2])
                if src != own:  # (our own, echoed by a router: dropped, as the link does)
                    block = out[-1] if out and type(out[-1]) is RowBlock else None
                    if block is None:
                        block = RowBlock()
                        block.source = src
                        out.append(block)
                    elif block.source != src:
                        block.source = None
                    block.headers.append((msgid, buf[h], *src))
                    block.order.append(msgid)
                    payloads = block.payloads.get(msgid)
                    if payloads is None:
                        payloads = block.payloads[msgid] = []
                    size = _BLOCKED_SIZES[msgid]
                    payloads.append(buf[i + header:body_end].ljust(size, b"\0") if length <= size
                                    else buf[i + header:i + header + size])
                    block.frames.append(buf[i:end])
                i = end
                continue
            decoder = decoders.get(msgid)
            if decoder is None and decoded is not None and msgid not in decoded \
                    and self._skipped:
                h = i + 4 if v2 else i + 2
                skipped = Skipped(msgid, buf[h], buf[h + 1], buf[h + 2])
                block = out[-1] if out and type(out[-1]) is RowBlock else None
                if block is None:
                    out.append(skipped)
                else:  # counted with the block, in its place
                    block.headers.append(skipped)
                    if block.source != (skipped.system, skipped.component):
                        block.source = None
                i = end
                continue
            frame = buf[i:end]
            fast = decoder is not None
            if flags & IFLAG_SIGNED:
                fast = fast and self._check_signature is not None and self._check_signature(
                    frame, buf[i + 5], buf[i + 6])
            elif self._signing_required:
                fast = False  # pymavlink refuses it (Invalid signature), counted there
            if not fast:
                out += self._slow(frame) or ()
                i = end
                continue
            cls, unpacker = decoder
            payload = buf[i + header:body_end]
            if length < unpacker.size:
                payload += bytes(unpacker.size - length)
            elif length > unpacker.size:
                payload = payload[:unpacker.size]
            msg = cls._make(unpacker.unpack(payload))
            if v2:
                msg._header = (buf[i + 4], buf[i + 5], buf[i + 6])
            else:
                msg._header = (buf[i + 2], buf[i + 3], buf[i + 4])
            msg._msgbuf = frame
            out.append(msg)
            i = end
        self._buf = buf[i:]
        return out


def frame_v2(msgid: int, payload: bytes, seq: int, system: int, component: int) -> bytes:
    """One unsigned MAVLink 2 frame, byte for byte as pymavlink packs it (the payload's
    trailing zeros cut; the CRC over the bytes after the marker, then CRC_EXTRA), for what is
    sent at rate: pymavlink's encode and pack cost some 15 µs a message."""
    n = len(payload)
    while n > 1 and payload[n - 1] == 0:
        n -= 1
    body = _HEADER_V2.pack(n, 0, 0, seq, system, component, msgid & 0xFFFF, msgid >> 16) \
        + payload[:n]
    return b"\xfd" + body + crc16(body + bytes((_CRC_EXTRA[msgid],))).to_bytes(2, "little")


_HEADER_V2 = struct.Struct("<BBBBBBHB")  # len, incompat, compat, seq, sys, comp, msgid 24 bit
NAMED_VALUE_FLOAT = mavlink.MAVLink_named_value_float_message

