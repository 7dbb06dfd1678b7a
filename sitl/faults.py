"""Link faults between the simulated vehicle and its ground station, decided packet by packet.

What a lossy radio, a congested network or a flaky router does to MAVLink, as
:class:`~sitl.scenario.FaultConfig` states it (a scenario's ``[faults]`` table, or the
``companion sitl`` options):

- ``drop``: a packet is lost with this probability;
- ``reorder``: a packet not lost is held back with this probability and delivered after the
  next 1..``reorder_max`` packets offered (uniformly), or after :data:`MAX_HOLD_S` when no more
  come;
- ``duplicate``: a packet neither lost nor held is delivered twice with this probability;
- ``delay_ms`` + ``jitter_ms``: every packet is late by the fixed delay plus a uniform
  0..jitter; delivery stays in order (jitter alone never reorders: ``reorder`` does that);
- ``disconnect_every_s`` / ``disconnect_at_s`` for ``disconnect_for_s``: the vehicle's end goes
  away (TCP: clients closed, new connections refused; UDP: it neither sends nor hears).

:class:`PacketFaults` is one direction of one connection; :class:`Outages` the disconnect
schedule. Both are pure: time comes in as an argument (wall-clock seconds since the server
started, the network's clock rather than the vessel's), randomness from a seeded
``random.Random``. :class:`LinkFaults` holds what one served link needs: the outages, one
:class:`PacketFaults` per destination (each TCP client, the UDP peer) and one for what the
vehicle hears. The server (:mod:`sitl.server`) does the sockets.
"""

from __future__ import annotations

import math
import random
from collections import deque
from collections.abc import Hashable, Iterable
from dataclasses import dataclass
from typing import Generic, Self, TypeVar

from sitl.scenario import FaultConfig

__all__ = ["MAX_HOLD_S", "FaultCounts", "LinkFaults", "Outages", "PacketFaults"]
T = TypeVar("T")
MAX_HOLD_S = 1.0  # a held-back packet goes out at the latest this long after it was held


@dataclass
class FaultCounts:
    """What the faults did to the packets offered (mutable running counters)."""

    offered: int = 0
    dropped: int = 0
    duplicated: int = 0  # extra copies delivered
    held: int = 0  # packets held back (reordered)
    delivered: int = 0  # packets handed out by pop_due, copies included

    def __iadd__(self, other: FaultCounts) -> Self:
        for name in self.__dataclass_fields__:
            setattr(self, name, getattr(self, name) + getattr(other, name))
        return self


@dataclass(slots=True)
class _Held(Generic[T]):
    remaining: int  # packets still to pass it
    since_s: float
    packet: T


class PacketFaults(Generic[T]):
    """Drop, duplicate, hold back and delay the packets of one direction of one connection.

    ``push(packet, now_s)`` for every packet sent; ``pop_due(now_s)`` gives what is due by then,
    in delivery order. Packets are anything (bytes, decoded messages).
    """

    def __init__(self, config: FaultConfig, rng: random.Random) -> None:
        self.config = config
        self.counts = FaultCounts()
        self._rng = rng
        self._queue: deque[tuple[float, T]] = deque()  # (due_s, packet), due non-decreasing
        self._held: list[_Held[T]] = []
        self._last_due_s = -math.inf
        self._delay_s = config.delay_ms / 1e3
        self._jitter_s = config.jitter_ms / 1e3

    def __len__(self) -> int:
        """Packets waiting: queued or held back."""
        return len(self._queue) + len(self._held)

    def push(self, packet: T, now_s: float) -> None:
        c, rng = self.config, self._rng
        self.counts.offered += 1
        released = self._count_down()  # held packets this one passes last go out after it
        if c.drop and rng.random() < c.drop:
            self.counts.dropped += 1
        elif c.reorder and rng.random() < c.reorder:
            self.counts.held += 1
            self._held.append(_Held(rng.randint(1, c.reorder_max), now_s, packet))
        else:
            self._schedule(packet, now_s)
            if c.duplicate and rng.random() < c.duplicate:
                self.counts.duplicated += 1
                self._schedule(packet, now_s)
        for p in released:
            self._schedule(p, now_s)

    def pop_due(self, now_s: float) -> list[T]:
        if any(now_s - h.since_s >= MAX_HOLD_S for h in self._held):
            for h in self._held:
                if now_s - h.since_s >= MAX_HOLD_S:
                    self._schedule(h.packet, now_s)
            self._held = [h for h in self._held if now_s - h.since_s < MAX_HOLD_S]
        out = []
        while self._queue and self._queue[0][0] <= now_s:
            out.append(self._queue.popleft()[1])
        self.counts.delivered += len(out)
        return out

    def clear(self) -> None:
        """The connection is gone: what was in flight is lost."""
        self._queue.clear()
        self._held.clear()

    def _count_down(self) -> list[T]:
        released = []
        for h in self._held:
            h.remaining -= 1
            if h.remaining <= 0:
                released.append(h.packet)
        if released:
            self._held = [h for h in self._held if h.remaining > 0]
        return released

    def _schedule(self, packet: T, now_s: float) -> None:
        due = now_s + self._delay_s
        if self._jitter_s:
            due += self._rng.uniform(0.0, self._jitter_s)
        self._last_due_s = due = max(due, self._last_due_s)
        self._queue.append((due, packet))


