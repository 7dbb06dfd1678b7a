"""MqttPublisher against a real mosquitto (tests/mqtt_broker.py), watched by a second client."""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import aiomqtt
import pytest

from companion.outputs.mqtt import MqttPublisher, MqttUrl, parse_mqtt_url

if TYPE_CHECKING:
    from mqtt_broker import Mosquitto

pytest_plugins = ["mqtt_broker"]  # fixtures: broker, auth_broker, tls_broker

ROOT = Path(__file__).resolve().parents[1]
PREFIX = "test"
SYSID = 7


# ---- helpers --------------------------------------------------------------------------------


def url(server: Mosquitto, userinfo: str = "", scheme: str = "mqtt") -> str:
    return f"{scheme}://{userinfo}{server.host}:{server.port}/{PREFIX}"


def watcher(server: Mosquitto, **kwargs: Any) -> aiomqtt.Client:
    return aiomqtt.Client(server.host, server.port, **kwargs)


async def until(predicate: Callable[[], bool], timeout_s: float = 5.0) -> None:
    async with asyncio.timeout(timeout_s):
        while not predicate():
            await asyncio.sleep(0.01)


async def next_message(
    client: aiomqtt.Client,
    topic: str,
    match: Callable[[Any], bool] = lambda doc: True,
    timeout_s: float = 5.0,
) -> tuple[Any, aiomqtt.Message]:
    """The next message on ``topic`` whose JSON payload satisfies ``match``."""
    async with asyncio.timeout(timeout_s):
        async for m in client.messages:
            if m.topic.matches(topic):
                doc = json.loads(m.payload)  # type: ignore[arg-type]
                if match(doc):
                    return doc, m
    raise AssertionError("message iterator ended")


async def retained(server: Mosquitto, **kwargs: Any) -> dict[str, tuple[Any, aiomqtt.Message]]:
    """What a client connecting now is given under PREFIX/# (the broker's retained messages)."""
    out: dict[str, tuple[Any, aiomqtt.Message]] = {}
    async with watcher(server, **kwargs) as c:
        await c.subscribe(f"{PREFIX}/#", qos=1)
        try:
            async with asyncio.timeout(0.3):
                async for m in c.messages:
                    out[m.topic.value] = (json.loads(m.payload), m)  # type: ignore[arg-type]
        except TimeoutError:
            pass
    return out


def topic(leaf: str) -> str:
    return f"{PREFIX}/{SYSID}/{leaf}"


# ---- URL ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("mqtt://broker", MqttUrl("broker", 1883, False, "companion")),
        ("mqtts://broker", MqttUrl("broker", 8883, True, "companion")),
        ("mqtt://broker:1884/ship", MqttUrl("broker", 1884, False, "ship")),
        ("MQTT://broker/ship/bridge/", MqttUrl("broker", 1883, False, "ship/bridge")),
        ("mqtt://u:p%40ss@10.0.0.2/x", MqttUrl("10.0.0.2", 1883, False, "x", "u", "p@ss")),
        ("mqtts://u@[::1]:9/x", MqttUrl("::1", 9, True, "x", "u")),
    ],
)
def test_parse_mqtt_url(text, expected):
    assert parse_mqtt_url(text) == expected


@pytest.mark.parametrize(
    "text", ["http://broker", "broker:1883", "mqtt://", "mqtt://h/a/+/b", "mqtt://h/#",
             "mqtt://u:hunter2@h:99999/x", "mqtt://u:hunter2@h/x?y=1",
             "mqtt://u:hun#ter2@h/x", "mqtt://u:hunter2@/x", "ftp://u:hunter2@h/x"],
)
def test_bad_mqtt_url(text):
    with pytest.raises(ValueError) as info:
        parse_mqtt_url(text)
    assert "hunter2" not in str(info.value)


def test_password_is_not_shown():
    u = parse_mqtt_url("mqtt://bridge:hunter2@h/x")
    assert "hunter2" not in repr(u) and "hunter2" not in u.redacted()
    assert u.redacted() == "mqtt://bridge:***@h:1883/x"


# ---- publishing -----------------------------------------------------------------------------


