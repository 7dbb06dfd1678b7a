"""companion.push against the built-in simulator over real sockets: verified pushes, backups,
refusal while armed, rollbacks (unknown name, armed mid-push, link lost), dry run, 30 % packet
loss, custom orientation with reboot, and the command line."""

from __future__ import annotations

import argparse
import json
import socket
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_link import (
    FAST,
    SPEEDUP,
    RecordingSimulator,
    Relay,
    free_port,
    make_sim,
    run,
)

from companion.ardupilot import read_param_file
from companion.link import MavlinkLink, mavlink
from companion.push import (
    PushReport,
    PushTimeouts,
    _exclusive_path,
    add_push_parser,
    load_push_params,
    push,
    run_push,
)
from sitl.server import BackgroundServer

T = PushTimeouts(heartbeat_s=5.0, read_s=1.0, read_retry_s=0.1, set_s=0.2, set_retries=3,
                 reconnect_s=5.0, reboot_s=10.0)
CAL = {"COMPASS_OFS_X": -48.25, "COMPASS_OFS_Y": 35.125, "COMPASS_OFS_Z": -165.3,
       "COMPASS_DIA_X": 0.951, "COMPASS_DIA_Y": 1.043, "COMPASS_DIA_Z": 0.932,
       "COMPASS_ODI_X": 0.0281, "COMPASS_ODI_Y": -0.0402, "COMPASS_ODI_Z": 0.0173,
       "COMPASS_SCALE": 1.012, "COMPASS_OFS2_X": 22.5, "COMPASS_OFS2_Y": -31.0,
       "COMPASS_OFS2_Z": 74.0}
F32 = np.float32


def f32(x: float) -> float:
    return float(F32(x))


def as_f32(values: dict[str, float]) -> dict[str, float]:
    """Values as ArduPilot stores them (a .param file holds the shortest text of the float32)."""
    return {n: f32(v) for n, v in values.items()}


def sim_params(srv: BackgroundServer, names: list[str]) -> dict[str, float]:
    snap = srv.call(srv.sim.params.snapshot)
    return {n: snap[n] for n in names}


def param_sets(sim: RecordingSimulator) -> list[str]:
    return [m.param_id for t, s, c, m in sim.heard if t == "PARAM_SET"]


async def push_via(url: str, params: dict[str, float], backup_dir: Path, *,
                   timeouts: PushTimeouts = T, link_kw: dict[str, Any] | None = None,
                   **kw: Any) -> PushReport:
    async with MavlinkLink(url, **{**FAST, **(link_kw or {})}) as link:
        await link.wait_vehicle(5.0)
        return await push(link, params, backup_dir=backup_dir, timeouts=timeouts, **kw)


@pytest.fixture
def srv() -> Any:
    with BackgroundServer(make_sim(), listen="tcp:127.0.0.1:0", speedup=SPEEDUP) as server:
        yield server


def url(srv: BackgroundServer) -> str:
    return f"tcp:127.0.0.1:{srv.port}"


# ---- pushes ---------------------------------------------------------------------------------------