class Outages:
    """When the vehicle's end of the link is down: every ``disconnect_every_s`` (the first at
    that time), at each of ``disconnect_at_s``, and whenever :meth:`add` says, each lasting
    ``disconnect_for_s`` (or the duration given)."""

    def __init__(self, config: FaultConfig) -> None:
        self.config = config
        self._windows = sorted((t, t + config.disconnect_for_s) for t in config.disconnect_at_s)

    def add(self, start_s: float, for_s: float) -> None:
        self._windows.append((start_s, start_s + for_s))
        self._windows.sort()

    def down(self, now_s: float) -> bool:
        c = self.config
        self._windows = [w for w in self._windows if w[1] > now_s]  # the past is forgotten
        if self._windows and self._windows[0][0] <= now_s:
            return True
        every = c.disconnect_every_s
        return bool(every > 0 and now_s >= every and now_s % every < c.disconnect_for_s)


class LinkFaults:
    """The faults of one served link: outages, one :class:`PacketFaults` per destination and
    one for what the vehicle hears (when ``config.incoming``). Seeded: the same seed and the
    same traffic give the same faults."""

    def __init__(self, config: FaultConfig, seed: int = 0) -> None:
        self.config = config
        self.outages = Outages(config)
        self.seed = seed
        self._packets = bool(config.drop or config.duplicate or config.reorder
                             or config.delay_ms or config.jitter_ms)
        self._out: dict[Hashable, PacketFaults[bytes]] = {}
        self._in: PacketFaults[object] | None = None
        self._gone = FaultCounts()  # counts of destinations forgotten
        self._connections = 0

    def down(self, now_s: float) -> bool:
        return self.outages.down(now_s)

    def send(self, dest: Hashable, packets: Iterable[bytes], now_s: float) -> list[bytes]:
        """Offer ``packets`` to ``dest``; what goes out now (the rest comes from :meth:`due`)."""
        if not self._packets:
            return list(packets)
        faults = self._out.get(dest)
        if faults is None:
            self._connections += 1
            faults = self._out[dest] = PacketFaults(self.config, random.Random(
                f"{self.seed}:out:{self._connections}"))
        for p in packets:
            faults.push(p, now_s)
        return faults.pop_due(now_s)

    def due(self, dest: Hashable, now_s: float) -> list[bytes]:
        faults = self._out.get(dest)
        return faults.pop_due(now_s) if faults is not None else []

    def forget(self, dest: Hashable) -> None:
        """``dest`` went away (closed, or an outage): its packets in flight are lost."""
        faults = self._out.pop(dest, None)
        if faults is not None:
            faults.clear()
            self._gone += faults.counts

    def hear(self, messages: Iterable[T], now_s: float) -> list[T]:
        """What the vehicle hears of ``messages`` now (delayed ones come from :meth:`heard`)."""
        if not (self._packets and self.config.incoming):
            return list(messages)
        if self._in is None:
            self._in = PacketFaults(self.config, random.Random(f"{self.seed}:in"))
        for m in messages:
            self._in.push(m, now_s)
        return self.heard(now_s)  # type: ignore[return-value]

    def heard(self, now_s: float) -> list[object]:
        return self._in.pop_due(now_s) if self._in is not None else []

    def counts(self, dest: Hashable | None = None) -> FaultCounts:
        """Counters of one destination, or of everything sent (destinations gone included)."""
        if dest is not None:
            f = self._out.get(dest)
            return FaultCounts(**vars(f.counts)) if f is not None else FaultCounts()
        total = FaultCounts(**vars(self._gone))
        for f in self._out.values():
            total += f.counts
        return total

    @property
    def heard_counts(self) -> FaultCounts:
        return FaultCounts(**vars(self._in.counts)) if self._in is not None else FaultCounts()
