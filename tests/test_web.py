"""The web page in a real headless browser: Debian's chromium driven by selenium through the
system's /usr/bin/chromedriver (nothing downloaded; the browser may reach 127.0.0.1 only).

Live: ``companion sitl`` and ``companion run --config companion.toml --http ...`` as real
processes over real sockets; the page must fill and change without a reload, and a push from it
is refused while armed and with a wrong token, and verified when disarmed with the token.
Report: ``report.html`` of a replay opened from the disk with no server, its figures those of
calibration.json. Screenshots go to the test's tmp dir (and, to look at them, to the folder
named by COMPANION_SCREENSHOTS when it is set)."""

from __future__ import annotations

import asyncio
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from companion import config
from companion.cli import build_parser
from companion.outputs import views, web

CHROMEDRIVER, CHROMIUM = Path("/usr/bin/chromedriver"), Path("/usr/bin/chromium")
SHOTS = Path(os.environ.get("COMPANION_SCREENSHOTS", "")) \
    if os.environ.get("COMPANION_SCREENSHOTS") else None
TOKEN = "t0ken-for-the-test"
WAIT_S = 40.0  # generous: a loaded 2-core machine
ROOT = Path(__file__).resolve().parents[1]
# simulated s per wall s, and the streams asked for: 200 messages/s a stream, which the live
# loop keeps up with on a loaded 2-core machine (nothing dropped after the start)
SPEEDUP, RATE_HZ = 20.0, 10.0
# the page's push is tested as soon as a calibration is READY (the vehicle's predicted error of
# each compass within --max-predicted-error-deg, 1°): the push limit is that, not the default
# 0.1°, which moderate_turn's compasses reach only after many minutes of sailing
PUSH_LIMIT_DEG = 1.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --- pure parts ------------------------------------------------------------------------------

@pytest.mark.parametrize("text, bind", [("8080", ("127.0.0.1", 8080)),
                                        ("0.0.0.0:80", ("0.0.0.0", 80)),
                                        ("[::1]:9000", ("::1", 9000))])
def test_bind_defaults_to_loopback(text, bind):
    assert web.parse_bind(text) == bind


@pytest.mark.parametrize("text", ["host:port", "70000", ""])
def test_bad_bind_is_one_line(text):
    with pytest.raises(ValueError, match="--http"):
        web.parse_bind(text)


def test_config_file_then_command_line_overrides(tmp_path):
    path = tmp_path / "companion.toml"
    path.write_text('[run]\nconnect = "tcp:127.0.0.1:5760"\nhttp = "8080"\npush = true\n'
                    'solve-period-s = 2\nstate_dir = "/var/lib/companion"\n')
    p = build_parser()
    args = p.parse_args(["run", *config.expand(["--config", str(path), "--http", "9090"],
                                               p.run_parser)])
    assert args.connect == "tcp:127.0.0.1:5760" and args.push and args.solve_period_s == 2.0
    assert args.http == "9090" and args.state_dir == Path("/var/lib/companion")


def test_the_example_config_file_is_valid():
    p = build_parser()
    args = p.parse_args(["run", *config.expand(["--config", str(ROOT / "contrib" /
                                                                  "companion.toml")],
                                               p.run_parser)])
    assert args.connect and args.http == "0.0.0.0:8080" and args.state_dir


@pytest.mark.parametrize("body, what", [("bogus = 1", "unknown option 'bogus'"),
                                        ("push = 3", "push takes true or false"),
                                        ("http = [1]", "http takes a string"),
                                        ("http = ", "not TOML")])
