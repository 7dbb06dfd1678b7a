"""The companion's web page: served live beside the autopilot, or written as one report file.

Live (``companion run --http HOST:PORT``): an output beside MQTT and NMEA, fed by the service
the same way (:meth:`WebOutput.status` on every change of state, :meth:`WebOutput.calibration`
after every solve) and reading the link's counters, the collector's samples and its headings
itself (each ``live`` document takes the headings at the latest samples under the calibration
in use then, so a heading, its predicted error and the state always agree). An aiohttp server
on the event loop:

=========================  =======================================================================
``GET /``                  the page (``page.html``: HTML, CSS, JS and SVG inline; nothing fetched
                           from elsewhere, and its Content-Security-Policy forbids it)
``GET /events``            server-sent events: ``live`` (state, history, link health, reference,
                           headings, push readiness; at most every ``tick_s``, only when it
                           changed), ``calibration`` (after each solve: :mod:`views`),
                           ``coverage`` (before the first calibration)
``GET /api/state``         the latest ``live`` document (for scripts, not polled by the page)
``POST /api/push``         ``{"token": ..., "confirm": true}``: push the calibration's parameters
                           (companion.push: backup, verify, roll back). 403 on a wrong token;
                           409 while the vehicle is armed, without a calibration that is ok, from
                           a circular reference, with nothing to write (every compass kept or
                           above the push limit: the service's selection), or while another
                           push runs (a solve running is waited for)
=========================  =======================================================================

Nothing is computed while no browser is connected; with one, a ``live`` document costs a
fraction of a millisecond per tick and a calibration view is built once per solve, in a thread.

Report (``companion report DIR``, and ``companion replay`` beside its other files): the same
page, its data inline, no events: ``report.html`` opens from the disk with no network.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import functools
import json
import logging
import math
import secrets
import time
from collections import deque
from collections.abc import Awaitable, Callable
from importlib import resources
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import numpy as np
from aiohttp import web

from companion.live import MAG_MESSAGES, Collector, State
from companion.outputs import views
from companion.outputs.mqtt import encode

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
HISTORY = 50  # state changes kept for the page
RATE_WINDOW_S = 2.0  # stream rates over at least this long
CLIENT_QUEUE = 16  # events per browser; a slow one loses the oldest
# a push from the page waits for a solve in progress to end (at most SOLVE_WAIT_S)
PUSHABLE_STATES = (State.READY, State.SOLVING, State.VERIFIED, State.ROLLED_BACK)
SOLVE_WAIT_S = 30.0
CSP_LIVE = ("default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; "
            "img-src data:; connect-src 'self'")
CSP_REPORT = ("default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; "
              "img-src data:")


def parse_bind(text: str) -> tuple[str, int]:
    """``HOST:PORT``, ``[IPv6]:PORT`` or just ``PORT`` (then on 127.0.0.1 only)."""
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = "", text
    host = host.strip("[]") or DEFAULT_HOST
    try:
        number = int(port)
    except ValueError:
        raise ValueError(f"--http {text!r}: expected HOST:PORT or PORT") from None
    if not 0 <= number <= 65535:
        raise ValueError(f"--http {text!r}: port {number} out of range")
    return host, number


@functools.cache
def _template() -> str:
    return resources.files("companion.outputs").joinpath("page.html").read_text("utf-8")


def page_html(data: dict[str, Any], csp: str) -> str:
    """The page with ``data`` inline (JSON; ``</`` escaped so it cannot end the script)."""
    template = _template()
    payload = encode(data).decode().replace("</", "<\\/")
    head = f'<meta http-equiv="Content-Security-Policy" content="{csp}">\n<title>'
    return template.replace("<title>", head, 1).replace("/*COMPANION_DATA*/", payload, 1)


# --- the report of a replay ------------------------------------------------------------------

def _input_rows(doc: dict[str, Any]) -> list[tuple[str, Any]]:
    rows: list[tuple[str, Any]] = [("parameters from", doc.get("params_source", "—"))]
    for c in doc["compasses"]:
        f = c["fit"]
        rows.append((f"compass {c['index']}: samples used", f["samples_used"]))
        rows += [(f"compass {c['index']}: left out, {k.replace('_', ' ')}", n)
                 for k, n in f["samples_rejected"].items() if n]
    return rows


def report_data(doc: dict[str, Any], series: dict[int, views.Series]) -> dict[str, Any]:
    return {"mode": "report", "calibration": views.calibration_view(
        doc, series, doc.get("current_params")), "input": _input_rows(doc),
        "written": "written " + dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")}


def write_report_page(out_dir: Path, series: dict[int, views.Series] | None = None) -> Path:
    """``out_dir/report.html`` from its calibration.json and (unless ``series`` is given, as a
    replay does from memory) heading.csv. Raises OSError/ValueError with the file named."""
    from companion import ardupilot

    json_path = out_dir / "calibration.json"
    try:
        doc = json.loads(json_path.read_text("utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"{json_path}: no calibration.json there (run companion "
                                "replay first)") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{json_path}: not JSON ({exc})") from None
    if not isinstance(doc, dict) or "compasses" not in doc:
        raise ValueError(f"{json_path}: not a companion calibration")
    if series is None:
        csv = out_dir / "heading.csv"
        series = views.series_from_csv(csv) if csv.exists() else {}
    path = out_dir / "report.html"
    ardupilot.atomic_write_text(path, page_html(report_data(doc, series), CSP_REPORT))
    return path


# --- live ------------------------------------------------------------------------------------

class WebOutput:
    """The live page (see the module docstring). ``push`` is called with the calibration when
    a push from the page is allowed; it returns once the push ended (the state says how).
    ``selection`` says what that push would write of a calibration and why the rest is left
    (the service's :meth:`~companion.service.Service.push_set`); without one, every parameter
    of the calibration counts."""

    def __init__(self, bind: str, *, token: str, endpoint: str, collector: Collector, link: Any,
                 push: Callable[[Any], Awaitable[None]],
                 selection: Callable[[Any], tuple[dict[str, float], list[str]]] | None = None,
                 tick_s: float = 0.5) -> None:
        self.host, self.port = parse_bind(bind)
        self._token = token
        self.endpoint = endpoint
        self.collector = collector
        self.link = link
        self._push = push
        self._selection = selection
        self.tick_s = tick_s
        self.history: deque[dict[str, Any]] = deque(maxlen=HISTORY)
        self.history.append({"time": time.time(), "state": collector.state.value, "why": ""})
        self.push_status: str | None = None
        self._clients: set[asyncio.Queue[bytes | None]] = set()
        self._events: dict[str, bytes] = {}  # kind -> latest event, for a browser that joins
        self._cal: Any = None
        self._cal_key: tuple[int, int] | None = None  # (calibration, params) the view is of
        self._coverage_at = -math.inf
        self._rates: dict[str, float] = {}
        self._counted: tuple[float, dict[str, int]] = (time.monotonic(), {})
        self._pushing = False
        self._runner: web.AppRunner | None = None
        self._task: asyncio.Task[None] | None = None
        self.url = ""

    # -- fed by the service (never blocks) -----------------------------------------------------

    def status(self, state: str, why: str = "") -> None:
        self.history.append({"time": time.time(), "state": state, "why": why})

    def calibration(self, cal: Any) -> None:
        self._cal = cal

    # -- what the page shows -------------------------------------------------------------------

    def _stream_rates(self) -> dict[str, float]:
        now = time.monotonic()
        t0, before = self._counted
        if now - t0 >= RATE_WINDOW_S or not before:
            counts = self.link.messages_by_type
            if before:
                self._rates = {k: (n - before.get(k, 0)) / (now - t0)
                               for k, n in sorted(counts.items())}
            self._counted = (now, counts)
        return self._rates

    def _push_set(self, cal: Any) -> tuple[dict[str, float], list[str]]:
        if self._selection is not None:
            return self._selection(cal)
        return {k: v for r in cal.compasses for k, v in r.solution.params.items()}, []

    def push_allowed(self) -> tuple[bool, str, int]:
        """Whether a push from the page may go now, why not (or what it leaves), and how many
        parameters it would write."""
        c, cal = self.collector, self.collector.calibration
        if self._pushing or c.state == State.PUSHING:
            return False, "a push is in progress", 0
        if cal is None or cal.status != "ok":
            return False, "no calibration good enough to push yet", 0
        if cal.reference.circular:
            return False, "the reference heading is the compass's own (circular): not pushed", 0
        wanted, left = self._push_set(cal)
        if not wanted:
            return False, "nothing to push: " + "; ".join(left), 0
        if self.link.armed is not False:
            return False, ("the vehicle is armed: read-only" if self.link.armed
                           else "no heartbeat from the vehicle yet"), len(wanted)
        if c.state not in PUSHABLE_STATES:
            return False, f"not while {c.state.value}", len(wanted)
        return True, "; ".join(f"the push leaves {why}" for why in left), len(wanted)

    def live(self) -> dict[str, Any]:
        c, link = self.collector, self.link
        cal = c.calibration
        results = {r.index: r for r in cal.compasses} if cal is not None else {}
        rows = []
        headings = {i: h for i in MAG_MESSAGES.values() if (h := c.heading(i)) is not None}
        for index in sorted(set(c.reservoirs) | set(headings) | set(c.unusable)):
            h, r = headings.get(index), results.get(index)
            if index in c.unusable:
                status, reason = "left out", ", ".join(c.unusable[index]) + " not read"
            elif r is None:
                status, reason = "collecting", f"solving from {c.min_samples} samples"
            elif r.status == "ok":
                predicted = r.observability.predicted_heading_error_deg
                status, reason = "ok", (f"predicted {predicted:.3f}° "
                                        f"≤ {c.settings.max_predicted_error_deg:g}°")
            else:
                status, reason = r.status, "; ".join(r.observability.missing_motion)
            res = c.reservoirs.get(index)
            rows.append({"index": index, "samples": len(res) if res is not None else 0,
                         "status": status, "reason": reason,
                         "heading_mag_deg": h.heading_mag_deg if h else None,
                         "heading_true_deg": h.heading_true_deg if h else None,
                         "predicted_error_deg": h.predicted_error_deg if h else None,
                         "calibrated": h.calibrated if h else False})
        s = link.stats
        allowed, why, count = self.push_allowed()
        ref = c.reference
        return {
            "mode": "live", "time": time.time(), "endpoint": self.endpoint,
            "state": c.state.value, "why": self.history[-1]["why"] if self.history else "",
            "history": list(self.history), "solves": c.solves, "armed": link.armed,
            "connected": link.connected, "heartbeat_age_s": link.heartbeat_age_s,
            "vehicle": list(link.vehicle) if link.vehicle else None,
            "link": {"messages_received": s.messages_received, "packets_lost": s.packets_lost,
                     "reconnects": s.reconnects, "crc_errors": s.crc_errors,
                     "bad_data": s.bad_data, "dropped": s.dropped,
                     "rates_hz": self._stream_rates()},
            "reference": None if ref is None else {"yaw_source": ref.yaw_source,
                                                   "circular": ref.circular, "reason": ref.reason},
            "compasses": rows,
            "push": {"allowed": allowed, "why": why, "status": self.push_status,
                     "count": count},
        }

    def _calibration_event(self, cal: Any, params: dict[str, float]) -> bytes:
        """Built in a thread: calibration.json's figures, plots and coverage."""
        from companion.outputs.report import calibration_json

        doc = calibration_json(cal, f"live {self.endpoint}")
        return _event("calibration", views.calibration_view(doc, views.series_of(cal), params))

    @staticmethod
    def _coverage_event(samples: dict[int, Any]) -> bytes:
        series = {i: views.Series(np.zeros(len(s.t_s)), np.degrees(s.yaw_rad),
                                  np.degrees(s.roll_rad), np.degrees(s.pitch_rad),
                                  np.zeros(0), np.zeros(0)) for i, s in samples.items()}
        return _event("coverage", views.coverage_view(series))

    async def _refresh(self) -> None:
        """Bring the events up to date; only called while a browser is connected."""
        c = self.collector
        if self._cal is not None and self._cal_key != (id(self._cal), id(c.params)):
            self._cal_key = (id(self._cal), id(c.params))
            self._events["calibration"] = await asyncio.to_thread(
                self._calibration_event, self._cal, dict(c.params))
            self._broadcast(self._events["calibration"])
        elif self._cal is None and time.monotonic() - self._coverage_at > 5.0:
            self._coverage_at = time.monotonic()
            samples = {i: s for i, r in c.reservoirs.items() if (s := r.samples(np.eye(3)))}
            if samples:
                self._events["coverage"] = await asyncio.to_thread(self._coverage_event, samples)
                self._broadcast(self._events["coverage"])
        live = _event("live", self.live())
        if live != self._events.get("live"):
            self._events["live"] = live
            self._broadcast(live)

    def _broadcast(self, event: bytes) -> None:
        for q in self._clients:
            if q.full():
                q.get_nowait()
            q.put_nowait(event)

    async def _ticker(self) -> None:
        while True:
            await asyncio.sleep(self.tick_s)
            if self._clients:
                try:
                    await self._refresh()
                except Exception:  # a bug in a view must not stop the page, nor the service
                    log.exception("web page update failed")

    # -- HTTP ----------------------------------------------------------------------------------

    async def _page(self, request: web.Request) -> web.Response:
        return web.Response(text=page_html({"mode": "live"}, CSP_LIVE), content_type="text/html",
                            headers={"Content-Security-Policy": CSP_LIVE,
                                     "Cache-Control": "no-store"})

    async def _state(self, request: web.Request) -> web.Response:
        return web.Response(body=encode(self.live()), content_type="application/json")

    async def _stream(self, request: web.Request) -> web.StreamResponse:
        resp = web.StreamResponse(headers={"Content-Type": "text/event-stream",
                                           "Cache-Control": "no-store"})
        await resp.prepare(request)
        q: asyncio.Queue[bytes | None] = asyncio.Queue(CLIENT_QUEUE)
        self._clients.add(q)
        try:
            for kind in ("coverage", "calibration"):
                if kind in self._events:
                    q.put_nowait(self._events[kind])
            self._events.pop("live", None)  # sent afresh to everyone, the new one included
            await self._refresh()
            while (event := await q.get()) is not None:
                if event is not self._events["live"] or q.empty():  # skip stale live documents
                    await resp.write(event)
        except (ConnectionResetError, asyncio.CancelledError):
            pass
        finally:
            self._clients.discard(q)
        return resp

    async def _push_request(self, request: web.Request) -> web.Response:
        try:
            body = await request.json()
            token = str(body.get("token", ""))
        except (ValueError, AttributeError):
            return _answer(400, "refused", "expected JSON {\"token\": ..., \"confirm\": true}")
        if not secrets.compare_digest(token.encode(), self._token.encode()):
            await asyncio.sleep(0.5)  # a guesser waits
            log.warning("push from %s refused: wrong token", request.remote)
            return _answer(403, "refused", "wrong token")
        if body.get("confirm") is not True:
            return _answer(400, "refused", "not confirmed")
        allowed, why, _ = self.push_allowed()
        if allowed and self.collector.state == State.SOLVING:  # the solve ends first
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(SOLVE_WAIT_S):
                    while self.collector.state == State.SOLVING:
                        await asyncio.sleep(0.05)
            allowed, why, _ = self.push_allowed()
            if allowed and self.collector.state == State.SOLVING:
                allowed, why = False, "a solve is still running: try again"
        if not allowed:
            return _answer(409, "refused", why)
        self._pushing = True
        cal = self.collector.calibration
        try:
            log.info("push requested from the page by %s", request.remote)
            await self._push(cal)
        finally:
            self._pushing = False
        state, why = self.collector.state, self.history[-1]["why"]
        self.push_status = state.value
        if state == State.VERIFIED:
            return _answer(200, "verified", why or "parameters written and read back")
        return _answer(502, "failed", f"{state.value}: {why}")

    # -- lifetime ------------------------------------------------------------------------------

    async def __aenter__(self) -> Self:
        app = web.Application()
        app.add_routes([web.get("/", self._page), web.get("/events", self._stream),
                        web.get("/api/state", self._state),
                        web.post("/api/push", self._push_request)])
        self._runner = web.AppRunner(app, access_log=None, shutdown_timeout=1.0)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port)
        try:
            await site.start()
        except OSError as exc:
            await self._runner.cleanup()
            raise ValueError(f"--http {self.host}:{self.port}: cannot serve the page there "
                             f"({exc.strerror or exc})") from None
        host, port = self._runner.addresses[0][:2]
        self.port = port
        self.url = f"http://{f'[{host}]' if ':' in host else host}:{port}/"
        self._task = asyncio.create_task(self._ticker(), name="web-ticker")
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None,
                        exc: BaseException | None, tb: TracebackType | None) -> None:
        assert self._runner is not None and self._task is not None
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task
        for q in self._clients:  # let every event stream end
            with contextlib.suppress(asyncio.QueueEmpty):
                while q.full():
                    q.get_nowait()
            q.put_nowait(None)
        await self._runner.cleanup()


def _event(kind: str, doc: dict[str, Any]) -> bytes:
    return b"event: " + kind.encode() + b"\ndata: " + encode(doc) + b"\n\n"


def _answer(status: int, outcome: str, message: str) -> web.Response:
    return web.Response(status=status, body=encode({"outcome": outcome, "message": message}),
                        content_type="application/json")


def new_token() -> str:
    return secrets.token_urlsafe(12)