def test_verified_push_backup_and_second_backup(srv: BackgroundServer, tmp_path: Path) -> None:
    before = sim_params(srv, list(CAL))
    assert before["COMPASS_DIA_X"] == 1.0 and before["COMPASS_OFS_X"] == 0.0  # after boot
    dev_before = sim_params(srv, ["COMPASS_DEV_ID"])
    report = run(push_via(url(srv), {**CAL, "COMPASS_DEV_ID": 5.0}, tmp_path))

    assert report.status == "verified", report.messages
    assert sim_params(srv, list(CAL)) == as_f32(CAL)
    assert sim_params(srv, ["COMPASS_DEV_ID"]) == dev_before  # never written
    assert "COMPASS_DEV_ID" not in param_sets(srv.sim)
    assert report.dropped == ("COMPASS_DEV_ID",)
    assert {c.name: (c.old, c.status) for c in report.params} == \
        {n: (before[n], "ok") for n in CAL}
    assert all(c.readback == f32(c.new) for c in report.params)
    assert report.vehicle == (1, 1) and not report.needs_reboot and not report.rollback

    backup = Path(str(report.backup_path))
    assert backup.parent == tmp_path and backup.name.startswith("backup-")
    assert backup.name.endswith("-1.param")
    assert read_param_file(backup) == before
    saved = json.loads(Path(str(report.report_path)).read_text())
    assert saved["status"] == "verified" and saved["backup_path"] == str(backup)
    assert len(saved["params"]) == len(CAL) and saved["vehicle"] == [1, 1]

    # a second push with other values: a new backup (the first is untouched) holding the first
    second = {n: v + 1.0 for n, v in CAL.items()}
    report2 = run(push_via(url(srv), second, tmp_path))
    assert report2.status == "verified"
    assert report2.backup_path != report.backup_path
    assert read_param_file(backup) == before
    assert as_f32(read_param_file(Path(str(report2.backup_path)))) == as_f32(CAL)
    assert len(list(tmp_path.glob("backup-*.param"))) == 2
    assert len(list(tmp_path.glob("push-*.json"))) == 2

    # the same values again: nothing to write, still verified (and backed up)
    sets = len(param_sets(srv.sim))
    report3 = run(push_via(url(srv), second, tmp_path))
    assert report3.status == "verified" and len(param_sets(srv.sim)) == sets
    assert {c.status for c in report3.params} == {"unchanged"}


def test_exclusive_names_never_overwrite(tmp_path: Path) -> None:
    paths = [_exclusive_path(tmp_path, "backup-20260601T000000Z-1", ".param") for _ in range(3)]
    assert [p.name for p in paths] == ["backup-20260601T000000Z-1.param",
                                       "backup-20260601T000000Z-1_2.param",
                                       "backup-20260601T000000Z-1_3.param"]


def test_armed_vehicle_refused_nothing_written(srv: BackgroundServer, tmp_path: Path) -> None:
    async def main() -> PushReport:
        async with MavlinkLink(url(srv), **FAST) as link:
            await link.wait_vehicle(5.0)
            result = await link.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            assert result == mavlink.MAV_RESULT_ACCEPTED
            await link.wait_heartbeat(30.0)  # generous: a loaded machine
            return await push(link, CAL, backup_dir=tmp_path, timeouts=T)
    before = sim_params(srv, list(CAL))
    report = run(main())
    assert report.status == "refused" and report.refused_because == "armed"
    assert "armed" in " ".join(report.messages)
    assert param_sets(srv.sim) == [] and sim_params(srv, list(CAL)) == before
    assert list(tmp_path.glob("backup-*")) == [] and report.backup_path is None
    assert {c.status for c in report.params} == {"not_written"}


def test_dry_run_works_while_armed_and_writes_nothing(srv: BackgroundServer,
                                                     tmp_path: Path) -> None:
    """A dry run writes nothing, so the vehicle's arming does not stop it."""
    async def main() -> PushReport:
        async with MavlinkLink(url(srv), **FAST) as link:
            await link.wait_vehicle(5.0)
            result = await link.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            assert result == mavlink.MAV_RESULT_ACCEPTED
            await link.wait_heartbeat(30.0)
            assert link.armed
            return await push(link, CAL, backup_dir=tmp_path, dry_run=True, timeouts=T)
    before = sim_params(srv, list(CAL))
    report = run(main())
    assert report.status == "dry_run" and report.refused_because == ""
    assert {c.status for c in report.params} <= {"differs", "same"}
    assert any(c.status == "differs" for c in report.params)
    assert param_sets(srv.sim) == [] and sim_params(srv, list(CAL)) == before
    assert list(tmp_path.iterdir()) == []  # not even a file


