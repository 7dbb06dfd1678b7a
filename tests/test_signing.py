"""MAVLink 2 signing: the key and timestamp, the link, the simulator, the command lines, secrecy.

Real MAVLink bytes over real sockets: the project's simulator (a BackgroundServer on its own
thread) or a small TCP server sending hand-made frames, and a :class:`MavlinkLink` in the
test's loop. Signatures are checked here with hashlib, independently of pymavlink.
"""

from __future__ import annotations

import asyncio
import dataclasses
import hashlib
import itertools
import logging
import struct
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from test_link import FAST, RAW_IMU, RecordingSimulator, raw_imu_rate_hz, run, until

from companion.link import LinkTimeout, MavlinkLink, ParamClient, mavlink
from companion.link.signing import (
    ENV_VAR,
    SIGNING_EPOCH_UNIX_S,
    frame_is_signed,
    key_from_passphrase,
    new_signing,
    signing_key_from,
    signing_timestamp,
)
from sitl.scenario import load_scenario
from sitl.server import BackgroundServer

PASSPHRASE = "Fisherman's-Friend 42"
KEY = hashlib.sha256(PASSPHRASE.encode()).digest()
OTHER_KEY = hashlib.sha256(b"not the vehicle's").digest()
SPEEDUP = 20.0
TICKS_PER_S = 100_000  # signing timestamps count 10 µs
UNKNOWN_ID = 60000  # a message id no dialect here knows


# ---- helpers ---------------------------------------------------------------------------------

def secrets_in(text: str | bytes) -> list[str]:
    """Which forms of the secret appear in ``text`` (none should)."""
    data = text.encode("utf-8", "replace") if isinstance(text, str) else bytes(text)
    forms = {"passphrase": PASSPHRASE.encode(), "key bytes": KEY, "key hex": KEY.hex().encode(),
             "key repr": repr(KEY).encode(), "key HEX": KEY.hex().upper().encode()}
    return [name for name, form in forms.items() if form in data]


def signature_fields(frame: bytes) -> tuple[int, int, bytes]:
    """(link id, timestamp, signature) of a signed MAVLink 2 frame."""
    block = frame[-13:]
    return block[0], int.from_bytes(block[1:7], "little"), block[7:]


def signature_valid(frame: bytes, key: bytes) -> bool:
    """The MAVLink 2 signature, recomputed: SHA-256(key ‖ frame up to the signature)[:6]."""
    return hashlib.sha256(key + frame[:-6]).digest()[:6] == frame[-6:]


def sim_with(key: bytes | None) -> RecordingSimulator:
    return RecordingSimulator(load_scenario("calm_turn"), seed=3, signing_key=key)


@contextmanager
def served(key: bytes | None) -> Iterator[BackgroundServer]:
    with BackgroundServer(sim_with(key), listen="tcp:127.0.0.1:0", speedup=SPEEDUP) as srv:
        yield srv


class Packer:
    """A sender of hand-made frames: system 1 / component 1, signed with ``key`` (or not)."""

    def __init__(self, key: bytes | None, *, unix_s: float | None = None) -> None:
        self.mav = mavlink.MAVLink(None, 1, 1)
        if key is not None:
            self.mav.signing = new_signing(key, unix_s=unix_s)

    def pack(self, msg: Any, force_mavlink1: bool = False) -> bytes:
        frame = bytes(msg.pack(self.mav, force_mavlink1=force_mavlink1))
        self.mav.seq = (self.mav.seq + 1) % 256
        return frame

    def heartbeat(self) -> bytes:
        return self.pack(self.mav.heartbeat_encode(
            mavlink.MAV_TYPE_SURFACE_BOAT, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 3))


def unknown_frame(payload: bytes, *, key: bytes | None, seq: int = 0) -> bytes:
    """A MAVLink 2 frame of a message id nobody knows (pymavlink does not check it itself)."""
    head = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 1 if key else 0, 0, seq, 1, 1,
                       UNKNOWN_ID & 0xFFFF, UNKNOWN_ID >> 16)
    frame = head + payload
    frame += struct.pack("<H", mavlink.x25crc(frame[1:]).crc)
    if key is not None:
        frame += struct.pack("<BQ", 0, signing_timestamp(time.time()) + 7)[:7]
        frame += hashlib.sha256(key + frame).digest()[:6]
    return frame


