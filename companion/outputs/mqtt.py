"""Publish heading, calibration and status to an MQTT broker without ever blocking the caller.

Topics (``PREFIX`` from the URL, default ``companion``; ``SYSID`` the vehicle's MAVLink system):

=============================  ================================================  =====  ========
topic                          payload (UTF-8 JSON)                              QoS    retained
=============================  ================================================  =====  ========
``PREFIX/SYSID/heading``       the dict given to :meth:`MqttPublisher.heading`   0      no
``PREFIX/SYSID/calibration``   a calibration.json document                       1      yes
``PREFIX/SYSID/status``        ``{"state": "COLLECTING", ...}``; will and clean   1      yes
                               close: ``{"state": "offline"}``; on connect the
                               latest status, or ``{"state": "online"}``
=============================  ================================================  =====  ========

Non-finite floats become ``null`` (JSON has no NaN). The status topic always carries a JSON
object with a ``state`` key, so one parser reads the will as well as the service's states.

Delivery: the three methods only enqueue. Headings go into a bounded queue and are dropped --
counted in :attr:`MqttCounters.headings_dropped` -- while the broker is unreachable or the queue
is full (a stale heading is worth nothing). The latest calibration and status are kept and
published again after every (re)connect, since a restarted broker may have lost its retained
messages. A background task connects with :class:`aiomqtt.Client`, publishes, and on any
:class:`aiomqtt.MqttError` reconnects after a back-off growing from 0.5 s to 10 s.

Neither the password nor a URL containing it is ever logged: log lines use
:meth:`MqttUrl.redacted`.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import secrets
import ssl
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Self
from urllib.parse import unquote, urlsplit

import aiomqtt

log = logging.getLogger(__name__)

DEFAULT_PREFIX = "companion"
DEFAULT_PORTS = {"mqtt": 1883, "mqtts": 8883}
HEADING_QUEUE_SIZE = 64
BACKOFF_MIN_S = 0.5
BACKOFF_MAX_S = 10.0
CLOSE_TIMEOUT_S = 2.0
PUBLISH_TIMEOUT_S = 5.0
OFFLINE = {"state": "offline"}
ONLINE = {"state": "online"}


@dataclass(frozen=True)
class MqttUrl:
    """A parsed ``mqtt[s]://[user[:password]@]host[:port][/prefix]``."""

    host: str
    port: int
    tls: bool
    prefix: str = DEFAULT_PREFIX
    username: str | None = None
    password: str | None = field(default=None, repr=False)

    def redacted(self) -> str:
        """The URL for logs: the user is shown, the password never."""
        user = ""
        if self.username is not None:
            user = f"{self.username}:***@" if self.password else f"{self.username}@"
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{'mqtts' if self.tls else 'mqtt'}://{user}{host}:{self.port}/{self.prefix}"


def _redact(url: str) -> str:
    """``url`` with anything before the last ``@`` of its authority replaced by ``***``."""
    scheme, sep, rest = url.partition("://")
    return f"{scheme}{sep}***@{rest.rpartition('@')[2]}" if "@" in rest else url


def parse_mqtt_url(url: str) -> MqttUrl:
    """Parse ``mqtt://host:port/PREFIX`` (``mqtts://`` for TLS; ports default to 1883 / 8883).

    User name and password may be given in the URL, percent-encoded (``#``, ``?``, ``/``, ``@``
    must be). The prefix may have several levels (``ship/bridge``) but no wildcards; it defaults
    to ``companion``. Errors are ValueError messages that never contain the password.
    """
    safe = _redact(url)
    if "#" in url or "?" in url:
        raise ValueError(f"MQTT URL {safe!r}: no '#' or '?' (no wildcards, no query; "
                         "percent-encode them in a password)")
    try:
        parts = urlsplit(url)
        scheme, host, port = parts.scheme.lower(), parts.hostname, parts.port
        username, password = parts.username, parts.password
    except ValueError as exc:  # bad port; the message does not echo the URL
        raise ValueError(f"MQTT URL {safe!r}: {exc}") from None
    if scheme not in DEFAULT_PORTS:
        raise ValueError(f"MQTT URL {safe!r}: scheme must be mqtt:// or mqtts://")
    if not host:
        raise ValueError(f"MQTT URL {safe!r}: no host")
    prefix = parts.path.strip("/") or DEFAULT_PREFIX
    if "+" in prefix or "\0" in prefix or "//" in prefix:
        raise ValueError(f"MQTT URL {safe!r}: prefix {prefix!r} must be topic levels, no wildcards")
    return MqttUrl(
        host=host,
        port=port or DEFAULT_PORTS[scheme],
        tls=scheme == "mqtts",
        prefix=prefix,
        username=None if username is None else unquote(username),
        password=None if password is None else unquote(password),
    )