def test_armed_during_push_rolls_back(tmp_path: Path) -> None:
    sim = make_sim()
    sets = 0

    def arm_after_third_set(msg: Any) -> None:
        nonlocal sets
        if msg.get_type() != "PARAM_SET":
            return
        sets += 1
        if sets == 3:  # someone arms the vehicle; its next HEARTBEAT says so
            base = super(RecordingSimulator, sim).receive
            base(mavlink.MAVLink_command_long_message(
                1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 21196, 0, 0, 0, 0, 0))
            base(mavlink.MAVLink_command_long_message(
                1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, mavlink.MAVLINK_MSG_ID_HEARTBEAT,
                0, 0, 0, 0, 0, 0))

    sim.on_receive = arm_after_third_set
    with BackgroundServer(sim, listen="tcp:127.0.0.1:0", speedup=SPEEDUP) as srv:
        before = sim_params(srv, list(CAL))
        report = run(push_via(url(srv), CAL, tmp_path))
        assert report.status == "rolled_back"
        assert any("armed during the push" in m for m in report.messages)
        assert sim_params(srv, list(CAL)) == before
        written = [c.name for c in report.params if c.status == "ok"]
        assert len(written) == 3
        assert sorted(c.name for c in report.rollback) == sorted(written)
        assert all(c.status == "ok" and c.readback == before[c.name] for c in report.rollback)
        assert read_param_file(Path(str(report.backup_path))) == before


def test_unknown_name_is_silent_and_everything_rolls_back(srv: BackgroundServer,
                                                          tmp_path: Path) -> None:
    before = sim_params(srv, list(CAL))
    report = run(push_via(url(srv), {"COMPASS_NO_SUCH": 1.0, **CAL}, tmp_path))
    assert report.status == "rolled_back"
    by_name = {c.name: c for c in report.params}
    assert by_name["COMPASS_NO_SUCH"].status == "silent"
    assert by_name["COMPASS_NO_SUCH"].attempts == T.set_retries
    assert all(by_name[n].status == "ok" for n in CAL)  # written first: unknown names go last
    assert sim_params(srv, list(CAL)) == before  # values equal the backup
    assert read_param_file(Path(str(report.backup_path))) == before
    assert {c.name for c in report.rollback} == set(CAL)
    assert all(c.status == "ok" and c.readback == before[c.name] for c in report.rollback)
    assert report.in_doubt == ()


def test_dry_run_writes_nothing(srv: BackgroundServer, tmp_path: Path) -> None:
    before = sim_params(srv, list(CAL))
    report = run(push_via(url(srv), {**CAL, "COMPASS_DIA_X": 1.0, "NO_SUCH": 2.0,
                                     "CUST_ROT_ENABLE": 1.0, "CUST_ROT1_YAW": 2.0}, tmp_path,
                          dry_run=True))
    assert report.status == "dry_run"
    assert list(tmp_path.iterdir()) == [] and report.report_path is None
    assert param_sets(srv.sim) == [] and sim_params(srv, list(CAL)) == before
    status = {c.name: (c.old, c.new, c.status) for c in report.params}
    assert status["COMPASS_DIA_X"] == (1.0, 1.0, "same")
    assert status["COMPASS_OFS_X"] == (0.0, -48.25, "differs")
    assert status["NO_SUCH"] == (None, 2.0, "unknown")
    assert status["CUST_ROT1_YAW"] == (None, 2.0, "hidden")


def test_custom_orientation_with_reboot(tmp_path: Path) -> None:
    rotation = {"COMPASS_ORIENT": 101.0, "CUST_ROT_ENABLE": 1.0, "CUST_ROT1_ROLL": 1.5,
                "CUST_ROT1_PITCH": -0.75, "CUST_ROT1_YAW": 2.25, "COMPASS_OFS_X": 10.0}
    sim = make_sim()
    with BackgroundServer(sim, listen="tcp:127.0.0.1:0", speedup=SPEEDUP) as srv:
        # without --reboot: written, verified, and the report says a reboot is needed
        plain = run(push_via(url(srv), {"COMPASS_ORIENT2": 102.0, "CUST_ROT_ENABLE": 1.0,
                                        "CUST_ROT2_YAW": 3.0}, tmp_path))
        assert plain.status == "verified" and plain.needs_reboot and not plain.rebooted
        assert any("after a reboot" in m for m in plain.messages)
        assert any("hidden while CUST_ROT_ENABLE is 0" in m for m in plain.messages)
        # not asked for while hidden: first read only after CUST_ROT_ENABLE was written
        order = [(t, m.param_id) for t, s, c, m in sim.heard
                 if t in ("PARAM_SET", "PARAM_REQUEST_READ")]
        assert order.index(("PARAM_SET", "CUST_ROT_ENABLE")) < \
            order.index(("PARAM_REQUEST_READ", "CUST_ROT2_YAW"))
        assert srv.call(lambda: sim.params["STAT_BOOTCNT"]) == 1.0

        report = run(push_via(url(srv), rotation, tmp_path, reboot=True))
        assert report.status == "verified", report.messages
        assert report.needs_reboot and report.rebooted
        assert srv.call(lambda: sim.params["STAT_BOOTCNT"]) == 2.0
        assert sim_params(srv, list(rotation)) == as_f32(rotation)
        # hidden while CUST_ROT_ENABLE was 0, then shown by it: CUST_ROT1_* made the backup too
        backup = read_param_file(Path(str(report.backup_path)))
        assert backup["CUST_ROT1_ROLL"] == 0.0 and backup["COMPASS_ORIENT"] == 0.0
        reboots = [m for t, s, c, m in sim.heard if t == "COMMAND_LONG"
                   and m.command == mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN]
        assert len(reboots) == 1 and reboots[0].param1 == 1.0


