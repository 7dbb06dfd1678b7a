"""One asyncio MAVLink 2 link to an ArduPilot vehicle, in aiomqtt's shape.

::

    async with MavlinkLink(parse_endpoint("tcp:127.0.0.1:5760")) as link:
        sysid, compid = await link.wait_vehicle(timeout_s=10)
        await link.request_streams({mavlink.MAVLINK_MSG_ID_RAW_IMU: 10.0})
        async for msg in link.messages:
            ...

What the link does in the background (one ``asyncio.TaskGroup``, cancelled on exit):

- sends our HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID) every
  ``heartbeat_period_s`` — ArduPilot only routes to and streams for peers it has heard;
- cuts received bytes into frames (:mod:`companion.link.framing`: RAW_IMU, SCALED_IMU2/3 and
  ATTITUDE decoded by a fast path, every other frame by pymavlink's parser, ``robust_parsing``);
  CRC errors and garbage are counted in :attr:`MavlinkLink.stats`, never raised; with
  :meth:`MavlinkLink.decode_only` the frames of types nobody reads are counted, not decoded;
- with ``signing_key`` (MAVLink 2 signing, :mod:`companion.link.signing`): signs everything it
  sends and drops every frame that is unsigned, wrongly signed or replayed — counted
  (``unsigned_rejected``, ``bad_signature``), never delivered; parsing goes on after them;
- tracks the vehicle: the first HEARTBEAT whose autopilot is not MAV_AUTOPILOT_INVALID (a
  component 1 of the same system wins over another component), and its armed state from
  ``base_mode & MAV_MODE_FLAG_SAFETY_ARMED``;
- declares the connection lost on TCP EOF / reset, or when the vehicle has been silent for
  ``vehicle_timeout_s`` on UDP and serial (they have no end of their own) — on TCP for
  ``max(vehicle_timeout_s, TCP_SILENCE_S)`` (a half-open connection) — and reconnects with
  exponential back-off. The link object, its subscriptions and the vehicle identity survive;
- after a reconnect, or a vehicle reboot seen on a link that stayed up (its boot clock went
  back), asks again for every stream :meth:`MavlinkLink.request_streams` was given — ArduPilot
  starts every stream at its default rate after a restart — measures the rates it answers with
  and puts a :class:`LinkEvent` ("reconnected", what was re-requested, the rates measured) on
  :attr:`MavlinkLink.events`.

Paced (:meth:`MavlinkLink.pace`, what the live service asks for: its output period), the
connection is read at most once a period while no reply is awaited, and the link's own timers
(:meth:`MavlinkLink.sleep`) wake with those reads: the process is woken once a period, not
once a chunk.

Every decoded message goes to :attr:`MavlinkLink.messages` (bounded; when the consumer falls
behind, the oldest are dropped and counted) and to any :meth:`MavlinkLink.subscribe` inbox whose
types match — the parameter client and :meth:`MavlinkLink.command_long` listen that way without
taking messages from the application. A consumer that takes rows at once asks for
:meth:`MavlinkLink.deliver_blocks`: the magnetometer and attitude frames of a big read then
come to :attr:`MavlinkLink.messages` as one :class:`~companion.link.framing.RowBlock`.
"""

from __future__ import annotations

import asyncio
import collections
import heapq
import logging
import math
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Self, TypeAlias

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # MAVLink 2 whatever MAVLINK20 says

from companion.link.endpoint import (
    Endpoint,
    Transport,
    TransportClosed,
    UdpTransport,
    open_transport,
    parse_endpoint,
)
from companion.link.errors import LinkError, LinkTimeout
from companion.link.framing import (BLOCKED, BLOCKED_IDS, NAMED_VALUE_FLOAT, Framer, RowBlock,
                                    Skipped, frame_v2)
from companion.link.signing import SigningParser, frame_is_signed, new_signing, raise_timestamp

__all__ = ["AUTOPILOT_COMPONENT", "STREAM_OF_MESSAGE", "LinkEvent", "LinkStats", "MavlinkLink",
           "Message", "StreamRates", "Subscription", "enum_name", "mavlink", "message_id",
           "message_name"]
log = logging.getLogger(__name__)

# A decoded pymavlink message (MAVLink_<name>_message): its fields are attributes by type.
Message: TypeAlias = Any
AUTOPILOT_COMPONENT = mavlink.MAV_COMP_ID_AUTOPILOT1  # 1