def test_heading_status_and_calibration_arrive(broker):
    heading = {
        "time": 1767225600.25,
        "compasses": [
            {"index": 0, "heading_mag_deg": 101.3, "heading_true_deg": 108.4,
             "predicted_error_deg": 0.42},
            {"index": 1, "heading_mag_deg": 99.8, "heading_true_deg": math.nan,
             "predicted_error_deg": 1.5},
        ],
    }
    calibration = {"schema": "companion.calibration/1", "compasses": [{"index": 0}]}

    async def main():
        async with watcher(broker) as sub:
            await sub.subscribe(f"{PREFIX}/#", qos=1)
            async with MqttPublisher(url(broker), sysid=SYSID) as pub:
                online, m_online = await next_message(sub, topic("status"))
                assert pub.connected
                pub.heading(heading)
                got, m_heading = await next_message(sub, topic("heading"))
                pub.calibration(calibration)
                cal, m_cal = await next_message(sub, topic("calibration"))
                pub.status({"state": "COLLECTING", "samples": 12})
                status, m_status = await next_message(sub, topic("status"))
            offline, m_offline = await next_message(sub, topic("status"))
            return pub, [(online, m_online), (got, m_heading), (cal, m_cal), (status, m_status),
                         (offline, m_offline)]

    pub, msgs = asyncio.run(main())
    (online, _), (got, m_heading), (cal, m_cal), (status, _), (offline, _) = msgs
    assert online == {"state": "online"}
    assert got["time"] == heading["time"]
    assert got["compasses"][0] == heading["compasses"][0]
    assert got["compasses"][1]["heading_true_deg"] is None  # NaN -> null, still valid JSON
    assert m_heading.qos == 0 and not m_heading.retain
    assert cal == calibration and m_cal.qos == 1
    assert status == {"state": "COLLECTING", "samples": 12}
    assert offline == {"state": "offline"}  # a clean close says so; the will would not
    assert pub.counters.headings_published == 1 and pub.counters.headings_dropped == 0
    assert pub.counters.connects == 1 and not pub.connected


def test_calibration_and_status_are_retained(broker):
    calibration = {"schema": "companion.calibration/1", "earth_field_mG": [200.0, -10.0, 430.0]}

    async def main():
        async with MqttPublisher(url(broker), sysid=SYSID) as pub:
            pub.calibration(calibration)
            pub.status({"state": "READY"})
            await until(lambda: pub.connected and pub.counters.retained_published >= 2)
            await asyncio.sleep(0.1)
            return await retained(broker)  # a client arriving later

    later = asyncio.run(main())
    assert set(later) == {topic("calibration"), topic("status")}  # no heading retained
    cal, m_cal = later[topic("calibration")]
    status, m_status = later[topic("status")]
    assert cal == calibration and m_cal.retain and m_cal.qos == 1
    assert status == {"state": "READY"} and m_status.retain


CHILD = """
import asyncio, sys
from companion.outputs.mqtt import MqttPublisher

async def main():
    async with MqttPublisher(sys.argv[1], sysid=int(sys.argv[2])) as pub:
        pub.status({"state": "COLLECTING"})
        await asyncio.sleep(60)

asyncio.run(main())
"""


def test_last_will_when_the_publisher_dies(broker):
    async def main():
        async with watcher(broker) as sub:
            await sub.subscribe(f"{PREFIX}/#", qos=1)
            env = {**os.environ, "PYTHONPATH": str(ROOT)}
            child = await asyncio.create_subprocess_exec(
                sys.executable, "-c", CHILD, url(broker), str(SYSID), cwd=ROOT, env=env)
            try:
                await next_message(sub, topic("status"), lambda d: d["state"] == "COLLECTING",
                                   timeout_s=10)
                child.kill()  # SIGKILL: no DISCONNECT, no goodbye
                t0 = time.monotonic()
                will, m = await next_message(sub, topic("status"),
                                             lambda d: d["state"] == "offline")
                return will, m, time.monotonic() - t0
            finally:
                if child.returncode is None:
                    child.kill()
                await child.wait()

    will, m, delay_s = asyncio.run(main())
    assert will == {"state": "offline"} and m.qos == 1
    assert delay_s < 2.0
    later = asyncio.run(retained(broker))
    status, m_status = later[topic("status")]
    assert status == {"state": "offline"} and m_status.retain