async def serve_bytes(pieces: list[bytes], chunk: int = 7) -> tuple[asyncio.Server, int]:
    """A TCP 'vehicle' that sends each piece in writes of ``chunk`` bytes (frames are split
    across reads; a piece shorter than ``chunk`` arrives whole)."""
    async def client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        for data in pieces:
            for i in range(0, len(data), chunk):
                writer.write(data[i:i + chunk])
                await writer.drain()
        await reader.read()  # keep the connection until the link leaves
        writer.close()
    server = await asyncio.start_server(client, "127.0.0.1", 0)
    return server, server.sockets[0].getsockname()[1]


# ---- key and timestamp ------------------------------------------------------------------------

@pytest.mark.parametrize("passphrase", ["abc", PASSPHRASE, "ünï ©ödé", "x" * 200])
def test_key_is_sha256_of_the_passphrase(passphrase: str) -> None:
    key = key_from_passphrase(passphrase)
    assert key == hashlib.sha256(passphrase.encode()).digest() and len(key) == 32


def test_key_known_value_and_empty_passphrase() -> None:
    # FIPS 180-2 test vector: what MAVProxy's "signing setup abc" puts on the vehicle
    assert key_from_passphrase("abc").hex() == \
        "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
    with pytest.raises(ValueError, match="empty"):
        key_from_passphrase("")
    with pytest.raises(ValueError, match="32 bytes"):
        new_signing(b"short")


@pytest.mark.parametrize("unix_s, ticks", [
    (SIGNING_EPOCH_UNIX_S, 0),                        # 2015-01-01T00:00:00Z
    (SIGNING_EPOCH_UNIX_S + 1.0, 100_000),            # 10 µs units
    (SIGNING_EPOCH_UNIX_S + 0.00001, 1),
    (1_767_225_600, 34_715_520_000_000),              # 2026-01-01T00:00:00Z
    (0.0, 0),                                         # a clock before 2015 never goes negative
])
def test_signing_timestamp_units_and_epoch(unix_s: float, ticks: int) -> None:
    assert signing_timestamp(unix_s) == ticks


def test_key_from_option_or_environment() -> None:
    assert signing_key_from(PASSPHRASE, {}) == KEY
    assert signing_key_from(None, {ENV_VAR: PASSPHRASE}) == KEY
    assert signing_key_from("other", {ENV_VAR: PASSPHRASE}) == key_from_passphrase("other")
    assert signing_key_from(None, {}) is None
    assert signing_key_from(None, {ENV_VAR: ""}) is None  # an empty variable is no key
    with pytest.raises(ValueError, match="empty"):
        signing_key_from("", {})


# ---- the link, byte by byte ------------------------------------------------------------------

def test_link_drops_unsigned_forged_and_replayed_frames_and_parses_on() -> None:
    """Every kind of bad frame in one TCP stream, cut into 7-byte reads: only the genuine ones
    come out, each bad one is counted once, and a forged far-future timestamp does not lock
    the vehicle's stream out (pymavlink's own check would have)."""
    good, unsigned, forger = Packer(KEY), Packer(None), Packer(OTHER_KEY)
    first = good.heartbeat()
    future = Packer(OTHER_KEY, unix_s=time.time() + 10 * 365 * 86400).heartbeat()
    pieces = [
        first,
        unsigned.heartbeat(),                                   # unsigned MAVLink 2
        b"\x00\x01junk",                                        # not MAVLink at all
        forger.heartbeat(),                                     # signed with another key
        first,                                                  # replayed
        unsigned.pack(unsigned.mav.heartbeat_encode(11, 3, 0, 0, 3),  # MAVLink 1: no
                      force_mavlink1=True),                           # signature possible
        future,                                                 # forged, far-future stamp
        unknown_frame(b"\x01\x02\x03", key=None),               # unknown id, unsigned
        unknown_frame(b"\x01\x02\x03", key=OTHER_KEY, seq=1),   # unknown id, wrong key
        good.pack(good.mav.param_value_encode(b"COMPASS_OFS_X", 12.5,
                                              mavlink.MAV_PARAM_TYPE_REAL32, 1, 0)),
        unknown_frame(b"\x04\x05", key=KEY, seq=2),             # unknown id, signed rightly
    ]
    stream = b"".join(pieces)
    assert frame_is_signed(first) and not frame_is_signed(unsigned.heartbeat())

    async def main() -> tuple[list[Any], Any]:
        server, port = await serve_bytes(pieces)
        async with server, MavlinkLink(f"tcp:127.0.0.1:{port}", signing_key=KEY,
                                       **FAST) as link:
            assert await link.wait_vehicle(3.0) == (1, 1)
            await until(lambda: link.stats.bytes_received >= len(stream), 3.0, "all bytes")
            await until(lambda: len(link.messages) >= 3, 1.0, "the genuine messages")
            got = []
            while (m := link.messages.get_nowait()) is not None:
                got.append(m)
            return got, link.stats

    got, stats = run(main())
    assert [m.get_type() for m in got] == ["HEARTBEAT", "PARAM_VALUE", f"UNKNOWN_{UNKNOWN_ID}"]
    assert got[1].param_value == 12.5
    assert stats.unsigned_rejected == 3  # v2 unsigned, v1, unknown unsigned
    assert stats.bad_signature == 4  # other key, replay, far future, unknown with other key
    assert stats.bad_data == 1 and stats.crc_errors == 0
    assert stats.messages_received == 3