def _jsonable(value: Any) -> Any:
    """Plain JSON values: non-finite floats -> None; numpy scalars and arrays via ``tolist``."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if hasattr(value, "tolist"):
        return _jsonable(value.tolist())
    return value


def encode(doc: dict[str, Any]) -> bytes:
    """The wire form of a payload: compact UTF-8 JSON, strict (no NaN)."""
    return json.dumps(_jsonable(doc), separators=(",", ":"), allow_nan=False).encode()


@dataclass
class MqttCounters:
    """What happened since the publisher started."""

    connects: int = 0
    connect_failures: int = 0
    disconnects: int = 0
    headings_published: int = 0
    headings_dropped: int = 0
    retained_published: int = 0


class MqttPublisher:
    """Heading, calibration and status to ``PREFIX/SYSID/...`` (see the module docstring).

    ::

        async with MqttPublisher("mqtt://broker/companion", sysid=1) as pub:
            pub.status({"state": "COLLECTING"})
            pub.heading({"time": t, "compasses": [...]})

    ``username`` / ``password`` override those in the URL; ``tls_ca`` is a CA file for
    ``mqtts://`` (without it the system's trust store is used). ``client_id`` defaults to
    ``companion-SYSID-<random>``. Nothing here raises because of the broker: watch
    :attr:`connected` and :attr:`counters`.
    """

    def __init__(
        self,
        url: str,
        *,
        sysid: int,
        username: str | None = None,
        password: str | None = None,
        tls_ca: str | None = None,
        client_id: str | None = None,
    ) -> None:
        self.url = parse_mqtt_url(url)
        if tls_ca is not None and not self.url.tls:
            raise ValueError(f"tls_ca given but {self.url.redacted()} is not mqtts://")
        self._username = username if username is not None else self.url.username
        self._password = password if password is not None else self.url.password
        self._tls_context = ssl.create_default_context(cafile=tls_ca) if self.url.tls else None
        self.sysid = sysid
        self.client_id = client_id or f"companion-{sysid}-{secrets.token_hex(3)}"
        self.base_topic = f"{self.url.prefix}/{sysid}"
        self.connected = False
        self.counters = MqttCounters()
        self._headings: asyncio.Queue[bytes] = asyncio.Queue(HEADING_QUEUE_SIZE)
        self._latest: dict[str, bytes] = {}  # retained topic -> latest payload
        self._pending: dict[str, bytes] = {}  # retained topic -> payload not yet published
        self._wake = asyncio.Event()
        self._closing = asyncio.Event()
        self._tg: asyncio.TaskGroup | None = None
        self._task: asyncio.Task[None] | None = None

    # -- the caller's side: never blocks, never raises because of the broker -------------------

    def heading(self, payload: dict[str, Any]) -> None:
        """Queue a heading message (QoS 0); dropped and counted if the broker is down or slow.

        Suggested shape: ``{"time": unix_s, "compasses": [{"index": 0, "heading_mag_deg": ...,
        "heading_true_deg": ..., "predicted_error_deg": ...}, ...]}``; it is sent as given.
        """
        if not self.connected:
            self.counters.headings_dropped += 1
            return
        try:
            self._headings.put_nowait(encode(payload))
        except asyncio.QueueFull:
            self.counters.headings_dropped += 1
            return
        self._wake.set()

    def calibration(self, doc: dict[str, Any]) -> None:
        """Publish a calibration document (retained, QoS 1); the latest is kept for reconnects."""
        self._retain(f"{self.base_topic}/calibration", encode(doc))

    def status(self, doc: dict[str, Any]) -> None:
        """Publish the service status ``{"state": ..., ...}`` (retained, QoS 1)."""
        if "state" not in doc:
            raise ValueError("status document needs a 'state' key")
        self._retain(f"{self.base_topic}/status", encode(doc))

    @property
    def pending(self) -> int:
        """Messages accepted but not yet handed to the broker (queued headings and retained)."""
        return self._headings.qsize() + len(self._pending)

    def _retain(self, topic: str, payload: bytes) -> None:
        self._latest[topic] = payload
        self._pending[topic] = payload
        self._wake.set()

    # -- lifetime ------------------------------------------------------------------------------

    async def __aenter__(self) -> Self:
        self._tg = asyncio.TaskGroup()
        await self._tg.__aenter__()
        self._task = self._tg.create_task(self._run(), name="mqtt-publisher")
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        """Flush, publish ``offline`` and disconnect cleanly if that takes < 2 s; else cancel."""
        assert self._tg is not None and self._task is not None
        self._closing.set()
        self._wake.set()
        await asyncio.wait([self._task], timeout=CLOSE_TIMEOUT_S)
        self._task.cancel()
        # Not the caller's exception: a TaskGroup would wrap it in an ExceptionGroup.
        await self._tg.__aexit__(None, None, None)

    # -- the background side -------------------------------------------------------------------

    def _client(self) -> aiomqtt.Client:
        return aiomqtt.Client(
            self.url.host,
            self.url.port,
            username=self._username,
            password=self._password,
            identifier=self.client_id,
            will=aiomqtt.Will(f"{self.base_topic}/status", encode(OFFLINE), qos=1, retain=True),
            tls_context=self._tls_context,
            timeout=PUBLISH_TIMEOUT_S,
            keepalive=10,
        )

    async def _run(self) -> None:
        """Connect, publish until the connection fails, wait, reconnect; until closing."""
        backoff_s = BACKOFF_MIN_S
        failures_in_row = 0
        while not self._closing.is_set():
            try:
                async with self._client() as client:
                    self.connected = True
                    self.counters.connects += 1
                    backoff_s, failures_in_row = BACKOFF_MIN_S, 0
                    log.info("MQTT connected to %s as %s", self.url.redacted(), self.client_id)
                    await self._session(client)
                    return  # closing, cleanly
            except aiomqtt.MqttError as exc:
                if self.connected:
                    self.counters.disconnects += 1
                    log.warning("MQTT connection to %s lost: %s", self.url.redacted(),
                                exc.__cause__ or exc)
                else:
                    self.counters.connect_failures += 1
                    failures_in_row += 1
                    level = logging.WARNING if failures_in_row == 1 else logging.DEBUG
                    log.log(level, "MQTT cannot connect to %s: %s (retrying)",
                            self.url.redacted(), exc)
            except Exception:  # a bug must not end publishing for good
                log.exception("MQTT publisher failed; restarting")
            finally:
                self.connected = False
            self._drain_headings()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._closing.wait(), backoff_s)
            backoff_s = min(2.0 * backoff_s, BACKOFF_MAX_S)

    async def _session(self, client: aiomqtt.Client) -> None:
        """Publish while connected; returns on closing, raises MqttError when disconnected."""
        self._pending = dict(self._latest)
        self._pending.setdefault(f"{self.base_topic}/status", encode(ONLINE))
        self._wake.set()
        try:
            async with asyncio.TaskGroup() as tg:
                # aiomqtt tells of a lost connection only to a pending call or to the message
                # iterator; we subscribe to nothing, so iterating ends exactly when the link drops.
                watcher = tg.create_task(self._watch(client))
                await self._publish_loop(client)
                watcher.cancel()
        except* aiomqtt.MqttError as group:
            raise group.exceptions[0] from None

    async def _watch(self, client: aiomqtt.Client) -> None:
        async for _ in client.messages:
            pass

    async def _publish_loop(self, client: aiomqtt.Client) -> None:
        while True:
            await self._wake.wait()
            self._wake.clear()
            while self._pending:
                topic, payload = next(iter(self._pending.items()))
                await client.publish(topic, payload, qos=1, retain=True)
                if self._pending.get(topic) is payload:  # not replaced meanwhile
                    del self._pending[topic]
                self.counters.retained_published += 1
            for _ in range(self._headings.qsize()):  # those queued now: a steady stream of
                # headings must not starve the retained status and calibration
                await client.publish(f"{self.base_topic}/heading", self._headings.get_nowait())
                self.counters.headings_published += 1
            if self._pending or not self._headings.empty():
                self._wake.set()
            if self._closing.is_set():
                status_topic = f"{self.base_topic}/status"
                await client.publish(status_topic, encode(OFFLINE), qos=1, retain=True)
                return

    def _drain_headings(self) -> None:
        while not self._headings.empty():
            self._headings.get_nowait()
            self.counters.headings_dropped += 1
