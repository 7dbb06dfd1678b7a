"""The live companion beside real ArduPilot SITL (ArduRover motorboat, ../shared/ardupilot-sitl).

Skipped with the reason where that simulator is absent. Each test starts its own simulator on a
free SITL_INSTANCE at SPEEDUP times real time and kills its process group at the end; every
wait is for an event with a generous limit. The figures each test prints (heading error against
SIMSTATE, rates, reconnects) are quoted in the notes; ``-s`` shows them.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
from pathlib import Path

import numpy as np
import pytest

from companion import service
from companion.link.mavlink import MavlinkLink, message_id
from companion.live import State
from companion.push import PushTimeouts, push
from tests.helpers import ardupilot_sitl as ap
from tests.helpers.waiting import until

SPEEDUP = 10.0  # simulated s per wall s; SITL holds it on a loaded 2-core machine
RATE_HZ = 10.0  # the companion's streams (of the vehicle's clock)
pytestmark = pytest.mark.skipif(ap.unavailable() is not None, reason=str(ap.unavailable()))


def run(coro, timeout_s: float = 300.0):
    async def bounded():
        async with asyncio.timeout(timeout_s):
            return await coro
    return asyncio.run(bounded())


def said(caplog: pytest.LogCaptureFixture, text: str) -> list[str]:
    return [r.getMessage() for r in caplog.records if text in r.getMessage()]


# A rough sea (about ±11° of roll and pitch): the yaw-free solve sees the terms coupling the
# vertical to the horizontal in about 5 simulated minutes, against 15 in the moderate one
ROUGH_SEA = {**ap.WAVES, "SIM_WAVE_AMP": 3.0}


async def _sea(gcs: ap.Gcs, *, errors: bool = True, waves: dict[str, float] = ap.WAVES) -> None:
    """Waves, compass 1 disturbed, armed (forced) and circling."""
    await gcs.set_params({"ARMING_CHECK": 0.0, **waves,
                          **(ap.injected_errors() if errors else {})})
    await gcs.wait_gps()
    await gcs.arm()
    gcs.drive()


async def _declination_deg(gcs: ap.Gcs) -> float:
    return math.degrees((await gcs.read(["COMPASS_DEC"]))["COMPASS_DEC"])


def test_streams_are_negotiated_as_sitl_answers_them(tmp_path: Path) -> None:
    """SET_MESSAGE_INTERVAL is ACCEPTED for every stream the companion needs and SITL sends
    them at the rates asked for (its own clock), SCALED_IMU3 whatever it gives."""
    asked = {"RAW_IMU": RATE_HZ, "SCALED_IMU2": RATE_HZ, "SCALED_IMU3": RATE_HZ,
             "ATTITUDE": RATE_HZ, "GPS_RAW_INT": 5.0}

    async def main():
        async with MavlinkLink(sitl.url) as link:
            await link.wait_vehicle(60.0)
            return await link.negotiate_streams(asked)

    with ap.ArduPilotSitl.start(tmp_path, speedup=SPEEDUP) as sitl:
        rates = run(main())
    print(f"\nSITL streams: {rates.summary()}")
    assert set(rates.how.values()) == {"interval"}, rates.how
    for name in ("RAW_IMU", "SCALED_IMU2", "ATTITUDE"):
        assert abs(rates.measured_hz[message_id(name)] - RATE_HZ) < 0.2 * RATE_HZ, rates
    assert 3.0 < rates.measured_hz[message_id("GPS_RAW_INT")] < 7.0, rates
    assert rates.measured_hz[message_id("SCALED_IMU3")] > 0.5, rates


def test_live_push_at_sea_pending_until_disarmed_then_heading_against_simstate(
        tmp_path: Path) -> None:
    """``companion run --push --reboot`` (its own process) at sea — rough, circles, compass 1
    disturbed, EK3_SRC1_YAW = 1: it names the yaw-free reference, becomes READY, and its push,
    refused while the boat is armed, waits (PENDING, nothing written) and goes, verified, when
    the boat disarms. Then, circling again, each compass's heading against SIMSTATE (SITL's
    DataFlash log: the moment each field was read): the exact compasses 2 and 3 are kept
    (nothing written for them), and compass 1's heading after the push is within 3x its
    vehicle-side predicted error + 0.03°: the bar no single case may pass
    (benchmarks/honesty.py's NEVER_RATIO); 2x is what a prediction holds most of the time, not
    in every run (0.91-2.09x in six runs of this test, median 1.35x, pushed at 0.41-0.46°)."""
    t0 = time.monotonic()
    state = tmp_path / "state"

    async def main():
        async with ap.Gcs(sitl) as gcs:
            await _sea(gcs, waves=ROUGH_SEA)
            dec = await _declination_deg(gcs)
            initial = await gcs.read(["COMPASS_OFS_X", "COMPASS_OFS_Y", "COMPASS_DIA_X"])
            companion = ap.CompanionProcess(
                "--connect", sitl.url, "--rate-hz", f"{RATE_HZ:g}", "--push", "--reboot",
                "--push-limit-deg", "0.5", "--solve-period-s", "1", "--state-dir", str(state))
            try:
                before = await gcs.record(60.0)
                await companion.wait_for("PENDING: waiting to push: disarm", timeout_s=240.0)
                pending_s = time.monotonic() - t0
                untouched = await gcs.read(list(initial)) == initial
                gcs.stop_driving()
                await gcs.arm(False)
                final = await companion.wait_for("VERIFIED", "ROLLED_BACK", "FAILED",
                                                 "REFUSED:", timeout_s=240.0)
                pushed_s = time.monotonic() - t0
            finally:
                code = companion.stop()
            report = json.loads(sorted((state / "backups").glob("push-*.json"))[-1].read_text())
            wanted = {c["name"]: c["new"] for c in report["params"]}
            on_vehicle = await gcs.read(list(wanted))
            await gcs.arm()
            gcs.drive()
            after = await gcs.record(90.0)
            return (companion, code, final, report, before, after, dec, untouched, wanted,
                    on_vehicle, pending_s, pushed_s)

    with ap.ArduPilotSitl.start(tmp_path / "sitl", speedup=SPEEDUP) as sitl:
        (companion, code, final, report, before, after, dec, untouched, wanted, on_vehicle,
         pending_s, pushed_s) = run(main(), 600.0)
    logs = sitl.dataflash_logs()  # read once SITL has stopped (its log complete)
    assert code == 0, "\n".join(companion.lines[-20:])
    assert companion.said("heading reference: yaw-free solve"), "the reference was not named"
    assert companion.said("PUSHING"), "no push was tried"
    assert untouched, "parameters were written while the boat was armed"
    assert "VERIFIED" in final, final
    assert report["status"] == "verified", report["messages"]
    for name, value in wanted.items():
        assert np.float32(on_vehicle[name]) == np.float32(value), name
    assert len(logs) == 1 + bool(report["rebooted"]), logs
    truth = (ap.Truth.from_dataflash(logs[0], before.t_s[0], before.t_s[-1]),
             ap.Truth.from_dataflash(logs[-1], after.t_s[0], after.t_s[-1]))
    rms = {i: tuple(t.heading_rms_deg(i, dec) for t in truth) for i in (1, 2, 3)}
    predicted = {int(line.split("compass ")[1].split(":")[0]):
                 float(line.split(": ")[-1].split("°")[0])
                 for line in companion.said("push writes compass ")}  # the last push's
    print(f"\npending at {pending_s:.0f} s, {final} at {pushed_s:.0f} s "
          f"(rebooted: {report['rebooted']}); heading against SIMSTATE, RMS before -> after "
          "the push (deg): " + ", ".join(
              f"compass {i}: {b:.3f} -> {a:.3f}"
              + (f" (predicted {predicted[i]:.3f})" if i in predicted else " (kept)")
              for i, (b, a) in rms.items())
          + f"; spans {before.heading_span_deg():.0f} / {after.heading_span_deg():.0f} deg"
          + f"; wall {time.monotonic() - t0:.0f} s")
    assert rms[1][0] > 5.0, rms  # the injected error is there
    for index in (2, 3):  # exact: the measurement's floor, kept, nothing written for them
        assert rms[index][0] < 0.2 and rms[index][1] < 0.2, rms
        assert companion.said(f"push leaves compass {index}: keeps its current calibration")
        assert not [n for n in wanted if n.startswith("COMPASS_") and str(index) in n], wanted
    assert set(predicted) == {1}, predicted
    assert rms[1][1] <= 3.0 * predicted[1] + 0.03, (rms, predicted)


def test_custom_orientation_push_reboots_reconnects_and_reverifies(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """A custom orientation takes effect at boot: the push reboots SITL, which closes TCP; the
    link reconnects, says so, asks for its streams again and measures them, and the push
    re-reads every parameter after the boot."""
    caplog.set_level(logging.INFO, "companion")
    params = {"CUST_ROT_ENABLE": 1.0, "CUST_ROT1_ROLL": 0.0, "CUST_ROT1_PITCH": 0.0,
              "CUST_ROT1_YAW": 1.5, "COMPASS_ORIENT": 101.0}

    async def main():
        async with MavlinkLink(sitl.url) as link:
            await link.wait_vehicle(60.0)
            await link.request_streams({"RAW_IMU": RATE_HZ, "ATTITUDE": RATE_HZ})
            report = await push(link, params, backup_dir=tmp_path / "backups", reboot=True,
                                timeouts=PushTimeouts(reboot_s=120.0))
            event = await asyncio.wait_for(link.events.get(), 120.0)
            return report, event, link.stats.reconnects

    with ap.ArduPilotSitl.start(tmp_path / "sitl", speedup=SPEEDUP) as sitl:
        report, event, reconnects = run(main())
    print(f"\nreboot push: {report.status}, rebooted {report.rebooted}; {event.text}")
    assert report.status == "verified" and report.needs_reboot and report.rebooted, report
    assert all(c.readback is not None and np.float32(c.readback) == np.float32(c.new)
               for c in report.params if c.status == "ok"), report.params
    assert reconnects >= 1 and event.kind == "reconnected"
    assert event.streams is not None
    for name in ("RAW_IMU", "ATTITUDE"):
        assert event.streams.measured_hz[message_id(name)] > 0.5 * RATE_HZ, event.text
    assert "re-requested RAW_IMU, ATTITUDE at 10 Hz" in event.text


def test_sitl_killed_and_restarted_mid_run(tmp_path: Path, caplog: pytest.LogCaptureFixture,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    """SITL killed (SIGKILL to its process group) while the companion collects, then started
    again on the same ports: the companion reconnects, says so with what it asked for again
    and the rates it measured (SITL restarts every stream at its default), and collects on."""
    caplog.set_level(logging.INFO, "companion")
    stop = asyncio.Event()

    def samples() -> list[int]:
        out = capsys.readouterr().out
        found = [int(line.split("compass 1: ")[1].split(" ")[0]) for line in out.splitlines()
                 if "] compass 1: " in line]
        seen.extend(found)
        return seen

    seen: list[int] = []

    async def main():
        async with ap.Gcs(sitl) as gcs:
            await _sea(gcs, errors=False)
            companion = asyncio.create_task(service.run(service.RunConfig(
                endpoint=sitl.url, rate_hz=RATE_HZ, solve_period_s=1.0, max_run_s=300.0),
                stop))
            await until(lambda: bool(samples()) and samples()[-1] > 300, 120.0,
                        "samples before the kill", poll_s=0.2)
            before = samples()[-1]
            sitl.restart()  # killed, then a fresh one (its defaults: -w)
            await until(lambda: bool(said(caplog, f"reconnected to {sitl.url}")), 120.0,
                        "reconnected", poll_s=0.2)  # the companion's link, not the GCS's
            await _sea(gcs, errors=False)  # the new simulator: armed and circling again
            await until(lambda: samples()[-1] > before + 300, 120.0,
                        "samples after the restart", poll_s=0.2)
            stop.set()
            await companion
            return before, samples()[-1]

    with ap.ArduPilotSitl.start(tmp_path / "sitl", speedup=SPEEDUP) as sitl:
        port = sitl.port
        before, after = run(main(), 400.0)
    text = said(caplog, f"reconnected to tcp:127.0.0.1:{port}")[0]
    print(f"\nkilled at {before} samples, {after} at the end; {text}")
    assert "re-requested RAW_IMU, SCALED_IMU2, SCALED_IMU3, ATTITUDE at 10 Hz" in text
    measured = {part.split(" ")[0]: float(part.split(" ")[1])
                for part in text.split("measured ")[1].split(", ")}
    assert measured["RAW_IMU"] > 0.5 * RATE_HZ and measured["ATTITUDE"] > 0.5 * RATE_HZ, text
    assert after > before + 300