# ---- lossy and broken links ------------------------------------------------------------------------

@pytest.mark.parametrize("seed, unknown", [(1, False), (2, True)])
def test_push_under_30_percent_loss_is_all_or_nothing(tmp_path: Path, seed: int,
                                                      unknown: bool) -> None:
    """30 % of the packets lost each way (UDP through the relay): the push ends verified or
    rolled back, never half-written. With an unknown name in the list the rollback itself runs
    under loss and must still restore every value."""
    lossy = PushTimeouts(heartbeat_s=5.0, read_s=1.5, read_retry_s=0.1, set_s=0.1,
                         set_retries=15, reconnect_s=5.0)
    params = {**CAL, "COMPASS_NO_SUCH": 1.0} if unknown else CAL
    with BackgroundServer(make_sim(), listen="tcp:127.0.0.1:0", speedup=SPEEDUP) as srv:
        before = sim_params(srv, list(CAL))

        async def main() -> tuple[PushReport, Relay]:
            async with Relay(srv.port, loss=0.3, seed=seed) as relay:
                report = await push_via(f"udpout:127.0.0.1:{relay.udp_port}", params, tmp_path,
                                        timeouts=lossy)
                return report, relay
        report, relay = run(main())
        assert 0.25 < relay.dropped / (relay.dropped + relay.passed) < 0.35
        after = sim_params(srv, list(CAL))
        assert report.status in (("rolled_back",) if unknown else ("verified", "rolled_back")), \
            report.messages
        if report.status == "verified":
            assert after == as_f32(CAL)
        else:
            assert after == before
            assert report.in_doubt == ()
        assert read_param_file(Path(str(report.backup_path))) == before


def test_link_lost_mid_push_rolls_back_when_it_returns(tmp_path: Path) -> None:
    with BackgroundServer(make_sim(), listen="tcp:127.0.0.1:0", speedup=SPEEDUP) as srv:
        before = sim_params(srv, list(CAL))

        async def main() -> tuple[PushReport, int]:
            async with Relay(srv.port) as relay:
                sets = 0

                def cut_after_fourth_set(msgid: int) -> None:
                    nonlocal sets
                    if msgid == mavlink.MAVLINK_MSG_ID_PARAM_SET:
                        sets += 1
                        if sets == 4:  # this one reaches the vehicle; its echo does not
                            relay.blackout(1.0)
                relay.on_to_sim = cut_after_fourth_set
                async with MavlinkLink(f"udpout:127.0.0.1:{relay.udp_port}",
                                       vehicle_timeout_s=0.4, **FAST) as link:
                    await link.wait_vehicle(5.0)
                    report = await push(link, CAL, backup_dir=tmp_path, timeouts=T)
                    return report, link.stats.reconnects
        report, reconnects = run(main())
        assert reconnects >= 1  # the silence was taken for a lost link, and it came back
        assert report.status == "rolled_back", report.messages
        fourth = report.params[3]
        assert fourth.status == "silent"
        assert fourth.name in {c.name for c in report.rollback}  # applied, though unconfirmed
        assert sim_params(srv, list(CAL)) == before


# ---- command line -------------------------------------------------------------------------------------