def test_outgoing_frames_follow_the_signing_spec() -> None:
    """What the link sends: the signed flag, link id, a timestamp at the wall clock (10 µs since
    2015) growing with every frame, and SHA-256(key ‖ frame)[:6] as the signature."""
    async def main() -> list[bytes]:
        frames: list[bytes] = []
        received = asyncio.Event()

        async def client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            buf = b""
            while len(buf) < 3 * 60 and (data := await reader.read(4096)):
                buf += data
            frames.append(buf)
            received.set()
            writer.close()
        server = await asyncio.start_server(client, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        async with server, MavlinkLink(f"tcp:127.0.0.1:{port}", signing_key=KEY,
                                       signing_link_id=7, heartbeat_period_s=0.05) as link:
            await link.wait_connected(2.0)
            for _ in range(3):
                link.send_nowait(link.mav.statustext_encode(6, b"hello"))
            await asyncio.wait_for(received.wait(), 3.0)
        return frames

    from test_link import split_frames

    data = bytearray(run(main())[0])
    frames = split_frames(data)
    assert len(frames) >= 3
    now = signing_timestamp(time.time())
    stamps = []
    for frame in frames:
        assert frame_is_signed(frame) and signature_valid(frame, KEY)
        assert not signature_valid(frame, OTHER_KEY)
        link_id, stamp, _ = signature_fields(frame)
        assert link_id == 7
        assert abs(stamp - now) < 5 * TICKS_PER_S  # the wall clock, not 1970 or 2015
        stamps.append(stamp)
    assert all(b > a for a, b in itertools.pairwise(stamps))  # strictly increasing


# ---- the link and the simulator ---------------------------------------------------------------

def test_signed_companion_and_signed_simulator_work() -> None:
    with served(KEY) as srv:
        sim = srv.sim
        names = ["COMPASS_OFS_X", "COMPASS_DEV_ID", "SYSID_THISMAV", "EK3_SRC1_YAW"]

        async def main() -> tuple[dict[str, float], list[Any], Any]:
            async with MavlinkLink(f"tcp:127.0.0.1:{srv.port}", source_system=42,
                                   signing_key=KEY, **FAST) as link:
                with link.subscribe(maxsize=100_000) as everything:
                    assert await link.wait_vehicle(5.0) == (1, 1)
                    got = await ParamClient(link).read(names, timeout_s=5.0)
                    assert await link.request_streams({RAW_IMU: 10.0}) == {RAW_IMU: "interval"}
                    assert await raw_imu_rate_hz(link, 21) == pytest.approx(10.0, abs=1.0)
                    msgs = []
                    while (m := everything.get_nowait()) is not None:
                        msgs.append(m)
                return got, msgs, link.stats

        got, msgs, stats = run(main())
        expected = srv.call(lambda: {n: sim.params[n] for n in names})
    assert got == pytest.approx(expected) and len(got) == len(names)
    assert stats.unsigned_rejected == 0 and stats.bad_signature == 0
    assert stats.messages_received > 40 and len(msgs) > 40
    # every frame from the simulator signed with the key, its timestamps at the wall clock
    now = signing_timestamp(time.time())
    stamps = []
    for m in msgs:
        frame = bytes(m.get_msgbuf())
        assert frame_is_signed(frame) and signature_valid(frame, KEY), m.get_type()
        link_id, stamp, _ = signature_fields(frame)
        assert link_id == 0
        stamps.append(stamp)
    assert all(b > a for a, b in itertools.pairwise(stamps))
    assert abs(stamps[-1] - now) < 10 * TICKS_PER_S  # not the simulated clock (2026-06-01)
    # and the simulator accepted all of ours, signed
    ours = [m for t, s, c, m in sim.heard if (s, c) == (42, 191)]
    assert {"HEARTBEAT", "PARAM_REQUEST_READ", "COMMAND_LONG"} <= {m.get_type() for m in ours}
    assert all(m.get_signed() for m in ours) and sim.signing_rejected == 0


def test_wrong_key_no_vehicle_message_accepted() -> None:
    with served(KEY) as srv:
        sim = srv.sim

        async def main() -> tuple[LinkTimeout, Any, int]:
            async with MavlinkLink(f"tcp:127.0.0.1:{srv.port}", source_system=42,
                                   signing_key=OTHER_KEY, **FAST) as link:
                with pytest.raises(LinkTimeout) as info:
                    await link.wait_vehicle(1.0)
                await until(lambda: sim.signing_rejected > 0, 2.0, "the sim to refuse us")
                return info.value, link.stats, len(link.messages)

        err, stats, queued = run(main())
    text = str(err)
    assert "no vehicle heartbeat" in text and "wrong signature" in text and "\n" not in text
    assert not secrets_in(text) and OTHER_KEY.hex() not in text
    assert stats.bad_signature > 10 and stats.messages_received == 0 and queued == 0
    assert stats.unsigned_rejected == 0
    # the vehicle ignored everything we sent (ArduPilot with a key does the same)
    assert not [t for t, s, c, m in sim.heard if t != "BAD_DATA"]


def test_unsigned_simulator_rejected_when_signing_is_required() -> None:
    with served(None) as srv:
        sim = srv.sim

        async def main() -> tuple[LinkTimeout, Any]:
            async with MavlinkLink(f"tcp:127.0.0.1:{srv.port}", source_system=42,
                                   signing_key=KEY, **FAST) as link:
                with pytest.raises(LinkTimeout) as info:
                    await link.wait_vehicle(1.0)
                return info.value, link.stats

        err, stats = run(main())
    assert "unsigned" in str(err) and "signing is not set up on the vehicle" in str(err)
    assert stats.unsigned_rejected > 10 and stats.messages_received == 0
    assert stats.bad_signature == 0
    # a vehicle without a key takes signed frames as they are: it is the link that refused
    assert any(t == "HEARTBEAT" and s == 42 for t, s, c, m in sim.heard)


def test_signing_simulator_ignores_unsigned_commands_but_radio_status(
        caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING, logger="companion.link.mavlink")
    with served(KEY) as srv:
        sim = srv.sim

        async def main() -> dict[str, float]:
            async with MavlinkLink(f"tcp:127.0.0.1:{srv.port}", source_system=42,
                                   **FAST) as link:
                assert await link.wait_vehicle(3.0) == (1, 1)  # we read it: it cannot refuse
                got = await ParamClient(link).read(["COMPASS_OFS_X"], timeout_s=0.8)
                # a SiK radio's RADIO_STATUS is taken unsigned, as in GCS_Signing.cpp
                link.send_nowait(link.mav.radio_status_encode(200, 190, 90, 40, 35, 0, 0))
                await until(lambda: any(t == "RADIO_STATUS" for t, *_ in sim.heard), 2.0,
                            "RADIO_STATUS at the sim")
                return got

        got = run(main())
    assert got == {}  # the parameter request was ignored
    kinds = {t for t, s, c, m in sim.heard}
    assert "PARAM_REQUEST_READ" not in kinds and "HEARTBEAT" not in kinds
    assert sim.signing_rejected >= 3
    assert "signs its packets" in caplog.text


# ---- command lines and secrecy -----------------------------------------------------------------

def test_config_reprs_never_show_the_key(tmp_path: Path) -> None:
    from companion.push import PushConfig
    from companion.service import RunConfig
    from sitl.cli import parse_config

    run_cfg = RunConfig(endpoint="tcp:127.0.0.1:5760", signing_key=KEY)
    push_cfg = PushConfig(tmp_path / "c.json", endpoint=None, signing_key=KEY)  # type: ignore
    sitl_cfg = parse_config(["--scenario", "calm_turn", "--signing-key", PASSPHRASE])
    for cfg in (run_cfg, push_cfg, sitl_cfg):
        assert cfg.signing_key == KEY  # it is there ...
        assert not secrets_in(repr(cfg)) and not secrets_in(str(cfg))  # ... and never shown
        assert "signing_key" not in repr(cfg)
    assert dataclasses.replace(run_cfg, push=True).signing_key == KEY


def test_companion_run_signed_end_to_end_keeps_the_secret(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
        caplog: pytest.LogCaptureFixture) -> None:
    """``companion run`` with the passphrase in the environment against a signing simulator:
    it collects (so the link works), and the passphrase / key appear in no log line, no
    STATUSTEXT, no output, no state file."""
    from companion import cli

    caplog.set_level(logging.DEBUG)
    monkeypatch.setenv(ENV_VAR, PASSPHRASE)
    state = tmp_path / "state"
    with served(KEY) as srv:
        rc = cli.main(["-v", "run", "--connect", f"tcp:127.0.0.1:{srv.port}", "--duration", "2",
                       "--solve-period-s", "0.5", "--state-dir", str(state)])
        texts = [bytes(m.text).rstrip(b"\0") if isinstance(m.text, bytes) else m.text.encode()
                 for t, s, c, m in srv.sim.heard if t == "STATUSTEXT"]
        rejected = srv.sim.signing_rejected
    out = capsys.readouterr()
    assert rc == 0, out.err
    assert "collecting from system 1" in out.out and "Traceback" not in out.err
    assert rejected == 0 and texts  # everything signed, and STATUSTEXT was sent
    assert not secrets_in(out.out + out.err)
    assert not secrets_in(caplog.text)
    assert not [t for t in texts if secrets_in(t)]
    files = [p for p in state.rglob("*") if p.is_file()]
    assert files  # samples (and perhaps a calibration) were written
    assert not [p for p in files if secrets_in(p.read_bytes())]


def test_companion_push_signed_and_wrong_key(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    from companion import cli

    params = tmp_path / "cal.param"
    params.write_text("COMPASS_OFS_X,10\n")
    with served(KEY) as srv:
        url = f"tcp:127.0.0.1:{srv.port}"
        assert cli.main(["push", str(params), "--connect", url, "--dry-run",
                         "--signing-key", PASSPHRASE]) == 0
        out = capsys.readouterr()
        assert "push DRY RUN" in out.out and "COMPASS_OFS_X" in out.out
        assert not secrets_in(out.out + out.err)
        assert cli.main(["push", str(params), "--connect", url, "--timeout", "0.5",
                         "--signing-key", "Wr0ng-Passphrase"]) == 2
        err = capsys.readouterr().err
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("companion: error: no vehicle heartbeat")
        assert "wrong signature" in lines[0] and "Wr0ng-Passphrase" not in err
        assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.param"]  # nothing written

        # a real push: written, echoed, verified — and the backup and report hold no secret
        assert cli.main(["push", str(params), "--connect", url, "--signing-key", PASSPHRASE]) == 0
        out = capsys.readouterr()
        assert "push VERIFIED" in out.out and not secrets_in(out.out + out.err)
        assert srv.call(lambda: srv.sim.params["COMPASS_OFS_X"]) == 10.0
    written = [p for p in tmp_path.iterdir() if p.name != "cal.param"]
    assert {p.suffix for p in written} == {".param", ".json"}  # backup-*.param, push-*.json
    assert not [p for p in written if secrets_in(p.read_bytes())]


@pytest.mark.parametrize("argv, says", [
    (["run", "--connect", "tcp:127.0.0.1:5760", "--signing-key", ""], "passphrase is empty"),
    (["push", "x.param", "--connect", "tcp:127.0.0.1:5760", "--signing-key", ""],
     "passphrase is empty"),
    (["sitl", "--scenario", "calm_turn", "--signing-key", ""], "passphrase is empty"),
    (["sitl", "--scenario", "calm_turn", "--tlog", "{tmp}/x.tlog", "--signing-key", "k"],
     "needs a live endpoint"),
])
def test_bad_signing_options_are_one_line_exit_2(argv: list[str], says: str, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    from companion import cli

    assert cli.main([a.format(tmp=tmp_path) for a in argv]) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0] and says in lines[0], err
    assert "Traceback" not in err