# REQUEST_DATA_STREAM fallback: which ArduPilot stream carries a message
# (GCS_MAVLINK::all_stream_entries, ArduPilot/ardupilot Rover/GCS_Mavlink.cpp).
STREAM_OF_MESSAGE: dict[int, int] = {
    **dict.fromkeys((mavlink.MAVLINK_MSG_ID_RAW_IMU, mavlink.MAVLINK_MSG_ID_SCALED_IMU2,
                     mavlink.MAVLINK_MSG_ID_SCALED_IMU3, mavlink.MAVLINK_MSG_ID_SCALED_PRESSURE,
                     mavlink.MAVLINK_MSG_ID_SCALED_PRESSURE2,
                     mavlink.MAVLINK_MSG_ID_SCALED_PRESSURE3,
                     mavlink.MAVLINK_MSG_ID_SENSOR_OFFSETS),
                    mavlink.MAV_DATA_STREAM_RAW_SENSORS),
    **dict.fromkeys((mavlink.MAVLINK_MSG_ID_SYS_STATUS, mavlink.MAVLINK_MSG_ID_POWER_STATUS,
                     mavlink.MAVLINK_MSG_ID_MEMINFO, mavlink.MAVLINK_MSG_ID_MISSION_CURRENT,
                     mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, mavlink.MAVLINK_MSG_ID_GPS_RTK,
                     mavlink.MAVLINK_MSG_ID_GPS2_RAW, mavlink.MAVLINK_MSG_ID_GPS2_RTK,
                     mavlink.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT,
                     mavlink.MAVLINK_MSG_ID_FENCE_STATUS),
                    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS),
    **dict.fromkeys((mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                     mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
                    mavlink.MAV_DATA_STREAM_POSITION),
    **dict.fromkeys((mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, mavlink.MAVLINK_MSG_ID_RC_CHANNELS,
                     mavlink.MAVLINK_MSG_ID_RC_CHANNELS_RAW),
                    mavlink.MAV_DATA_STREAM_RC_CHANNELS),
    **dict.fromkeys((mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_SIMSTATE,
                     mavlink.MAVLINK_MSG_ID_AHRS2, mavlink.MAVLINK_MSG_ID_PID_TUNING),
                    mavlink.MAV_DATA_STREAM_EXTRA1),
    mavlink.MAVLINK_MSG_ID_VFR_HUD: mavlink.MAV_DATA_STREAM_EXTRA2,
    # SYSTEM_TIME is in STREAM_EXTRA3 in ArduPilot (not EXTENDED_STATUS), with AHRS, WIND, ...
    **dict.fromkeys((mavlink.MAVLINK_MSG_ID_AHRS, mavlink.MAVLINK_MSG_ID_WIND,
                     mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR,
                     mavlink.MAVLINK_MSG_ID_BATTERY_STATUS,
                     mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT, mavlink.MAVLINK_MSG_ID_VIBRATION,
                     mavlink.MAVLINK_MSG_ID_MAG_CAL_PROGRESS,
                     mavlink.MAVLINK_MSG_ID_MAG_CAL_REPORT),
                    mavlink.MAV_DATA_STREAM_EXTRA3),
}


# the vehicle's boot clock going back by more than this on a link that stayed up: a reboot
REBOOT_STEP_S = 2.0
TCP_SILENCE_S = 10.0  # at least: a TCP connection with no heartbeat for this long is lost
ABSENT_S = 3.0  # how long a stream never heard is waited for once the others are measured
# the longest paced read (MavlinkLink.pace). Whatever waits, one read takes 64 KiB at most
# (endpoint._RECV_BYTES): some 1,600 of the 40-byte messages read at rate, within the
# messages' queue (queue_size, 4096) whatever the vehicle's rate (a replay at 100x too); the
# consumer runs between two reads
MAX_PACE_S = 0.2
YIELD_EVERY = 32  # ``async for`` over a Subscription gives the loop back this often
_CLOCK_MESSAGES = frozenset(("SYSTEM_TIME", "ATTITUDE"))
BLOCKED_SET = frozenset(BLOCKED)


def message_id(message: int | str) -> int:
    """A message id from an id or a name (``"RAW_IMU"`` -> 27)."""
    if isinstance(message, int):
        return message
    mid: int | None = getattr(mavlink, f"MAVLINK_MSG_ID_{message.upper()}", None)
    if mid is None:
        raise ValueError(f"no MAVLink message named {message!r}")
    return int(mid)


def _message_id_or_none(name: str) -> int | None:
    mid = getattr(mavlink, f"MAVLINK_MSG_ID_{name.upper()}", None)
    return None if mid is None else int(mid)


def message_name(mid: int) -> str:
    """``27`` -> ``"RAW_IMU"`` (or the number)."""
    cls = mavlink.mavlink_map.get(mid)
    return str(cls.msgname) if cls is not None else str(mid)


def _boot_time_s(msg: Message) -> float | None:
    """The vehicle's clock in a message that carries it (ms or µs since boot)."""
    t = getattr(msg, "time_boot_ms", None)
    if t is not None:
        return float(t) * 1e-3
    if msg.get_type() in ("RAW_IMU", "SCALED_IMU"):
        return float(msg.time_usec) * 1e-6
    t = getattr(msg, "time_usec", None)
    return float(t) * 1e-6 if t is not None else None


def enum_name(enum: str, value: int) -> str:
    """``enum_name("MAV_RESULT", 0)`` -> ``"MAV_RESULT_ACCEPTED"`` (or the number)."""
    entry = mavlink.enums.get(enum, {}).get(value)
    return entry.name if entry is not None else str(value)


@dataclass(frozen=True)
class StreamRates:
    """Streams asked for and the rates the vehicle answered with (Hz of the vehicle's clock:
    under SITL's --speedup the same as on a real vehicle)."""

    wanted_hz: dict[int, float]
    how: dict[int, str]  # message id -> "interval" | "stream" | "failed"
    measured_hz: dict[int, float]  # 0.0: none seen within the window

    def short(self) -> list[int]:
        """Messages that come at less than half the rate asked for."""
        return [m for m, hz in self.wanted_hz.items()
                if hz > 0 and self.measured_hz.get(m, 0.0) < 0.5 * hz]

    def summary(self) -> str:
        """``RAW_IMU 20.0 Hz (asked 20), ...``."""
        return ", ".join(f"{message_name(m)} {self.measured_hz.get(m, 0.0):.1f} Hz"
                         + (f" (asked {hz:g})" if abs(self.measured_hz.get(m, 0.0) - hz) > 0.2 * hz
                            else "") for m, hz in self.wanted_hz.items() if hz > 0)

    def requested(self) -> str:
        """``RAW_IMU, ATTITUDE at 20 Hz, GPS_RAW_INT at 5 Hz``."""
        by_rate: dict[float, list[str]] = {}
        for m, hz in self.wanted_hz.items():
            by_rate.setdefault(hz, []).append(message_name(m))
        return ", ".join(f"{', '.join(names)} at {hz:g} Hz" for hz, names in by_rate.items())


@dataclass(frozen=True)
class LinkEvent:
    """Something the application should say: ``kind`` "reconnected" (the transport came back)
    or "rebooted" (the vehicle restarted on a link that stayed up), with the streams asked for
    again and their measured rates (None when the vehicle was not heard in time)."""

    kind: str
    text: str
    streams: StreamRates | None


@dataclass(frozen=True)
class LinkStats:
    """Counters since the link was entered (they survive reconnects)."""

    bytes_received: int
    bytes_sent: int
    messages_received: int
    messages_sent: int
    crc_errors: int  # frames that failed the CRC (or whose CRC_EXTRA we do not know)
    bad_data: int  # other bytes that are not MAVLink (bad prefix, bad flags)
    packets_lost: int  # gaps in the sequence numbers of the senders we hear
    reconnects: int
    dropped: int  # messages dropped because a consumer (messages or a subscription) was behind
    unsigned_rejected: int = 0  # signing required: frames without a signature, dropped
    bad_signature: int = 0  # signing required: wrong key, replayed or stale timestamp, dropped


class Subscription:
    """Messages of some types, as they arrive, for one consumer; bounded (oldest dropped).

    ``async for msg in sub`` or ``await sub.get()``; ends (raises :class:`LinkError`) when the
    link is closed.
    """

    def __init__(self, types: frozenset[str] | None, maxsize: int) -> None:
        self.types = types
        self.dropped = 0
        self._items: collections.deque[Message] = collections.deque(maxlen=maxsize)
        self._ready = asyncio.Event()
        self._closed = False
        self._served = 0

    def offer(self, msg: Message) -> None:
        if self.types is not None and msg.get_type() not in self.types:
            return
        if len(self._items) == self._items.maxlen:
            self.dropped += 1
        self._items.append(msg)
        self._ready.set()

    def offer_block(self, block: RowBlock) -> None:
        """A block of rows (:meth:`MavlinkLink.deliver_blocks`): one item."""
        if len(self._items) == self._items.maxlen:
            self.dropped += 1
        self._items.append(block)
        self._ready.set()

    def close(self) -> None:
        self._closed = True
        self._ready.set()

    def __len__(self) -> int:
        return len(self._items)

    def get_nowait(self) -> Message | None:
        return self._items.popleft() if self._items else None

    async def get(self) -> Message:
        if not self._items:
            await self.get_ready()
        return self._items.popleft()

    async def batch(self) -> list[Message]:
        """Every message waiting (at least one, in order), taken at once: a consumer that
        handles them in a plain loop pays one wake-up per chunk the link read, not an
        ``await`` per message. It yields to the event loop once between two batches."""
        if not self._items:
            await self.get_ready()
        else:
            await asyncio.sleep(0)  # (what waited came meanwhile: let the loop read on)
        items = list(self._items)
        self._items.clear()
        return items

    async def get_ready(self) -> None:
        """Until a message waits (raises :class:`LinkError` once the link is closed)."""
        while not self._items:
            if self._closed:
                raise LinkError("the link is closed")
            self._ready.clear()
            await self._ready.wait()

    def __aiter__(self) -> Self:
        return self

    async def __anext__(self) -> Message:
        self._served += 1
        if self._served % YIELD_EVERY == 0:
            # a consumer slower than the vehicle would otherwise never give the event loop
            # back while items wait: the link would not read, and a PARAM_SET echo or a
            # COMMAND_ACK would wait behind seconds of stream data
            await asyncio.sleep(0)
        return await self.get()


class _Writer:
    """File-like shim for pymavlink's ``MAVLink.send``: packed bytes go to the transport."""

    def __init__(self, link: MavlinkLink) -> None:
        self._link = link

    def write(self, data: bytes) -> None:
        self._link._write(data)


class MavlinkLink:
    """An async context manager owning one connection to one vehicle (see the module doc)."""

    def __init__(self, endpoint: Endpoint | str, *, source_system: int = 1,
                 source_component: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER,
                 heartbeat_period_s: float = 1.0,
                 reconnect_backoff_s: tuple[float, float] = (0.5, 8.0),
                 vehicle_timeout_s: float = 5.0, queue_size: int = 4096,
                 connect_timeout_s: float = 5.0, signing_key: bytes | None = None,
                 signing_link_id: int = 0, restore_timeout_s: float = 30.0) -> None:
        self.endpoint = parse_endpoint(endpoint) if isinstance(endpoint, str) else endpoint
        if not (1 <= source_system <= 255 and 0 <= source_component <= 255):
            raise ValueError("source_system is 1..255 and source_component 0..255")
        lo, hi = reconnect_backoff_s
        if not 0 < lo <= hi:
            raise ValueError("reconnect_backoff_s is (min, max) with 0 < min <= max")
        self.source_system = source_system
        self.source_component = source_component
        self.heartbeat_period_s = heartbeat_period_s
        self.reconnect_backoff_s = (float(lo), float(hi))
        self.vehicle_timeout_s = vehicle_timeout_s
        self.connect_timeout_s = connect_timeout_s
        self.restore_timeout_s = restore_timeout_s  # for the vehicle after a reconnect
        # packing (our sequence numbers); message constructors: link.mav.heartbeat_encode(...)
        self.mav = mavlink.MAVLink(_Writer(self), source_system, source_component)
        # one signing state for sending and parsing, kept across reconnects (replays stay
        # refused); the key itself is never logged nor shown
        self._signing = None if signing_key is None else new_signing(signing_key,
                                                                     link_id=signing_link_id)
        if self._signing is not None:
            self.mav.signing = self._signing
        self._warned_signing: set[str] = set()
        self._counts = collections.Counter[str]()
        self._messages = Subscription(None, queue_size)
        self._subscriptions: set[Subscription] = {self._messages}
        self._decode_only: frozenset[str] | None = None  # (decode_only)
        self._blocks = False  # (deliver_blocks)
        self._parser = self._new_parser()
        self._transport: Transport | None = None
        self._task_group: asyncio.TaskGroup | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._entered = False
        self._closed = False
        self._connected = asyncio.Event()
        self._vehicle: tuple[int, int] | None = None
        self._vehicle_found = asyncio.Event()
        self._heartbeat: Message | None = None
        self._heartbeat_mono_s: float | None = None
        self._heartbeat_event = asyncio.Event()
        self._heard_on_connection = False
        self._last_seq: dict[tuple[int, int], int] = {}
        self._by_type = collections.Counter[str]()  # messages received per type (stream rates)
        self._wanted_hz: dict[int, float] = {}  # streams asked for, asked again after a restart
        self._events = Subscription(None, 64)  # LinkEvents, for the application to say
        self._restore_task: asyncio.Task[None] | None = None
        self._vehicle_boot_s: float | None = None  # the vehicle's clock on this connection
        self._outbox: list[bytes] = []  # named floats of this turn of the loop (one write)
        self._pace_s = 0.0  # (pace)
        self._sleepers: list[tuple[float, int, asyncio.Future[None]]] = []  # (sleep) a heap

    def _new_parser(self) -> Any:
        parser = SigningParser(self._signing)
        check = None if self._signing is None else (
            lambda frame, system, component: parser.check_signature(bytearray(frame), system,
                                                                    component))
        self._framer = Framer(parser.parse_buffer, self._counts, check,
                              signing_required=self._signing is not None,
                              skipped=True)
        self._apply_decoding()
        return parser

    # --- lifetime ----------------------------------------------------------------------------

    async def __aenter__(self) -> Self:
        if self._entered:
            raise RuntimeError("a MavlinkLink can be entered once")
        self._entered = True
        try:
            transport = await open_transport(self.endpoint,
                                             connect_timeout_s=self.connect_timeout_s)
        except OSError as exc:
            raise LinkError(f"cannot connect to {self.endpoint}: {_reason(exc)}",
                            endpoint=str(self.endpoint)) from exc
        self._attach(transport)
        self._task_group = asyncio.TaskGroup()
        await self._task_group.__aenter__()
        self._tasks = [self._task_group.create_task(self._connection_loop(transport)),
                       self._task_group.create_task(self._heartbeat_loop())]
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None,
                        exc: BaseException | None, tb: TracebackType | None) -> None:
        for task in [*self._tasks, self._restore_task]:
            if task is not None:
                task.cancel()
        try:
            if self._task_group is not None:
                # Our loops never fail; the caller's exception is not the group's business.
                await self._task_group.__aexit__(None, None, None)
        finally:
            self._closed = True
            self._detach("link closed")
            for sub in self._subscriptions:
                sub.close()
            self._events.close()

    # --- state -------------------------------------------------------------------------------

    @property
    def messages(self) -> Subscription:
        """Every decoded message (and the RowBlocks of :meth:`deliver_blocks`):
        ``async for msg in link.messages``."""
        return self._messages

    @property
    def events(self) -> Subscription:
        """:class:`LinkEvent` s — reconnected, the vehicle rebooted — with the streams asked for
        again and their rates: ``async for event in link.events: print(event.text)``."""
        return self._events

    @property
    def connected(self) -> bool:
        """The transport is up (TCP connected; UDP socket bound; serial port open)."""
        return self._connected.is_set()

    async def wait_connected(self, timeout_s: float) -> None:
        try:
            async with asyncio.timeout(timeout_s):
                await self._connected.wait()
        except TimeoutError:
            raise LinkTimeout(f"connection to {self.endpoint}", timeout_s,
                              endpoint=str(self.endpoint)) from None

    @property
    def vehicle(self) -> tuple[int, int] | None:
        """(sysid, compid) of the autopilot, once a HEARTBEAT from it has been seen."""
        return self._vehicle

    @property
    def signing(self) -> bool:
        """MAVLink 2 signing is on: what we send is signed, only signed frames are accepted."""
        return self._signing is not None

    async def wait_vehicle(self, timeout_s: float) -> tuple[int, int]:
        try:
            async with asyncio.timeout(timeout_s):
                await self._vehicle_found.wait()
        except TimeoutError:
            raise LinkTimeout(f"vehicle heartbeat on {self.endpoint}", timeout_s,
                              endpoint=str(self.endpoint), hint=self._signing_hint()) from None
        assert self._vehicle is not None
        return self._vehicle

    @property
    def heartbeat(self) -> Message | None:
        """The vehicle's last HEARTBEAT."""
        return self._heartbeat

    @property
    def heartbeat_age_s(self) -> float:
        """Seconds since the vehicle's last HEARTBEAT (infinite before the first)."""
        if self._heartbeat_mono_s is None:
            return float("inf")
        return time.monotonic() - self._heartbeat_mono_s

    async def wait_heartbeat(self, timeout_s: float) -> Message:
        """The vehicle's next HEARTBEAT (one received after this call)."""
        event = self._heartbeat_event
        try:
            async with asyncio.timeout(timeout_s):
                await event.wait()
        except TimeoutError:
            raise LinkTimeout(f"vehicle heartbeat on {self.endpoint}", timeout_s,
                              endpoint=str(self.endpoint), hint=self._signing_hint()) from None
        assert self._heartbeat is not None
        return self._heartbeat

    @property
    def armed(self) -> bool | None:
        """Armed according to the vehicle's last HEARTBEAT; None before the first."""
        if self._heartbeat is None:
            return None
        return bool(self._heartbeat.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def stats(self) -> LinkStats:
        c = self._counts
        return LinkStats(bytes_received=c["bytes_received"], bytes_sent=c["bytes_sent"],
                         messages_received=sum(self._by_type.values()),
                         messages_sent=c["messages_sent"], crc_errors=c["crc_errors"],
                         bad_data=c["bad_data"], packets_lost=c["packets_lost"],
                         reconnects=c["reconnects"],
                         dropped=sum(s.dropped for s in self._subscriptions) + c["dropped"],
                         unsigned_rejected=c["unsigned_rejected"],
                         bad_signature=c["bad_signature"])

    @property
    def messages_by_type(self) -> dict[str, int]:
        """Messages received per type since the link was entered (a copy): rates per stream
        are its differences over time."""
        return dict(self._by_type)

    def subscribe(self, *types: str, maxsize: int = 256) -> _SubscriptionScope:
        """``with link.subscribe("PARAM_VALUE") as inbox: msg = await inbox.get()`` — messages
        of these types (all when none given) from now until the block ends."""
        return _SubscriptionScope(self, frozenset(types) if types else None, maxsize)

    # --- sending -----------------------------------------------------------------------------

    async def send(self, msg: Message) -> None:
        """Pack ``msg`` with our system/component and sequence and write it; raises
        :class:`LinkError` while the link is down."""
        self.send_nowait(msg)

    def send_nowait(self, msg: Message) -> None:
        if self._transport is None:
            raise LinkError(f"not connected to {self.endpoint}", endpoint=str(self.endpoint))
        if self._signing is not None:
            raise_timestamp(self._signing, time.time())
        self.mav.send(msg)
        self._counts["messages_sent"] += 1

    def send_many_nowait(self, msgs: list[Message]) -> None:
        """Several messages packed in one write (one system call, where a loopback TCP send
        costs the sender the receiver's work too): pymavlink's ``MAVLink.send`` for each."""
        if self._transport is None:
            raise LinkError(f"not connected to {self.endpoint}", endpoint=str(self.endpoint))
        if self._signing is not None:
            raise_timestamp(self._signing, time.time())
        mav, out = self.mav, []
        for msg in msgs:
            buf = msg.pack(mav)
            out.append(buf)
            mav.seq = (mav.seq + 1) % 256
            mav.total_packets_sent += 1
            mav.total_bytes_sent += len(buf)
        self._write(b"".join(out))
        self._counts["messages_sent"] += len(msgs)

    def send_named_floats(self, boot_ms: int, values: Iterable[tuple[str, float]]) -> None:
        """NAMED_VALUE_FLOAT messages (name ≤ 10 characters, value), packed by
        :func:`~companion.link.framing.frame_v2` (pymavlink's packing when signing), written
        with all the others of this turn of the event loop, in one write."""
        if self._signing is not None:
            encode = self.mav.named_value_float_encode
            self.send_many_nowait([encode(boot_ms, name.encode(), float(value))
                                   for name, value in values])
            return
        if self._transport is None:
            raise LinkError(f"not connected to {self.endpoint}", endpoint=str(self.endpoint))
        mav, out = self.mav, []
        pack, msgid = NAMED_VALUE_FLOAT.unpacker.pack, NAMED_VALUE_FLOAT.id
        for name, value in values:
            out.append(frame_v2(msgid, pack(boot_ms, float(value), name.encode()), mav.seq,
                                mav.srcSystem, mav.srcComponent))
            mav.seq = (mav.seq + 1) % 256
        mav.total_packets_sent += len(out)
        data = b"".join(out)
        mav.total_bytes_sent += len(data)
        self._counts["messages_sent"] += len(out)
        if not self._outbox:  # what the event loop's turn sends goes in one write
            asyncio.get_running_loop().call_soon(self._flush_outbox)
        self._outbox.append(data)

    def _flush_outbox(self) -> None:
        """One write for the output of a turn of the event loop: a write to a loopback TCP
        peer costs the sender the receiver's work too (some 0.1-0.4 ms here)."""
        data, self._outbox = b"".join(self._outbox), []
        try:
            self._write(data)
        except LinkError as exc:  # lost meanwhile: the heading output goes on at reconnect
            log.debug("named floats: %s", exc)

    def _write(self, data: bytes) -> None:
        transport = self._transport
        if transport is None:
            raise LinkError(f"not connected to {self.endpoint}", endpoint=str(self.endpoint))
        try:
            transport.write(data)
        except (TransportClosed, OSError) as exc:
            raise LinkError(f"{self.endpoint}: {_reason(exc)}",
                            endpoint=str(self.endpoint)) from exc
        self._counts["bytes_sent"] += len(data)

    def _require_vehicle(self) -> tuple[int, int]:
        if self._vehicle is None:
            raise LinkError(f"no vehicle heard on {self.endpoint} yet",
                            endpoint=str(self.endpoint))
        return self._vehicle

    async def command_long(self, command: int, *params: float, timeout_s: float = 1.0,
                           retries: int = 3, target: tuple[int, int] | None = None) -> int:
        """Send COMMAND_LONG (up to 7 params) and return the COMMAND_ACK result (MAV_RESULT).

        Repeated up to ``retries`` times, ``timeout_s`` apart, with the confirmation field
        counting up as the MAVLink command protocol asks; MAV_RESULT_IN_PROGRESS extends the
        wait. Raises :class:`LinkTimeout` when no ACK comes back.
        """
        if len(params) > 7:
            raise ValueError("COMMAND_LONG has 7 parameters")
        sysid, compid = target or self._require_vehicle()
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        loop = asyncio.get_running_loop()
        name = enum_name("MAV_CMD", command)
        with self.subscribe("COMMAND_ACK") as acks:
            for attempt in range(retries):
                try:
                    self.send_nowait(self.mav.command_long_encode(sysid, compid, command,
                                                                  min(attempt, 255), *p))
                except LinkError as exc:
                    log.debug("%s: %s", name, exc)
                deadline = loop.time() + timeout_s
                while True:
                    try:
                        async with asyncio.timeout_at(deadline):
                            ack = await acks.get()
                    except TimeoutError:
                        break
                    if ack.command != command or ack.get_srcSystem() != sysid:
                        continue
                    if getattr(ack, "target_system", 0) not in (0, self.source_system):
                        continue  # an answer to another ground station
                    if ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
                        deadline = loop.time() + timeout_s
                        continue
                    log.debug("%s -> %s", name, enum_name("MAV_RESULT", ack.result))
                    return int(ack.result)
        raise LinkTimeout(f"COMMAND_ACK for {name}", timeout_s, attempts=retries,
                          endpoint=str(self.endpoint))

    async def request_streams(self, rates_hz: Mapping[int | str, float], *,
                              timeout_s: float = 0.5, retries: int = 3) -> dict[int, str]:
        """Ask for messages at rates (0 stops one): MAV_CMD_SET_MESSAGE_INTERVAL per message;
        where that is not ACCEPTED (or not answered) REQUEST_DATA_STREAM of the ArduPilot
        stream that carries it. Returns ``{message_id: "interval" | "stream" | "failed"}``.
        """
        sysid, compid = self._require_vehicle()
        how: dict[int, str] = {}
        fallback: dict[int, float] = {}  # stream id -> rate_hz
        for message, rate_hz in rates_hz.items():
            mid = message_id(message)
            if rate_hz > 0:
                self._wanted_hz[mid] = float(rate_hz)  # asked again after a restart
            else:
                self._wanted_hz.pop(mid, None)
            interval_us = -1.0 if rate_hz <= 0 else 1e6 / rate_hz  # -1: stop; 0 would be default
            try:
                result = await self.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mid,
                                                 interval_us, timeout_s=timeout_s,
                                                 retries=retries)
            except LinkTimeout:
                result = None
            if result == mavlink.MAV_RESULT_ACCEPTED:
                how[mid] = "interval"
                continue
            stream = STREAM_OF_MESSAGE.get(mid)
            log.info("SET_MESSAGE_INTERVAL %s: %s; %s", mid,
                     "no ACK" if result is None else enum_name("MAV_RESULT", result),
                     "falling back to REQUEST_DATA_STREAM" if stream is not None
                     else "and no data stream carries it")
            if stream is None:
                how[mid] = "failed"
                continue
            fallback[stream] = max(fallback.get(stream, 0.0), rate_hz)
            how[mid] = "stream"
        for stream, rate_hz in fallback.items():
            msg = self.mav.request_data_stream_encode(sysid, compid, stream,
                                                      max(1, round(rate_hz)) if rate_hz > 0
                                                      else 0, 1 if rate_hz > 0 else 0)
            for _ in range(retries):  # no ACK exists for this one: say it a few times
                try:
                    self.send_nowait(msg)
                except LinkError as exc:
                    log.debug("REQUEST_DATA_STREAM: %s", exc)
                await asyncio.sleep(0.02)
        return how

    async def measure_rates(self, messages: Iterable[int | str], *, span_s: float = 2.0,
                            timeout_s: float = 8.0, absent_s: float = ABSENT_S
                            ) -> dict[int, float]:
        """Rates (Hz of the vehicle's clock) at which ``messages`` arrive from the vehicle,
        each over ``span_s`` of its clock or what came within ``timeout_s`` (0.0: fewer than
        two). A message not heard at all gets ``absent_s`` more once all the others are
        measured (a vehicle without a third IMU never sends SCALED_IMU3: no need to wait it
        out). A message repeated with the same stamp counts once; one without a stamp
        (SIMSTATE) is placed on the vehicle's clock by the last ATTITUDE or SYSTEM_TIME."""
        mids = [message_id(m) for m in messages]
        names = {message_name(m): m for m in mids}
        stamps: dict[str, list[float]] = {n: [] for n in names}
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        shortened = False
        with self.subscribe(*names, maxsize=4096) as inbox:
            while any(len(ts) < 2 or ts[-1] - ts[0] < span_s for ts in stamps.values()):
                if not shortened and all(not ts or (len(ts) >= 2 and ts[-1] - ts[0] >= span_s)
                                         for ts in stamps.values()):
                    deadline, shortened = min(deadline, loop.time() + absent_s), True
                try:
                    async with asyncio.timeout_at(deadline):
                        msg = await inbox.get()
                except TimeoutError:
                    break
                if self._vehicle is not None and msg.get_srcSystem() != self._vehicle[0]:
                    continue
                t = _boot_time_s(msg)
                ts = stamps[msg.get_type()]
                if t is None:  # no stamp of its own (SIMSTATE): the vehicle's clock now
                    t = self._vehicle_boot_s if self._vehicle_boot_s is not None \
                        else loop.time()
                    if ts and t < ts[-1] - 1.0:
                        ts.clear()
                    ts.append(max(t, ts[-1]) if ts else t)
                    continue
                if ts and t < ts[-1] - 1.0:
                    ts.clear()  # the vehicle restarted meanwhile
                elif ts and t <= ts[-1]:
                    continue
                ts.append(t)
        return {names[n]: (len(ts) - 1) / (ts[-1] - ts[0]) if len(ts) >= 2 else 0.0
                for n, ts in stamps.items()}

    async def negotiate_streams(self, rates_hz: Mapping[int | str, float], *,
                                span_s: float = 2.0, timeout_s: float = 8.0) -> StreamRates:
        """:meth:`request_streams`, then :meth:`measure_rates`; what comes at less than half
        the rate asked for is asked once more (a request lost) and measured again. ArduPilot
        caps rates at what its loop and link give (SITL: about 22 Hz at SCHED_LOOP_RATE 50):
        the result says what it answered."""
        wanted = {message_id(m): float(hz) for m, hz in rates_hz.items()}
        how = await self.request_streams(wanted)
        on = [m for m, hz in wanted.items() if hz > 0]
        measured = await self.measure_rates(on, span_s=span_s, timeout_s=timeout_s)
        short = StreamRates(wanted, how, measured).short()
        if short:
            log.info("asking again for %s", ", ".join(map(message_name, short)))
            how.update(await self.request_streams({m: wanted[m] for m in short}))
            measured.update(await self.measure_rates(short, span_s=span_s, timeout_s=timeout_s))
        return StreamRates(wanted, how, measured)

    def _schedule_restore(self, kind: str) -> None:
        if self._task_group is None or self._closed:
            return
        if self._restore_task is not None and not self._restore_task.done():
            self._restore_task.cancel()
        self._restore_task = self._task_group.create_task(self._restore_streams(kind))

    async def _restore_streams(self, kind: str) -> None:
        """After a reconnect or a reboot: the streams asked for, again, and their rates."""
        where = (f"reconnected to {self.endpoint}" if kind == "reconnected"
                 else f"vehicle rebooted (on {self.endpoint})")
        try:
            await self.wait_heartbeat(self.restore_timeout_s)
            if not self._wanted_hz:
                event = LinkEvent(kind, where, None)
            else:
                rates = await self.negotiate_streams(dict(self._wanted_hz))
                event = LinkEvent(kind, f"{where}: re-requested {rates.requested()}; "
                                        f"measured {rates.summary()}", rates)
        except LinkError as exc:  # LinkTimeout included
            event = LinkEvent(kind, f"{where}, but the streams were not re-requested: {exc}",
                              None)
        except Exception as exc:  # noqa: BLE001 (a background task must not end the link)
            log.exception("restoring streams")
            event = LinkEvent(kind, f"{where}, but restoring the streams failed: {exc}", None)
        log.warning("%s", event.text)
        self._events.offer(event)

    # --- background --------------------------------------------------------------------------

    def pace(self, period_s: float) -> None:
        """Read the connection at most once every ``period_s`` (0: as the bytes arrive; a
        period over ``MAX_PACE_S`` in equal parts of at most that) while nobody waits for a
        reply (no :meth:`subscribe` open: a parameter, a command acknowledged, rates
        measured): a consumer that needs the messages once an output period is woken once a
        period, not once a chunk. TCP and serial only (:meth:`Transport.pace`)."""
        period_s = max(0.0, period_s)
        self._pace_s = period_s / math.ceil(period_s / MAX_PACE_S) if period_s > 0 else 0.0
        self._apply_pace()

    async def sleep(self, delay_s: float) -> None:
        """``asyncio.sleep``, but paced (:meth:`pace`) it ends with the first read from half
        a period before ``delay_s`` on (a period after it at the latest, whatever is read):
        periodic work wakes with the reads, not the process on its own for it."""
        if self._pace_s <= 0:
            await asyncio.sleep(delay_s)
            return
        loop = asyncio.get_running_loop()
        woken = loop.create_future()
        due_s = loop.time() + delay_s - 0.5 * self._pace_s
        latest = loop.call_at(due_s + 1.5 * self._pace_s, _wake, woken)
        heapq.heappush(self._sleepers, (due_s, id(woken), woken))
        try:
            await woken
        finally:
            latest.cancel()

    def _wake_sleepers(self) -> None:
        """After a read: the sleepers (:meth:`sleep`) whose time has come."""
        sleepers = self._sleepers
        if sleepers and sleepers[0][0] <= (now := asyncio.get_running_loop().time()):
            while sleepers and sleepers[0][0] <= now:
                _wake(heapq.heappop(sleepers)[2])

    def _apply_pace(self) -> None:
        if self._transport is not None:
            waiting = len(self._subscriptions) > 1  # (the first: messages)
            self._transport.pace(0.0 if waiting else self._pace_s)

    def _attach(self, transport: Transport) -> None:
        self._transport = transport
        self._apply_pace()
        self._parser = self._new_parser()  # no half frame carried over from the last connection
        self._last_seq.clear()
        self._heard_on_connection = False
        self._vehicle_boot_s = None
        self._warned_signing.clear()
        self._connected.set()
        log.info("connected to %s", self.endpoint)

    def _detach(self, reason: str) -> None:
        transport, self._transport = self._transport, None
        self._connected.clear()
        if transport is not None:
            transport.close()
            if not self._closed:
                log.warning("link to %s lost: %s", self.endpoint, reason)

    async def _connection_loop(self, transport: Transport) -> None:
        lo, hi = self.reconnect_backoff_s
        delay = lo
        current: Transport | None = transport
        while True:
            if current is None:
                try:
                    current = await open_transport(self.endpoint,
                                                   connect_timeout_s=self.connect_timeout_s)
                except OSError as exc:
                    log.info("reconnecting to %s: %s; next try in %.1f s", self.endpoint,
                             _reason(exc), delay)
                    await asyncio.sleep(delay)
                    delay = min(2.0 * delay, hi)
                    continue
                self._counts["reconnects"] += 1
                self._attach(current)
                self._schedule_restore("reconnected")
                delay = lo
            reason = await self._pump(current)
            self._detach(reason)
            current = None
            await asyncio.sleep(delay)

    async def _pump(self, transport: Transport) -> str:
        """Dispatch what the connection delivers until it is lost; returns why. Silence is
        watched aside (:meth:`_watch_silence`, a wake-up every ``check_s``), not by a timer
        per read."""
        watchdog = asyncio.create_task(self._watch_silence(transport))
        try:
            transport.deliver_to(self._feed)  # parsed and dispatched as the bytes arrive
            return await transport.wait_closed()
        finally:
            watchdog.cancel()

    async def _watch_silence(self, transport: Transport) -> None:
        """End ``transport`` (its reason what :meth:`_pump` returns) once the vehicle is silent
        too long: UDP and serial have no end of their own, and TCP says when it ends but not
        when it is half open (a cut network, a peer that accepted and froze)."""
        check_s = min(0.5, self.vehicle_timeout_s / 4)
        tcp_silence_s = max(self.vehicle_timeout_s, TCP_SILENCE_S)
        since = time.monotonic()
        while True:
            await self.sleep(check_s)
            if not self.endpoint.is_stream:
                if self._heard_on_connection and self.heartbeat_age_s > self.vehicle_timeout_s:
                    transport.end(f"no heartbeat from the vehicle for {self.vehicle_timeout_s:g} s")
                    return
            elif min(self.heartbeat_age_s, time.monotonic() - since) > tcp_silence_s:
                transport.end(f"no heartbeat on this TCP connection for {tcp_silence_s:g} s")
                return

    def _feed(self, data: bytes) -> None:
        self._counts["bytes_received"] += len(data)
        try:
            msgs = self._framer.feed(data)
        except Exception as exc:  # noqa: BLE001 (bytes off a radio must never stop the link)
            log.debug("parser: %s", exc)
            self._counts["bad_data"] += 1
            self._parser = self._new_parser()
            return
        arrival_s = time.time()  # as a tlog records it: the heading output and the clock use it
        for msg in msgs or ():
            if type(msg) is Skipped:  # (a type nobody reads: counted, in its place)
                self._count(message_name(msg.msgid), msg.seq, (msg.system, msg.component))
                continue
            if type(msg) is RowBlock:
                self._count_rows(msg)
                msg.arrival_s = arrival_s
                self._block_clock(msg)
                self._messages.offer_block(msg)
                continue
            msg._timestamp = arrival_s
            try:
                self._dispatch(msg)
            except Exception:
                log.exception("dispatching %s", msg.get_type())
        self._wake_sleepers()

    def _dispatch(self, msg: Message) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            if reason == "Invalid signature":
                self._reject(bytes(msg.data))
                return
            self._counts["crc_errors" if "CRC" in reason.upper() else "bad_data"] += 1
            return
        if self._signing is not None and mtype.startswith("UNKNOWN_"):
            # pymavlink hands over unknown message ids before it checks signatures
            frame = bytes(msg.get_msgbuf())
            if not self._parser.frame_signature_ok(frame):
                self._reject(frame)
                return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if not self._count(mtype, msg.get_seq(), src):
            return
        if mtype == "HEARTBEAT":
            self._on_heartbeat(msg, src)
        elif mtype in _CLOCK_MESSAGES and src == self._vehicle:
            t = msg.time_boot_ms * 1e-3
            if self._vehicle_boot_s is not None and t < self._vehicle_boot_s - REBOOT_STEP_S:
                self._schedule_restore("rebooted")  # its streams are back at their defaults
            self._vehicle_boot_s = t
        for sub in self._subscriptions:
            sub.offer(msg)

    def _block_clock(self, block: RowBlock) -> None:
        """The vehicle's clock from a block's ATTITUDE rows, as :meth:`_dispatch` reads it from
        each ATTITUDE message."""
        got = block.columns().get("ATTITUDE")
        if got is None or self._vehicle is None:
            return
        at, rows = got
        t = rows["time_boot_ms"] * 1e-3
        if block.source != self._vehicle:
            src = block.sources()[at]
            t = t[(src[:, 0] == self._vehicle[0]) & (src[:, 1] == self._vehicle[1])]
            if not len(t):
                return
        last = self._vehicle_boot_s
        if (last is not None and t[0] < last - REBOOT_STEP_S) \
                or (len(t) > 1 and float(np.min(np.diff(t))) < -REBOOT_STEP_S):
            self._schedule_restore("rebooted")  # its streams are back at their defaults
        self._vehicle_boot_s = float(t[-1])

    def _count_rows(self, block: RowBlock) -> None:
        """:meth:`_count` of every frame a block stands for, in order; one sender's at once."""
        src = block.source
        if src is not None:
            seqs = np.array([h[1] for h in block.headers])
            last = self._last_seq.get(src)
            before = np.empty_like(seqs)
            before[0] = seqs[0] - 1 if last is None else last
            before[1:] = seqs[:-1]
            gaps = (seqs - before - 1) % 256
            if np.all(gaps < 128):  # (no packet late: the rule of _count, at once)
                for msgid, n in collections.Counter(h[0] for h in block.headers).items():
                    self._by_type[message_name(msgid)] += n
                self._counts["packets_lost"] += int(gaps.sum())
                self._last_seq[src] = int(seqs[-1])
                return
        for msgid, seq, system, component in block.headers:  # several senders, or one late
            self._count(message_name(msgid), seq, (system, component))

    def _count(self, mtype: str, seq: int, src: tuple[int, int]) -> bool:
        """A message counted (by type, and the packets lost before it); False: our own."""
        if src == (self.source_system, self.source_component):
            return False  # our own packets echoed back by a router
        self._by_type[mtype] += 1  # (their sum: LinkStats.messages_received)
        last = self._last_seq.get(src)
        gap = (seq - last - 1) % 256 if last is not None else 0
        if gap < 128:  # larger: a late or repeated packet, which neither counts nor moves on
            self._counts["packets_lost"] += gap
            self._last_seq[src] = seq
        return True

    def deliver_blocks(self, on: bool) -> None:
        """The :attr:`messages` inbox's consumer takes the RAW_IMU, SCALED_IMU2/3 and ATTITUDE
        rows of each read as :class:`~companion.link.framing.RowBlock` items (``on``), not as a
        message each — while the link is unsigned and no other inbox reads those types; off,
        the blocks still waiting are turned into their messages."""
        self._blocks = on
        if not on:
            items = self._messages._items
            if any(type(m) is RowBlock for m in items):
                kept = [x for m in items
                        for x in (m.messages() if type(m) is RowBlock else (m,))]
                items.clear()
                items.extend(kept)
        self._apply_decoding()

    def decode_only(self, types: Iterable[str] | None) -> None:
        """Decode only messages of ``types`` (None: every one), those the link reads itself
        (HEARTBEAT, the clock) and those of the :meth:`subscribe` inboxes open: the frames of
        other types are cut, CRC-checked and counted (:attr:`stats`, by type, packets lost)
        but neither decoded nor delivered. pymavlink decodes a message in some 100 µs of CPU
        on this machine, and a vehicle sends many that the consumer never reads. Signed links
        decode everything (the signature is checked by pymavlink's parser)."""
        self._decode_only = None if types is None else frozenset(types)
        self._apply_decoding()

    def _apply_decoding(self) -> None:
        self._framer.own = (self.source_system, self.source_component)
        others = [sub.types for sub in self._subscriptions if sub is not self._messages]
        self._framer.blocked = BLOCKED_IDS if self._blocks and self._signing is None and all(
            t is not None and not t & BLOCKED_SET for t in others) else None
        wanted = self._decode_only
        if wanted is None or self._signing is not None or any(
                sub.types is None for sub in self._subscriptions if sub is not self._messages):
            self._framer.decoded = None
            return
        names = {"HEARTBEAT", *_CLOCK_MESSAGES, *wanted}
        for sub in self._subscriptions:
            if sub.types is not None:
                names |= sub.types
        self._framer.decoded = {mid for mid in map(_message_id_or_none, names) if mid is not None}

    def _reject(self, frame: bytes) -> None:
        """A frame refused by signing: counted, said once per connection, never delivered."""
        signed = frame_is_signed(frame)
        kind = "bad_signature" if signed else "unsigned_rejected"
        self._counts[kind] += 1
        if kind not in self._warned_signing:
            self._warned_signing.add(kind)
            log.warning("%s: dropping %s packets (signing is required; see LinkStats.%s)",
                        self.endpoint, "wrongly signed or replayed" if signed else "unsigned",
                        kind)

    def _signing_hint(self) -> str:
        """Why no vehicle was heard, when signing explains it."""
        c = self._counts
        if self._signing is None:
            return ""
        if c["bad_signature"]:
            return (f"{c['bad_signature']} packets with a wrong signature dropped: "
                    "is it the vehicle's signing key?")
        if c["unsigned_rejected"]:
            return (f"{c['unsigned_rejected']} unsigned packets dropped: "
                    "signing is not set up on the vehicle")
        return ""

    def _on_heartbeat(self, msg: Message, src: tuple[int, int]) -> None:
        if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
            return  # a GCS, a companion, a gimbal...
        if self._vehicle is None or (src[0] == self._vehicle[0] and src[1] == AUTOPILOT_COMPONENT
                                     and self._vehicle[1] != AUTOPILOT_COMPONENT):
            log.info("vehicle %d/%d (%s, %s)", src[0], src[1],
                     enum_name("MAV_TYPE", msg.type), enum_name("MAV_AUTOPILOT", msg.autopilot))
            if self._signing is None and frame_is_signed(msg.get_msgbuf()):
                log.warning("vehicle %d/%d signs its packets: without a signing key it will "
                            "ignore what we send", *src)
            self._vehicle = src
            self._vehicle_found.set()
        if src != self._vehicle:
            return
        self._heartbeat = msg
        self._heartbeat_mono_s = time.monotonic()
        self._heard_on_connection = True
        event, self._heartbeat_event = self._heartbeat_event, asyncio.Event()
        event.set()

    async def _heartbeat_loop(self) -> None:
        while True:
            if self._transport is not None:
                try:
                    self.send_nowait(self.mav.heartbeat_encode(
                        mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                        0, 0, mavlink.MAV_STATE_ACTIVE))
                except LinkError as exc:
                    log.debug("heartbeat: %s", exc)
            await self.sleep(self.heartbeat_period_s)

    # for tests and diagnostics
    @property
    def transport(self) -> Transport | None:
        return self._transport

    @property
    def udp_peer(self) -> tuple[str, int] | None:
        t = self._transport
        return t.peer if isinstance(t, UdpTransport) else None


class _SubscriptionScope:
    def __init__(self, link: MavlinkLink, types: frozenset[str] | None, maxsize: int) -> None:
        self._link = link
        self._sub = Subscription(types, maxsize)

    def __enter__(self) -> Subscription:
        if self._link._closed:
            self._sub.close()
        self._link._subscriptions.add(self._sub)
        self._link._apply_pace()  # a reply awaited: read as it comes
        self._link._apply_decoding()
        return self._sub

    def __exit__(self, *exc: object) -> None:
        self._link._subscriptions.discard(self._sub)
        self._link._counts["dropped"] += self._sub.dropped
        self._link._apply_pace()
        self._link._apply_decoding()


def _wake(future: asyncio.Future[None]) -> None:
    if not future.done():
        future.set_result(None)


def _reason(exc: BaseException) -> str:
    if isinstance(exc, TimeoutError):
        return "timed out"
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    return str(exc) or type(exc).__name__