def test_broker_loss_never_blocks_and_reconnect_republishes(broker):
    async def main():
        calls_s: list[float] = []

        def timed(f: Callable[[], None]) -> None:
            t0 = time.perf_counter()
            f()
            calls_s.append(time.perf_counter() - t0)

        async with MqttPublisher(url(broker), sysid=SYSID) as pub:
            pub.calibration({"version": 1})
            pub.status({"state": "COLLECTING"})
            await until(lambda: pub.connected and pub.counters.retained_published >= 2)
            published_before = pub.counters.headings_published

            broker.stop()
            # 1.5 s at 100 Hz with the broker gone, and a new calibration and status meanwhile.
            for i in range(150):
                timed(lambda i=i: pub.heading({"time": float(i), "heading_mag_deg": 1.0}))
                if i == 75:
                    timed(lambda: pub.calibration({"version": 2}))
                    timed(lambda: pub.status({"state": "READY"}))
                await asyncio.sleep(0.01)
            was_connected = pub.connected
            dropped = pub.counters.headings_dropped

            broker.start()  # same port, empty: no retained messages survive the restart
            await until(lambda: pub.connected, timeout_s=12)
            await until(lambda: not pub.pending)
            await asyncio.sleep(0.1)
            later = await retained(broker)
            pub.heading({"time": 999.0})
            await until(lambda: pub.counters.headings_published > published_before)
            return calls_s, was_connected, dropped, later, pub

    calls_s, was_connected, dropped, later, pub = asyncio.run(main())
    assert max(calls_s) < 0.005, max(calls_s)
    assert not was_connected
    assert dropped >= 100  # most of the 150 headings, all after the loss was noticed
    assert pub.counters.disconnects == 1 and pub.counters.connects == 2
    assert later[topic("calibration")][0] == {"version": 2}
    assert later[topic("status")][0] == {"state": "READY"}


def test_wrong_password_is_counted_right_password_works(auth_broker, caplog):
    caplog.set_level(logging.DEBUG, logger="companion")
    user, password = auth_broker.username, auth_broker.password

    async def main():
        async with MqttPublisher(url(auth_broker), sysid=SYSID, username=user,
                                 password="wrong-" + password) as bad:
            await until(lambda: bad.counters.connect_failures >= 2, timeout_s=5)
            t0 = time.perf_counter()
            bad.heading({"time": 1.0})
            bad.status({"state": "COLLECTING"})
            call_s = time.perf_counter() - t0
            assert not bad.connected

        good_url = url(auth_broker, f"{user}:{password}@")
        async with MqttPublisher(good_url, sysid=SYSID) as good:
            good.status({"state": "READY"})
            await until(lambda: good.connected and not good.pending)
            later = await retained(auth_broker, username=user, password=password)
        return bad, call_s, good, later

    bad, call_s, good, later = asyncio.run(main())
    assert bad.counters.connects == 0 and bad.counters.headings_dropped == 1
    assert call_s < 0.005
    assert good.counters.connects == 1 and good.counters.connect_failures == 0
    assert later[topic("status")][0] == {"state": "READY"}
    assert "cannot connect" in caplog.text and user in caplog.text
    assert password not in caplog.text


def test_tls(tls_broker):
    async def main():
        async with MqttPublisher(url(tls_broker, scheme="mqtts"), sysid=SYSID,
                                 tls_ca=str(tls_broker.ca_file)) as pub:
            pub.status({"state": "READY"})
            await until(lambda: pub.connected and not pub.pending)
            return pub

    pub = asyncio.run(main())
    assert pub.counters.connects == 1 and pub.counters.retained_published >= 1
    with pytest.raises(ValueError, match="mqtts"):
        MqttPublisher(url(tls_broker), sysid=SYSID, tls_ca=str(tls_broker.ca_file))


def test_untrusted_certificate_is_refused_without_crash(tls_broker):
    async def main():
        async with MqttPublisher(url(tls_broker, scheme="mqtts"), sysid=SYSID) as pub:
            await until(lambda: pub.counters.connect_failures >= 1)
            return pub

    pub = asyncio.run(main())
    assert pub.counters.connects == 0


def test_the_callers_exception_comes_out_unwrapped(broker):
    async def main():
        async with MqttPublisher(url(broker), sysid=SYSID) as pub:
            await until(lambda: pub.connected)
            raise KeyError("mine")

    with pytest.raises(KeyError, match="mine"):
        asyncio.run(main())
    assert asyncio.run(retained(broker))[topic("status")][0] == {"state": "offline"}


def test_the_mqtt_password_is_not_in_the_run_configs_repr():
    from companion.service import RunConfig

    cfg = RunConfig(endpoint="tcp:127.0.0.1:5760", mqtt_password="hunter2-secret")
    assert cfg.mqtt_password == "hunter2-secret"
    assert "hunter2-secret" not in repr(cfg) and "hunter2-secret" not in str(cfg)