def cli(*argv: str) -> int:
    parser = argparse.ArgumentParser(prog="companion")
    add_push_parser(parser.add_subparsers(dest="command"))
    return run_push(parser.parse_args(["push", *argv]))


def calibration_file(path: Path, status: str = "ok") -> Path:
    doc = {"schema": "companion-calibration/1", "status": status, "compasses": [
        {"index": 1, "status": status,
         "ardupilot_params": {n: v for n, v in CAL.items() if "2" not in n}},
        {"index": 2, "status": status,
         "ardupilot_params": {n: v for n, v in CAL.items() if "2" in n}}]}
    path.write_text(json.dumps(doc))
    return path


def test_cli_push_and_exit_codes(srv: BackgroundServer, tmp_path: Path,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    cal = calibration_file(tmp_path / "calibration.json")
    assert load_push_params(cal) == CAL

    assert cli(str(cal), "--connect", url(srv), "--dry-run") == 0
    out = capsys.readouterr().out
    assert "COMPASS_OFS_X" in out and "-48.25" in out and "differs" in out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["calibration.json"]

    assert cli(str(cal), "--connect", url(srv), "--source-system", "9") == 0
    out = capsys.readouterr().out
    assert "push VERIFIED" in out and "backup:" in out
    assert any(s == 9 and c == 191 for t, s, c, m in srv.sim.heard if t == "PARAM_SET")
    assert sim_params(srv, list(CAL)) == as_f32(CAL)
    backups = list(tmp_path.glob("backup-*.param"))
    assert len(backups) == 1  # beside the calibration by default

    # the backup is a .param file: pushing it back restores the old values
    restore = tmp_path / "restore"
    assert cli(str(backups[0]), "--connect", url(srv), "--backup-dir", str(restore)) == 0
    assert sim_params(srv, ["COMPASS_OFS_X"]) == {"COMPASS_OFS_X": 0.0}
    assert len(list(restore.glob("backup-*.param"))) == 1
    capsys.readouterr()

    weak = calibration_file(tmp_path / "weak.json", status="insufficient_motion")
    assert cli(str(weak), "--connect", url(srv)) == 1
    err = capsys.readouterr().err
    assert "refused" in err and "--force" in err and len(err.strip().splitlines()) == 1
    assert cli(str(weak), "--connect", url(srv), "--force", "--dry-run") == 0
    capsys.readouterr()


@pytest.mark.parametrize("argv, says", [
    (["{cal}", "--connect", "tcp:127.0.0.1"], "bad connection"),
    (["{missing}", "--connect", "tcp:127.0.0.1:5760"], "cannot read"),
    (["{bad}", "--connect", "tcp:127.0.0.1:5760"], "not JSON"),
    (["{cal}", "--connect", "tcp:127.0.0.1:{closed}"], "cannot connect"),
    (["{cal}", "--connect", "udpin:127.0.0.1:{udp}", "--timeout", "0.3"], "no vehicle heartbeat"),
])
def test_cli_bad_input_is_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                          argv: list[str], says: str) -> None:
    cal = calibration_file(tmp_path / "calibration.json")
    (tmp_path / "bad.json").write_text("{not json")
    fill = {"cal": str(cal), "missing": str(tmp_path / "nope.json"),
            "bad": str(tmp_path / "bad.json"), "closed": str(free_port(socket.SOCK_STREAM)),
            "udp": str(free_port())}
    assert cli(*[a.format(**fill) for a in argv]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("companion: error:") and says in lines[0]
    assert "Traceback" not in captured.err and captured.out == ""


def test_companion_cli_wiring(srv: BackgroundServer, tmp_path: Path,
                              capsys: pytest.CaptureFixture[str]) -> None:
    from companion import cli as companion_cli

    cal = calibration_file(tmp_path / "calibration.json")
    assert companion_cli.main(["push", str(cal), "--connect", url(srv), "--dry-run"]) == 0
    assert "push DRY RUN" in capsys.readouterr().out
    assert companion_cli.main(["push", str(cal), "--connect", "nowhere"]) == 2
    assert capsys.readouterr().err.startswith("companion: error: bad connection 'nowhere'")