def test_bad_config_is_one_line_naming_the_key(tmp_path, capsys, body, what):
    from companion.cli import main

    path = tmp_path / "c.toml"
    path.write_text(body + "\n")
    assert main(["run", "--config", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert what in err and str(path) in err and "\n" not in err


def test_coverage_counts_and_words():
    heading = np.repeat(np.arange(0.0, 180.0, 10.0), 10)  # 000-180 only
    roll = np.tile(np.linspace(-8.0, 8.0, 10), 18)
    pitch = np.zeros_like(heading)  # never pitched
    cov = views.coverage(heading, roll, pitch)
    counts = np.array(cov["counts"])
    assert counts.shape == (3, 3, 12) and counts.sum() == 180 and cov["samples"] == 180
    assert cov["cells_with_samples"] == 6 * 3  # 6 sectors × 3 roll bands × pitch level only
    assert "headings not yet sailed: 180–000°" in cov["missing"]
    assert "no pitch bow down beyond 1°" in cov["missing"]
    assert "no pitch bow up beyond 1°" in cov["missing"]
    assert not any("heel" in m for m in cov["missing"])


def test_live_rows_agree_with_the_calibration_in_use_at_once():
    """Each live document takes the headings at the latest samples under the calibration in use
    then: right after a solve is accepted, before any new message, compass 1's predicted error
    is the calibration's (it was the last published heading's, from before: '—' beside READY).
    A push with nothing to write is not offered, and says why."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    import sitl
    from companion.link.mavlink import MavlinkLink
    from companion.live import Collector
    from companion.pipeline import Settings
    from companion.vehicle_params import push_selection
    from sitl.server import request_logging_rates

    sim = sitl.Simulator(sitl.load_scenario("moderate_turn"), seed=1)
    collector = Collector(Settings(), source=(1, 1))
    collector.set_params(sim.params.snapshot())
    page = web.WebOutput("0", token=TOKEN, endpoint="sim", collector=collector,
                         link=MavlinkLink("tcp:127.0.0.1:9"),  # never opened: no vehicle
                         push=None, selection=lambda cal: push_selection(cal.compasses, 0.1))
    request_logging_rates(sim, 10.0, 5.0)
    parser = mavlink2.MAVLink(None)
    while sim.elapsed_s < 360.0:  # 180 s straight, then 180 s of the turn
        packets = sim.advance(5.0)
        for (t_us, _), msg in zip(packets, parser.parse_buffer(b"".join(p for _, p in packets))):
            msg._timestamp = t_us * 1e-6  # arrival, as the service stamps it
            collector.take(msg)
        collector.flush()
    before = {r["index"]: r for r in page.live()["compasses"]}
    assert set(before) == {1, 2} and before[1]["status"] == "collecting"
    assert math.isnan(before[1]["predicted_error_deg"]) and not before[1]["calibrated"]
    cal = collector.solve()  # accepted; no message taken since
    assert cal.status == "ok"
    doc = page.live()
    for row in doc["compasses"]:
        r = next(r for r in cal.compasses if r.index == row["index"])
        expected_deg = r.observability.predicted_heading_error_deg
        assert row["calibrated"] and row["status"] == "ok"
        assert row["predicted_error_deg"] == pytest.approx(expected_deg, abs=1e-9)
        assert row["heading_mag_deg"] == pytest.approx(
            collector.heading(row["index"]).heading_mag_deg, abs=1e-9)
        assert f"{expected_deg:.3f}°" in row["reason"]
    push = doc["push"]
    assert not push["allowed"] and push["count"] == 0
    assert push["why"].startswith("nothing to push: compass 1: ")
    assert "above the push limit 0.1°" in push["why"]


# --- the browser -----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def browser():
    if not (CHROMEDRIVER.exists() and CHROMIUM.exists()):
        pytest.skip("needs Debian's chromium and chromium-driver (apt-get install chromium "
                    "chromium-driver; .ci/run does)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    os.environ["SE_OFFLINE"] = "true"  # Selenium Manager: never fetch a driver or a browser
    opts = webdriver.ChromeOptions()
    opts.binary_location = str(CHROMIUM)
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--window-size=1300,2300", "--no-first-run", "--disable-sync",
                "--disable-background-networking", "--disable-component-update",
                "--disable-default-apps", "--disable-extensions",
                # anything but this machine is unreachable
                "--proxy-server=http://127.0.0.1:9", "--proxy-bypass-list=127.0.0.1",
                "--host-resolver-rules=MAP * ~NOTFOUND , EXCLUDE 127.0.0.1"):
        opts.add_argument(arg)
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=opts)
    driver.set_page_load_timeout(WAIT_S)
    yield driver
    driver.quit()


def shot(driver, tmp_path: Path, name: str) -> Path:
    path = tmp_path / name
    driver.save_screenshot(str(path))
    if SHOTS is not None and SHOTS.is_dir():
        shutil.copy(path, SHOTS / name)
    return path


def wait(driver, predicate, what: str, timeout_s: float = WAIT_S):
    from selenium.common.exceptions import TimeoutException
    from selenium.webdriver.support.ui import WebDriverWait

    try:
        return WebDriverWait(driver, timeout_s, poll_frequency=0.2).until(
            lambda d: predicate(d))
    except TimeoutException:
        raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}") from None


def text(driver, css: str) -> str:
    """The text of the first element matching ``css`` (read in one go: the page rebuilds its
    tables on every update, so a found element may be gone a moment later)."""
    return driver.execute_script(
        "const e = document.querySelector(arguments[0]); return e ? e.textContent : ''", css)


def degrees(driver, css: str) -> float | None:
    """The number of degrees the element shows (None: '—' or nothing yet)."""
    try:
        return float(text(driver, css).rstrip("°"))
    except ValueError:
        return None


def count(driver, css: str) -> int:
    return driver.execute_script("return document.querySelectorAll(arguments[0]).length", css)


def updates(driver) -> int:
    return int(driver.execute_script("return document.getElementById('updated').dataset.updates"))


def listening(proc: subprocess.Popen, port: int) -> None:
    """Until ``proc`` accepts connections on ``port``."""
    deadline = time.monotonic() + WAIT_S
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=2).close()
            return
        except OSError:
            if time.monotonic() > deadline or proc.poll() is not None:
                proc.kill()
                raise AssertionError(f"the simulator never listened on port {port}") from None
            time.sleep(0.1)


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """``companion sitl`` and ``companion run`` from a config file, as processes."""
    tmp = tmp_path_factory.mktemp("live")
    sim_port, http_port = free_port(), free_port()
    env = {**os.environ, "MAVLINK20": "1"}
    sim = subprocess.Popen([sys.executable, "-m", "companion", "sitl", "--scenario",
                            "moderate_turn", "--listen", f"tcp:127.0.0.1:{sim_port}",
                            "--speedup", str(SPEEDUP), "--seed", "3"], cwd=ROOT, env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    listening(sim, sim_port)  # (slow to start on a loaded machine: companion run would exit)
    cfg = tmp / "companion.toml"
    cfg.write_text(f'[run]\nconnect = "tcp:127.0.0.1:{sim_port}"\nhttp = "{http_port}"\n'
                   f'http-token = "the config file\'s, overridden"\nsolve-period-s = 1\n'
                   f'rate-hz = {RATE_HZ}\npush-limit-deg = {PUSH_LIMIT_DEG}\n'
                   f'backup-dir = "{tmp / "backups"}"\n')
    run = subprocess.Popen([sys.executable, "-m", "companion", "run", "--config", str(cfg),
                            "--http-token", TOKEN], cwd=ROOT, env=env,
                           stdout=open(tmp / "run.log", "w"), stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{http_port}/"
    try:
        deadline = time.monotonic() + WAIT_S
        while True:
            try:
                with urllib.request.urlopen(url + "api/state", timeout=2) as r:
                    state = json.load(r)
                break
            except OSError:
                if time.monotonic() > deadline or run.poll() is not None:
                    raise AssertionError("the page never came up: "
                                         + (tmp / "run.log").read_text()[-2000:])
                time.sleep(0.2)
        assert state["mode"] == "live"
        yield {"url": url, "vehicle": f"tcp:127.0.0.1:{sim_port}", "tmp": tmp}
    finally:
        for p in (run, sim):
            p.terminate()
        for p in (run, sim):
            try:
                p.wait(60)  # a push in progress finishes or rolls back first
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def command_vehicle(endpoint: str, arm: bool) -> None:
    """Arm (forced, as a pilot would) or disarm the simulated vehicle over its own MAVLink."""
    from companion.link.mavlink import MavlinkLink

    async def go() -> None:
        async with MavlinkLink(endpoint, source_system=250) as link:
            await link.wait_vehicle(WAIT_S)
            await link.command_long(400, 1.0 if arm else 0.0, 21196.0 if arm else 0.0,
                                    timeout_s=5.0)

    asyncio.run(go())


def test_live_page_fills_and_changes_without_reload(browser, live, tmp_path):
    browser.get(live["url"])
    browser.execute_script("window.__sameDocument = 'yes'")
    wait(browser, lambda d: text(d, "#compasses tr[data-key='1'] .hdg-mag").endswith("°"),
         "a compensated heading of compass 1")
    first = text(browser, "#compasses tr[data-key='1'] .hdg-mag")
    seen = updates(browser)
    wait(browser, lambda d: text(d, "#compasses tr[data-key='1'] .hdg-mag") != first
         and updates(d) > seen + 2, "the heading to change")
    assert browser.execute_script("return window.__sameDocument") == "yes"  # no reload
    # link health: the streams asked for arrive at their rates (simulated time runs faster)
    wait(browser, lambda d: text(d, "#link-rates tr[data-key='RAW_IMU'] td.num") != "",
         "stream rates")
    raw_hz = float(text(browser, "#link-rates tr[data-key='RAW_IMU'] td.num").split()[0])
    assert RATE_HZ * SPEEDUP * 0.3 < raw_hz < RATE_HZ * SPEEDUP * 1.5, raw_hz
    assert "EKF yaw" in text(browser, "#reference")
    # a calibration arrives: card, coverage and residual figures; READY in the history
    wait(browser, lambda d: count(d, "#card-1 svg") and "READY" in text(d, "#history"),
         "the first calibration")
    cells = text(browser, "#coverage-1 h3")
    assert "of 108 cells have samples" in cells and int(cells.split()[2]) > 0
    assert count(browser, "#residual-1 svg path")
    assert count(browser, "#params-1 tr[data-key='COMPASS_OFS_X']")
    # the heading of compass 1 calibrated: its predicted errors (the companion's, the vehicle's
    # after a push) fill in once a heading under the calibration is shown
    row = "#compasses tr[data-key='1']"
    wait(browser, lambda d: degrees(d, f"{row} .pred") is not None
         and degrees(d, f"{row} .vpred") is not None, "the predicted errors of compass 1")
    predicted_deg = degrees(browser, f"{row} .pred")
    assert 0.0 < predicted_deg <= 1.0 and 0.0 < degrees(browser, f"{row} .vpred") <= 1.0
    reason = text(browser, f"{row} .reason")
    assert text(browser, f"{row} .status") == "ok" and reason.startswith("predicted "), reason
    assert abs(float(reason.split()[1].rstrip("°")) - predicted_deg) < 0.0015, reason
    # nothing came from anywhere but this server
    names = browser.execute_script(
        "return performance.getEntriesByType('resource').map(e => e.name)")
    assert all(n.startswith(live["url"]) for n in names), names
    shot(browser, tmp_path, "live-page.png")


def test_push_refused_while_armed_and_with_a_wrong_token_verified_disarmed(browser, live,
                                                                           tmp_path):
    from selenium.webdriver.common.by import By

    browser.get(live["url"])
    button = lambda d: d.find_element(By.ID, "push-button")  # noqa: E731
    wait(browser, lambda d: button(d).is_enabled(), "the push button (a calibration, disarmed)")
    command_vehicle(live["vehicle"], arm=True)
    wait(browser, lambda d: text(d, "#armed") == "ARMED" and not button(d).is_enabled(),
         "the page to show the vehicle armed, read-only")
    assert "armed" in text(browser, "#push-why")
    # the server refuses too, token or not (the page's own call, without the disabled button)
    browser.execute_script("window.companionPush(arguments[0])", TOKEN)
    wait(browser, lambda d: text(d, "#push-result") == "refused: the vehicle is armed: read-only",
         "the armed refusal")
    browser.execute_script("document.getElementById('params').scrollIntoView()")
    shot(browser, tmp_path, "push-refused-armed.png")
    command_vehicle(live["vehicle"], arm=False)
    wait(browser, lambda d: text(d, "#armed") == "disarmed" and button(d).is_enabled(),
         "the page to show the vehicle disarmed")
    for token, expected, timeout_s in (("not-the-token", "refused: wrong token", WAIT_S),
                                       (TOKEN, "verified: parameters written and read back",
                                        120.0)):
        field = browser.find_element(By.ID, "push-token")
        field.clear()
        field.send_keys(token)
        button(browser).click()
        wait(browser, lambda d: _alert(d), "the confirmation")
        assert "Write" in browser.switch_to.alert.text
        browser.switch_to.alert.accept()
        wait(browser, lambda d: text(d, "#push-result") == expected, expected, timeout_s)
    wait(browser, lambda d: text(d, "#state") == "VERIFIED", "VERIFIED on the page")
    browser.execute_script("document.getElementById('params').scrollIntoView()")
    assert len(list((live["tmp"] / "backups").glob("backup-*.param"))) == 1
    shot(browser, tmp_path, "push-verified.png")


def deg3(value: float | None) -> str:
    """As the page writes a figure of calibration.json (null: not known)."""
    return "—" if value is None else f"{value:.3f}°"


def _alert(driver) -> bool:
    from selenium.common.exceptions import NoAlertPresentException

    try:
        driver.switch_to.alert.text
        return True
    except NoAlertPresentException:
        return False


def test_report_opens_offline_with_the_figures_of_calibration_json(browser, tmp_path):
    from companion import cli
    from sitl.server import generate_tlog

    tlog, out = tmp_path / "mt.tlog", tmp_path / "out"
    # 180 s straight, then 300 s of the turn (240° of headings) at 10 Hz: ok under the honest
    # prediction (0.26°)
    generate_tlog("moderate_turn", tlog, 480.0, seed=1, rate_hz=10.0)
    assert cli.main(["replay", str(tlog), "--out", str(out), "-q"]) == 0
    page = out / "report.html"
    assert page.exists()
    doc = json.loads((out / "calibration.json").read_text())
    # the vehicle's own predicted error, where calibration.json has it (a newer schema)
    doc["compasses"][0]["vehicle_predicted_heading_error_deg"] = 1.25
    (out / "calibration.json").write_text(json.dumps(doc))
    page.unlink()
    assert cli.main(["report", str(out)]) == 0  # the same page, from the folder alone
    browser.get(page.as_uri())  # from the disk: no server
    wait(browser, lambda d: count(d, "#card-1 svg"), "the card")
    for c in doc["compasses"]:
        row = f"#compasses tr[data-key='{c['index']}']"
        o, f = c["observability"], c["fit"]
        assert text(browser, f"{row} .pred") == deg3(o["predicted_heading_error_deg"])
        assert text(browser, f"{row} .rms-before") == deg3(f["heading_rms_before_deg"])
        assert text(browser, f"{row} .rms-after") == deg3(f["heading_rms_after_deg"])
        assert text(browser, f"{row} .terr") == deg3(c["true_heading_error_deg"])
        assert text(browser, f"{row} .samples") == str(f["samples_used"])
        assert text(browser, f"{row} .vpred") == deg3(
            c.get("vehicle_predicted_heading_error_deg"))  # 1.250° for compass 1, else —
        for name, value in c["ardupilot_params"].items():
            cell = f"#params-{c['index']} tr[data-key='{name}'] .wanted"
            assert text(browser, cell) == f"{value:.6f}", name
        coefficients = text(browser, f"#card-{c['index']} .coefficients")
        assert f"B {c['deviation_coefficients_deg']['B']:.2f}°" in coefficients
    assert doc["status"] in text(browser, "#state")
    assert browser.execute_script(
        "return performance.getEntriesByType('resource').length") == 0  # nothing fetched
    shot(browser, tmp_path, "report-page.png")
