"""When the live companion solves again: when the new samples carry new information. Pure.

A solve of full reservoirs costs some 0.5-0.6 s of CPU on this machine (benchmarks/load.py; it
was 0.12 s when this schedule was written, before the error model grew); solving every few
seconds whatever came made it the live loop's largest cost, and at sea, on a steady course,
nothing changes between two solves. :class:`SolveSchedule` says a solve is due when:

- ``first``: no solve yet, and a compass has the samples a fit needs;
- ``parameters``: the vehicle's parameters changed (a push, a reboot): :meth:`invalidate`;
- ``new attitudes``: the reservoirs filled attitude cells (15° of heading × 2° of roll × 1° of
  pitch, :func:`companion.samples.spread_keep`'s cells) that were empty at the last solve — at
  least ``new_cells_fraction`` of those filled then, and at least one;
- ``refresh``: ``refresh_s`` of the vehicle's time since the last solve, samples added since
  (the lag, the local field and the noise estimates follow a slow drift);

and never sooner than ``min_period_s`` (wall clock) after the last one, nor sooner than the
last solve's CPU time over ``max_duty`` of the vehicle's time (solves take at most that share
of a core per second: 1 %, a solve of 1.5 s at most every 150 s). Once the reservoirs are
full (``FULL`` of their capacity: at sea, new samples only replace kept ones), a refresh can
also be made to wait until the samples added since the last solve have earned its CPU at
``max_cost_per_sample_s`` each (10 µs: a refresh of 0.5-0.6 s of CPU at most every 9-10 min
at 50 Hz with two compasses, some 6 µs per message received; at 400 Hz ``refresh_s`` is the
longer wait): at sea, where new attitude cells are rare, that bounds the refreshes' CPU per
message at any stream rate. While the reservoirs fill (the first minutes: every solve sees
much more than the last) only ``max_duty`` bounds the refreshes.
Times are arguments.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from companion.samples import SampleReservoir


FULL = 0.9  # of a reservoir's capacity: it only replaces samples from then on


@dataclass
class SolveSchedule:
    min_period_s: float = 5.0  # wall clock, between the starts of two solves
    refresh_s: float = 300.0  # the vehicle's time
    new_cells_fraction: float = 0.10
    max_duty: float = 0.01
    max_cost_per_sample_s: float = 10e-6  # reservoirs full: a refresh's CPU per sample since
    last_cost_s: float = 0.0  # CPU time of the last solve (:meth:`cost`)
    min_samples: int = 200
    _last_wall_s: float = -math.inf
    _last_data_s: float = -math.inf
    _cells: int = 0
    _added: int = 0
    _invalid: bool = True
    reasons: dict[str, int] = field(default_factory=dict)  # solves started, by reason

    def due(self, wall_s: float, data_s: float,
            reservoirs: Mapping[int, SampleReservoir]) -> str | None:
        """Why a solve is due now (see the module doc), else None."""
        if wall_s - self._last_wall_s < self.min_period_s:
            return None
        if data_s - self._last_data_s < self.last_cost_s / self.max_duty:
            return None  # (the vehicle's time: CPU per message bounded, at any replay speed)
        if not any(len(r) >= self.min_samples for r in reservoirs.values()):
            return None
        if self._last_wall_s == -math.inf:
            return "first"
        if self._invalid:
            return "parameters"
        cells = sum(r.cells_seen for r in reservoirs.values())
        if cells - self._cells >= max(1, math.ceil(self.new_cells_fraction * self._cells)):
            return "new attitudes"
        added = sum(r.added for r in reservoirs.values())
        full = all(len(r) >= FULL * r.capacity for r in reservoirs.values()
                   if len(r) >= self.min_samples)
        if full and self.max_cost_per_sample_s > 0 \
                and added - self._added < self.last_cost_s / self.max_cost_per_sample_s:
            return None  # a refresh not yet earned by the samples since the last solve
        if data_s - self._last_data_s >= self.refresh_s and added > self._added:
            return "refresh"
        return None

    def started(self, wall_s: float, data_s: float, reservoirs: Mapping[int, SampleReservoir],
                reason: str) -> None:
        """A solve starts on what the reservoirs hold now."""
        self._last_wall_s, self._last_data_s = wall_s, data_s
        self._cells = sum(r.cells_seen for r in reservoirs.values())
        self._added = sum(r.added for r in reservoirs.values())
        self._invalid = False
        self.reasons[reason] = self.reasons.get(reason, 0) + 1

    def cost(self, cpu_s: float) -> None:
        """The CPU time the solve just finished took."""
        self.last_cost_s = cpu_s

    def invalidate(self) -> None:
        """The parameters changed: solve again at the next chance."""
        self._invalid = True
