"""`companion run` end to end: the project's simulator serving MAVLink over real TCP sockets,
the live service collecting, solving and pushing, real mosquitto and real UDP for the outputs."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import re
import socket

import aiomqtt
import numpy as np
import pynmea2
import pytest

import sitl
from companion import cli, service
from companion.live import State
from companion.outputs.report import all_params
from companion.pipeline import Settings
from sitl import evaluate
from sitl.scenario import AttitudeErrorConfig
from sitl.server import SimServer, parse_endpoint
from tests.helpers.waiting import until

pytest_plugins = ["mqtt_broker"]
SPEEDUP = 40.0


def perfect(scenario: str) -> sitl.Scenario:
    """A scenario with a reference without error: for tests of the live mechanics (push,
    verify, refusals, outputs), not of accuracy."""
    return dataclasses.replace(sitl.load_scenario(scenario),
                               attitude_error=AttitudeErrorConfig.perfect())


# what a user with a perfect reference says of it (the prediction follows what is stated)
PERFECT_SETTINGS = Settings(vertical_error_deg=0.001, reference_correlation_s=0.0,
                            vertical_drift_deg=0.0, vertical_bias_deg=0.0,
                            reference_heading_error_deg=0.001, reference_heading_lag_s=0.0)


async def with_sim(scenario: str | sitl.Scenario, body, *, seed: int = 3, before=None):
    sc = sitl.load_scenario(scenario) if isinstance(scenario, str) else scenario
    sim = sitl.Simulator(sc, seed=seed)
    if before is not None:
        before(sim)
    async with SimServer(sim, endpoint=parse_endpoint("tcp:127.0.0.1:0"),
                         speedup=SPEEDUP) as server:
        stop = asyncio.Event()
        task = asyncio.create_task(server.run(stop=stop))
        try:
            return sim, await body(f"tcp:127.0.0.1:{server.port}")
        finally:
            stop.set()
            await task


def after_rms(sim, params, cal=None) -> dict[int, float]:
    """Heading RMS with ``params`` on independent headings, and tilts within those seen."""
    truth = sim.truth()
    field = evaluate.local_field_ned_mG(truth)
    roll, pitch = 10.0, 4.0
    if cal is not None:
        o = cal.compasses[0].observability
        roll = max(abs(v) for v in o.roll_range_deg)
        pitch = max(abs(v) for v in o.pitch_range_deg)
    return {int(c["index"]): evaluate.rms(evaluate.heading_error_deg(
        evaluate.vehicle_reader(truth, int(c["index"]), params), field, max_roll_deg=roll,
        max_pitch_deg=pitch, attitude_bias_deg=evaluate.attitude_bias_deg(truth)))
        for c in truth["compasses"]}


def test_converges_pushes_verified_and_keeps_undoing_the_new_params(tmp_path, caplog):
    """Every compass is written once it is predicted within the push limit: compass 1, noisier,
    is left above the limit at the first push and goes in a push of its own later (or in the
    same one, when the first solve after the swing comes late); each push verified, no compass
    written twice, and every heading within the bar after."""
    caplog.set_level(logging.INFO, "companion.service")
    sims: list = []

    def said() -> list[str]:
        return [r.getMessage() for r in caplog.records]

    def every_compass_verified() -> bool:
        lines = said()
        pushes = sum(line == "PUSHING" for line in lines)
        return pushes > 0 and sum(line.startswith("VERIFIED") for line in lines) == pushes \
            and all(any(line.startswith(f"push writes compass {c['index']}:") for line in lines)
                    for c in sims[0].truth()["compasses"])

    async def body(url):
        stop = asyncio.Event()
        task = asyncio.create_task(service.run(service.RunConfig(
            endpoint=url, push=True, reboot=True, push_limit_deg=0.05, solve_period_s=1.0,
            backup_dir=tmp_path / "backups", state_dir=tmp_path / "state", max_run_s=400.0,
            stop_after=(State.ROLLED_BACK, State.FAILED, State.REFUSED),
            settings=PERFECT_SETTINGS), stop))
        await until(lambda: task.done() or every_compass_verified(), 400.0,
                    "every compass pushed and verified", poll_s=0.5)  # generous: a loaded machine
        stop.set()
        return await task

    sc = perfect("moderate_turn")  # compass 1 3.5x as noisy
    sc = dataclasses.replace(sc, compasses=(dataclasses.replace(sc.compasses[0], noise_mG=7.0),
                                            *sc.compasses[1:]))
    sim, result = asyncio.run(with_sim(sc, body, before=sims.append))
    assert result.state == State.VERIFIED and result.push_status == "verified", said()
    final = sim.params.snapshot()
    for name, value in result.pushed_params.items():
        assert np.float32(final[name]) == np.float32(value), name
    # each compass's heading after the push within twice what was predicted when it was
    # written (at most the push limit): how benchmarks/honesty.py judges a prediction. The
    # limit itself is no bar: a compass written at 0.050° predicted scored 0.052° once
    predicted = {int(i): float(x) for line in said() for i, x in
                 re.findall(r"push writes compass (\d): ([\d.]+)° predicted", line)}
    assert predicted and max(predicted.values()) <= 0.05, predicted
    for index, rms in after_rms(sim, final).items():
        assert rms <= 2.0 * predicted[index], (index, rms, predicted[index])
    # a backup of the values from before each push, and no compass written twice
    pushes = sum(line == "PUSHING" for line in said())
    assert len(list((tmp_path / "backups").glob("backup-*.param"))) == pushes
    for c in sim.truth()["compasses"]:
        assert sum(line.startswith(f"push writes compass {c['index']}:")
                   for line in said()) == 1, c["index"]
    # after the push the companion undoes the *new* correction: solving again on the same
    # samples under the vehicle's new parameters gives the same parameters back (the compasses
    # of the last push: an earlier one was solved on samples since replaced)
    lines = said()
    last = lines[len(lines) - lines[::-1].index("PUSHING"):]
    last_written = {c["index"] for c in sim.truth()["compasses"]
                    if any(line.startswith(f"push writes compass {c['index']}:") for line in last)}
    c = result.collector
    assert c.params["COMPASS_OFS_X"] == pytest.approx(final["COMPASS_OFS_X"], abs=1e-3)
    cal = c.solve()
    assert all_params(cal) == {}  # do no harm: what was pushed is kept, nothing new proposed
    assert all(r.vehicle.decision == "keep" for r in cal.compasses)
    again = {k: v for r in cal.compasses if r.index in last_written
             for k, v in r.vehicle.proposed.items()}
    common = set(again) & set(result.pushed_params)
    assert {n for n in common if "_OFS" in n or "_DIA" in n}  # the essentials are compared
    # mostly the same samples (those come since the push aside): the offsets within the fit's
    # own 1σ of the hard iron (1.7-3.2 mG; they differ by 0.03-0.18, 0.52 once under load), an
    # undo of the old parameters instead would be off by the whole change the push made
    sigma_mG = {r.index: r.fit.term_sigma() for r in cal.compasses}
    for name in common:
        tol = 2e-3
        if "_OFS" in name:
            index = int(name[len("COMPASS_OFS")]) if name[len("COMPASS_OFS")].isdigit() else 1
            tol = max(0.5, sigma_mG[index]["PQR"["XYZ".index(name[-1])]])
        assert again[name] == pytest.approx(result.pushed_params[name], abs=tol), name
    for r in cal.compasses:  # the rotation pushed is in effect: none is left to add (what is
        # left is the fit's noise, 0.108° once under load, and would gain the heading nothing)
        assert not r.solution.rotation_kept and r.solution.rotation_deg < 0.3, r.solution
        assert r.vehicle.rotation_gain_deg < PERFECT_SETTINGS.max_dropped_rotation_deg, r.vehicle
    # reports and samples persisted for a restart
    assert (tmp_path / "state" / "samples.npz").exists()
    assert json.loads((tmp_path / "state" / "calibration" / "calibration.json").read_text()
                      )["status"] == "ok"


def _arm_checks_off(sim):
    sim.params.set("ARMING_CHECK", 0.0)


async def _arm(url, arm: bool = True, mode: int | None = None) -> None:
    """Arm (or disarm) the vehicle, and set its mode, from a ground station of our own."""
    from companion.link.mavlink import MavlinkLink

    async with MavlinkLink(url, source_system=250) as link:
        await link.wait_vehicle(30.0)
        if mode is not None:
            await link.send(link.mav.set_mode_encode(1, 1, mode))  # MAV_MODE_FLAG_CUSTOM
        assert await link.command_long(400, 1.0 if arm else 0.0) == 0  # ARM_DISARM: ACCEPTED


def test_armed_vehicle_push_is_pending_until_it_disarms(tmp_path, caplog):
    """Refused because armed is a pending push, not a rollback: nothing is written while armed,
    the state says so, and the push goes (verified) once the vehicle disarms. Backups and the
    report go to the state directory."""
    caplog.set_level(logging.INFO, "companion.service")
    sims: list = []
    while_pending: list[bool] = []

    def before(sim):
        _arm_checks_off(sim)
        sims.append(sim)

    def said(text: str) -> bool:
        return any(text in r.getMessage() for r in caplog.records)

    async def body(url):
        await _arm(url)
        task = asyncio.create_task(service.run(service.RunConfig(
            endpoint=url, push=True, push_limit_deg=0.5, push_min_span_deg=1.0,
            solve_period_s=1.0, state_dir=tmp_path / "state", max_run_s=400.0,
            stop_after=(State.VERIFIED, State.ROLLED_BACK, State.FAILED, State.REFUSED))))
        await until(lambda: said("PENDING: waiting to push: disarm"), 300.0, "PENDING")
        sim = sims[0]
        while_pending.append(sim.params.snapshot() == {**sim.initial_params,
                                                       "ARMING_CHECK": 0.0})
        await _arm(url, arm=False)
        return await task

    sim, result = asyncio.run(with_sim(perfect("moderate_turn"), body, before=before))
    assert while_pending == [True]  # pending, and nothing written while armed
    assert result.state == State.VERIFIED and result.push_status == "verified"
    assert not sim.armed
    final = sim.params.snapshot()
    for name, value in result.pushed_params.items():
        assert np.float32(final[name]) == np.float32(value), name
    backups = list((tmp_path / "state" / "backups").glob("backup-*.param"))
    reports = list((tmp_path / "state" / "backups").glob("push-*.json"))
    assert len(backups) == 1  # the refused push backed nothing up: it wrote nothing
    statuses = sorted((json.loads(r.read_text())["status"], json.loads(r.read_text())[
        "refused_because"]) for r in reports)
    assert statuses == [("refused", "armed"), ("verified", "")]


def test_armed_mode_pushes_compass_by_compass_with_a_yaw_reset(tmp_path):
    """--push-armed-modes MANUAL: armed in MANUAL, the push goes at once, each compass out of
    use while its parameters are written (no custom orientation: that would need a reboot,
    refused while armed — PENDING), then EK3_SRC1_YAW 3 -> 0 -> 3 (the EKF's yaw reset);
    everything verified and the use flags and the yaw source as they were. Compass 1's
    soft-iron rotation cannot be written without a reboot: what the symmetric fit leaves on
    the vehicle (about 1.7°) is accepted here by a looser --max-predicted-error-deg and push
    limit.
    """
    from companion.push import parse_modes

    def before(sim):
        _arm_checks_off(sim)
        sim.params.set("EK3_SRC1_YAW", 3.0)  # GPS yaw, compass fallback: the reset matters

    async def body(url):
        await _arm(url, mode=0)  # MANUAL
        return await service.run(service.RunConfig(
            endpoint=url, push=True, push_limit_deg=3.0, push_min_span_deg=1.0,
            solve_period_s=1.0, push_armed_modes=parse_modes("MANUAL,HOLD"),
            settings=dataclasses.replace(PERFECT_SETTINGS, max_dropped_rotation_deg=5.0,
                                         max_predicted_error_deg=3.0),
            state_dir=tmp_path / "state", max_run_s=400.0,  # generous: a loaded machine
            stop_after=(State.VERIFIED, State.ROLLED_BACK, State.FAILED, State.REFUSED,
                        State.PENDING)))

    sim, result = asyncio.run(with_sim(perfect("moderate_turn"), body, before=before))
    assert sim.armed
    assert result.state == State.VERIFIED, result.state
    final = sim.params.snapshot()
    for name, value in result.pushed_params.items():
        assert np.float32(final[name]) == np.float32(value), name
    assert final["EK3_SRC1_YAW"] == 3.0 and final["COMPASS_USE"] == 1.0
    report = json.loads(next((tmp_path / "state" / "backups").glob("push-*.json")).read_text())
    assert report["armed"] and report["yaw_reset"]
    assert any("written while out of use" in m for m in report["messages"])


def test_restart_resumes_from_the_state_dir(tmp_path):
    async def body(url):
        first = await service.run(service.RunConfig(endpoint=url, solve_period_s=1.0,
                                                    state_dir=tmp_path, max_run_s=4.0))
        second = await service.run(service.RunConfig(endpoint=url, solve_period_s=1.0,
                                                     state_dir=tmp_path, max_run_s=1.5))
        return first, second

    _, (first, second) = asyncio.run(with_sim("moderate_turn", body))
    n1 = {cp.index: cp.samples for cp in first.progress.compasses}
    n2 = {cp.index: cp.samples for cp in second.progress.compasses}
    assert n1 and all(n2[i] >= n1[i] for i in n1)  # nothing collected was lost


def test_nmea_and_mqtt_outputs(tmp_path, broker):
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    udp.setblocking(False)
    nmea_port = udp.getsockname()[1]
    got: dict[str, list] = {"nmea": [], "heading": [], "calibration": [], "status": []}

    async def body(url):
        async def watch():
            async with aiomqtt.Client(broker.host, broker.port) as client:
                await client.subscribe("companion/#")
                async for m in client.messages:
                    got[str(m.topic).split("/")[-1]].append(json.loads(m.payload))

        async def listen():
            loop = asyncio.get_running_loop()
            while True:
                data = await loop.sock_recv(udp, 1024)
                got["nmea"].append(data.decode())

        def seen_all() -> bool:
            return bool(got["heading"] and got["calibration"] and {"HDG", "HDM", "HDT", "THS"}
                        <= {s[3:6] for s in got["nmea"]}
                        and any(s["state"] == "READY" for s in got["status"]))

        stop = asyncio.Event()

        async def stop_when_seen():  # an event, not a fixed time: the machine may be loaded
            await until(seen_all, 120.0, "every output")
            stop.set()

        tasks = [asyncio.create_task(watch()), asyncio.create_task(listen()),
                 asyncio.create_task(stop_when_seen())]
        await asyncio.sleep(0.3)
        try:
            return await service.run(service.RunConfig(  # runs on until every output is seen
                endpoint=url, solve_period_s=1.0, nmea=f"udp:127.0.0.1:{nmea_port}",
                nmea_rate_hz=10.0, mqtt=f"mqtt://{broker.host}:{broker.port}/companion",
                max_run_s=150.0, settings=PERFECT_SETTINGS), stop)  # until every output is seen
        finally:
            await asyncio.sleep(0.5)
            for t in tasks:
                t.cancel()

    sim, result = asyncio.run(with_sim(perfect("moderate_turn"), body))  # outputs' mechanics
    assert result.calibration is not None and result.calibration.status == "ok"
    kinds = {s[3:6] for s in got["nmea"]}
    assert {"HDG", "HDM", "HDT", "THS"} <= kinds
    for s in got["nmea"]:
        assert s.endswith("\r\n")
        if s[3:6] != "THS":
            pynmea2.parse(s.strip(), check=True)
    hdt = [pynmea2.parse(s.strip()) for s in got["nmea"] if s[3:6] == "HDT"]
    assert hdt and all(0.0 <= float(m.heading) < 360.0 for m in hdt)
    assert got["heading"] and {"index", "heading_mag_deg", "heading_true_deg",
                               "predicted_error_deg"} <= set(got["heading"][-1]["compasses"][0])
    assert got["calibration"] and got["calibration"][-1]["schema"] == "companion.calibration/1"
    assert any(s["state"] == "READY" for s in got["status"])


def test_bad_url_is_one_line_exit_2(capsys):
    assert cli.main(["run", "--connect", "carrier-pigeon:3"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "carrier-pigeon" in err


def test_named_value_float_and_statustext_reach_the_vehicle(tmp_path):
    """The simulator records what the companion sends it: NAMED_VALUE_FLOAT headings agree
    with the truth, and STATUSTEXT announces the states."""
    heard: list = []

    class Recording(sitl.Simulator):
        def receive(self, msg):
            if msg.get_type() in ("NAMED_VALUE_FLOAT", "STATUSTEXT"):
                heard.append((msg, self.truth_at(self.boot_to_unix_us(0) + int(
                    getattr(msg, "time_boot_ms", 0)) * 1000)))
            return super().receive(msg)

    async def body():
        sim = Recording(perfect("moderate_turn"), seed=4)
        async with SimServer(sim, endpoint=parse_endpoint("tcp:127.0.0.1:0"),
                             speedup=SPEEDUP) as server:
            stop = asyncio.Event()
            task = asyncio.create_task(server.run(stop=stop))
            try:
                res = await service.run(service.RunConfig(
                    endpoint=f"tcp:127.0.0.1:{server.port}", solve_period_s=1.0, nvf_hz=20.0,
                    max_run_s=30.0, settings=PERFECT_SETTINGS))  # wall time: enough samples on a loaded machine too
                # READY, or re-solving from READY when the run ended
                assert res.state in (State.READY, State.SOLVING)
                assert res.calibration is not None and res.calibration.status == "ok"
                await asyncio.sleep(0.2)
            finally:
                stop.set()
                await task
        return sim, res

    sim, result = asyncio.run(body())
    names = {m.name for m, _ in heard if m.get_type() == "NAMED_VALUE_FLOAT"}
    assert {"HDG_MAG1", "HDG_TRUE1", "HDG_ERR1", "HDG_MAG2", "HDG_TRUE2"} <= names
    assert all(len(n) <= 10 for n in names)
    texts = [m.text for m, _ in heard if m.get_type() == "STATUSTEXT"]
    assert any("READY" in t for t in texts)
    firsts = [m.text for m, _ in heard if m.get_type() == "STATUSTEXT" and m.chunk_seq == 0]
    assert firsts and all(t.startswith("companion:") for t in firsts)  # pieces: see statustext
    assert all(len(t) <= 50 and t.isascii() and "°" not in t for t in texts)
    # once calibrated (a predicted error is published), true heading agrees with the truth
    err = [m for m, _ in heard if m.get_type() == "NAMED_VALUE_FLOAT" and m.name == "HDG_ERR1"
           and np.isfinite(m.value)]
    assert err and err[-1].value < 0.5
    last_true = [(m, truth) for m, truth in heard
                 if m.get_type() == "NAMED_VALUE_FLOAT" and m.name == "HDG_TRUE1"][-20:]
    errors = [abs((m.value - np.degrees(truth.yaw_rad) % 360.0 + 180.0) % 360.0 - 180.0)
              for m, truth in last_true]
    # one sample's heading carries the magnetometer noise: the heading-errors paper's (17)
    # budget for it is σk/H ⊕ σB tan θ; the tilt is the last ATTITUDE propagated by its rates.
    # 20 samples a few waves long are few independent ones: their RMS came to 0.81-1.19x the
    # budget in four runs beside a CPU hog, and 1.55x once in a loaded suite; a 1σ figure holds
    # within 2x (benchmarks/honesty.py's HOLDS_RATIO)
    budget = result.calibration.compasses[0].budget.total_deg
    assert 0.3 < budget < 1.5
    assert float(np.sqrt(np.mean(np.square(errors)))) <= 2.0 * budget


def test_sigterm_stops_cleanly(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    sim = sitl.Simulator(sitl.load_scenario("calm_turn"), seed=1)
    with sitl.BackgroundServer(sim, listen="tcp:127.0.0.1:0", speedup=10.0) as srv:
        proc = subprocess.Popen([sys.executable, "-m", "companion", "run", "--connect",
                                 f"tcp:127.0.0.1:{srv.port}", "--state-dir", str(tmp_path),
                                 "--solve-period-s", "0.5"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 60.0  # generous: a loaded machine; ends at the line
        line = ""
        while " samples, " not in line and time.monotonic() < deadline:  # samples collected
            line = proc.stdout.readline()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert "stopped in state" in out
    assert "Traceback" not in err
    assert (tmp_path / "samples.npz").exists()  # what was collected is kept
    del os


def test_compass_derived_yaw_goes_yaw_free_and_pushes(tmp_path):
    """EK3_SRC1_YAW = 1 in a moderate sea: the EKF yaw carries the deviation; the companion
    solves yaw-free on its own (its lag by the vertical alone), and what it pushes after one
    turn removes the deviation to the issue's 0.1° (checked against the truth). On a perfect
    vertical, stated so: with an EKF's tilt errors the circular deviation is not seen without
    a heading and the calibration is honestly refused (test_replay's compass_yaw)."""
    async def body(url):
        return await service.run(service.RunConfig(
            endpoint=url, push=True, reboot=True, push_limit_deg=0.05, solve_period_s=1.0,
            push_min_span_deg=359.0,  # yaw-free: its prediction is optimistic before a full turn
            backup_dir=tmp_path / "b", max_run_s=120.0,
            stop_after=(State.VERIFIED, State.ROLLED_BACK), settings=PERFECT_SETTINGS))

    sim, result = asyncio.run(with_sim(perfect("moderate_compass_yaw"), body))
    cal = result.calibration
    assert cal.reference.yaw_source == "none" and not cal.reference.circular
    assert result.state == State.VERIFIED
    for index, rms in after_rms(sim, sim.params.snapshot(), cal).items():
        assert rms <= 0.1, (index, rms)  # the 0.1°, on a perfect vertical


def test_live_gyrocompass_is_the_reference_when_the_ekf_yaw_is_the_compass(tmp_path):
    """Real time (the gyrocompass is stamped on arrival by our clock): a UDP gyrocompass sends
    the true heading at 5 Hz; the companion takes it as the reference, sample by sample."""
    gyro_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gyro_sock.bind(("127.0.0.1", 0))
    gyro_port = gyro_sock.getsockname()[1]
    gyro_sock.close()
    from companion.outputs import nmea

    async def body():
        sim = sitl.Simulator(sitl.load_scenario("compass_yaw"), seed=2)
        async with SimServer(sim, endpoint=parse_endpoint("tcp:127.0.0.1:0"),
                             speedup=1.0) as server:
            stop = asyncio.Event()
            task = asyncio.create_task(server.run(stop=stop))
            out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

            async def gyro():
                while True:
                    now_us = sim.boot_to_unix_us(0) + int(sim.elapsed_s * 1e6)
                    yaw = np.degrees(sim.truth_at(now_us).yaw_rad) % 360.0
                    out.sendto(nmea.hdt(yaw, talker="HE").encode(), ("127.0.0.1", gyro_port))
                    await asyncio.sleep(0.2)

            g = asyncio.create_task(gyro())
            try:
                res = await service.run(service.RunConfig(
                    endpoint=f"tcp:127.0.0.1:{server.port}", solve_period_s=2.0,
                    gyrocompass=f"udp:127.0.0.1:{gyro_port}", max_run_s=7.0))
            finally:
                g.cancel()
                stop.set()
                await task
        return sim, res

    sim, result = asyncio.run(body())
    c = result.collector
    assert c.reference.yaw_source == "gyrocompass"
    s = c.reservoirs[1].samples(np.eye(3))
    assert len(s) > 50
    truth_yaw = np.array([np.degrees(sim.truth_at(sim.boot_to_unix_us(int(t * 1e6))).yaw_rad)
                          for t in s.t_s[-20:]])
    diff = (np.degrees(s.yaw_rad[-20:]) - truth_yaw + 180.0) % 360.0 - 180.0
    assert np.abs(diff).max() < 0.5  # arrival-time mapping and 5 Hz interpolation


def test_live_estimates_and_compensates_the_lag(tmp_path):
    import dataclasses

    sc = dataclasses.replace(perfect("moderate_turn"), lag_s=0.08)  # the lag's mechanics

    async def body():
        sim = sitl.Simulator(sc, seed=6)
        async with SimServer(sim, endpoint=parse_endpoint("tcp:127.0.0.1:0"),
                             speedup=SPEEDUP) as server:
            stop = asyncio.Event()
            task = asyncio.create_task(server.run(stop=stop))
            try:
                return sim, await service.run(service.RunConfig(
                    endpoint=f"tcp:127.0.0.1:{server.port}", solve_period_s=1.0,
                    max_run_s=30.0, settings=PERFECT_SETTINGS))  # past one heading: a result
            finally:
                stop.set()
                await task

    sim, result = asyncio.run(body())
    assert result.collector.lag_s == pytest.approx(0.08, abs=0.01)


def feed(collector, sim, until_s: float, rate_hz: float, after_flush=lambda: None) -> list:
    """The simulator's packets, parsed as the link does, into the collector directly (no
    sockets); a flush every 5 simulated s. Returns the headings it gave."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    from sitl.server import request_logging_rates

    request_logging_rates(sim, rate_hz, 5.0)
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    headings = []
    while sim.elapsed_s < until_s:
        packets = sim.advance(5.0)
        for (t_us, _), msg in zip(packets, parser.parse_buffer(b"".join(p for _, p in packets))):
            msg._timestamp = t_us * 1e-6
            headings += collector.add(msg)
        collector.flush()
        after_flush()
    return headings


def test_the_collectors_buffer_stays_bounded_gps_included():
    """GPS_RAW_INT carries no boot time: it was kept at every flush, so eight hours at sea grew
    the buffer (and each flush's work) without end. After many flushes only the context is
    left, GPS fixes as well."""
    from companion.live import Collector
    from companion.pipeline import Settings

    sim = sitl.Simulator(sitl.load_scenario("moderate_turn"), seed=1)
    collector = Collector(Settings(), source=(1, 1))
    collector.set_params(sim.params.snapshot())
    sizes = []
    feed(collector, sim, 240.0, 50.0, lambda: sizes.append((
        collector.buffered(), len(collector._rows.gps))))
    assert sum(len(r) for r in collector.reservoirs.values()) > 2 * 4000  # it did collect
    # flat: at most a flush period (30 s) of the streams and their context, whatever the time
    assert max(n for n, _ in sizes) <= (30 + 5) * (3 * 50 + 2 * 5 + 5)
    assert max(g for _, g in sizes) <= 5 * (30 + 5)  # 5 Hz GPS: a flush period, not minutes


def test_a_compass_whose_correction_was_only_partly_read_is_left_out():
    """A lossy link swallowed COMPASS_DIA2_Y: compass 2 cannot be undone, so it is left alone
    (it used to raise 'DIA/ODI matrix is singular' out of Collector.add and end the service);
    compass 1 goes on."""
    from companion.live import Collector
    from companion.pipeline import Settings

    sim = sitl.Simulator(sitl.load_scenario("existing_calibration"), seed=1)
    collector = Collector(Settings(), source=(1, 1))
    params = {k: v for k, v in sim.params.snapshot().items() if k != "COMPASS_DIA2_Y"}
    collector.set_params(params)
    assert collector.unusable == {2: ("COMPASS_DIA2_Y",)}
    headings = feed(collector, sim, 30.0, 20.0)
    assert {h.index for h in headings} == {1, 3}
    assert 2 not in collector.reservoirs and len(collector.reservoirs[1]) > 400
