"""A real mosquitto for tests: ``from tests.mqtt_broker import broker, auth_broker``.

Each fixture starts ``mosquitto -c <tmp_path>/mosquitto.conf`` on a free loopback port, waits
until the port accepts connections, yields a :class:`Mosquitto` (``host, port = broker``) and
terminates it. ``stop()`` / ``start()`` restart it on the same port (no persistence, so retained
messages are lost on a restart, as after a broker crash). ``auth_broker`` refuses anonymous
clients and knows one user, its ``username`` / ``password`` (``mosquitto_passwd -b -c``);
``tls_broker`` speaks TLS only, with a self-signed certificate for 127.0.0.1 made by ``openssl``
(its ``ca_file`` is the certificate to trust).
A missing mosquitto fails the test with what to install (``make test`` installs it when it can):
the broker is a real component, never silently skipped.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

USERNAME = "bridge"
PASSWORD = "s3cret-Pa55"
START_TIMEOUT_S = 30.0  # a loaded 2-core machine: generous, returns as soon as it listens


def _which(name: str) -> str | None:
    return shutil.which(name) or shutil.which(name, path="/usr/sbin:/usr/bin:/usr/local/sbin")


def _require(*names: str) -> None:
    """Fail (not skip) with one line naming what to install."""
    missing = [n for n in names if _which(n) is None]
    if missing:
        pytest.fail(f"{', '.join(missing)} not found (in PATH or /usr/sbin): install it "
                    "(Debian: apt-get install mosquitto openssl)", pytrace=False)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Mosquitto:
    """One mosquitto process on 127.0.0.1:port; iterable as ``(host, port)``."""

    config: Path
    port: int
    host: str = "127.0.0.1"
    ca_file: Path | None = None
    username: str | None = None
    password: str | None = None
    log_path: Path = field(init=False)
    proc: subprocess.Popen[bytes] | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        self.log_path = self.config.with_suffix(".log")

    def __iter__(self) -> Iterator[str | int]:
        return iter((self.host, self.port))

    def start(self) -> None:
        assert self.proc is None, "already running"
        binary = _which("mosquitto")
        assert binary is not None
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen([binary, "-c", str(self.config)], stdout=log, stderr=log)
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"mosquitto exited: {self.log_path.read_text()[-2000:]}")
            try:
                socket.create_connection((self.host, self.port), timeout=0.2).close()
                return
            except OSError:
                time.sleep(0.02)
        self.stop()
        raise RuntimeError(f"mosquitto did not listen on {self.port}: {self.log_path.read_text()}")

    def stop(self) -> None:
        if self.proc is None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.proc = None


def _config(tmp_path: Path, port: int, *extra: str) -> Path:
    lines = [
        f"listener {port} 127.0.0.1",
        "persistence false",
        "log_dest stderr",
        "log_type error",
        "log_type warning",
        "log_type notice",
        *extra,
    ]
    if os.geteuid() == 0:  # else mosquitto drops to user "mosquitto", who cannot read tmp_path
        lines.append("user root")
    path = tmp_path / "mosquitto.conf"
    path.write_text("\n".join(lines) + "\n")
    return path


def _run(config: Path, port: int, **kwargs: Any) -> Iterator[Mosquitto]:
    server = Mosquitto(config, port, **kwargs)
    server.start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture
def broker(tmp_path: Path) -> Iterator[Mosquitto]:
    """Anonymous mosquitto on a free loopback port."""
    _require("mosquitto")
    port = free_port()
    yield from _run(_config(tmp_path, port, "allow_anonymous true"), port)


@pytest.fixture
def auth_broker(tmp_path: Path) -> Iterator[Mosquitto]:
    """mosquitto that accepts only USERNAME / PASSWORD."""
    _require("mosquitto", "mosquitto_passwd")
    tool = _which("mosquitto_passwd")
    assert tool is not None
    passwd = tmp_path / "passwd"
    subprocess.run([tool, "-b", "-c", str(passwd), USERNAME, PASSWORD], check=True,
                   capture_output=True)
    passwd.chmod(0o600)
    port = free_port()
    config = _config(tmp_path, port, "allow_anonymous false", f"password_file {passwd}")
    yield from _run(config, port, username=USERNAME, password=PASSWORD)


@pytest.fixture
def tls_broker(tmp_path: Path) -> Iterator[Mosquitto]:
    """Anonymous mosquitto speaking TLS only; trust ``ca_file`` (self-signed, CN 127.0.0.1)."""
    _require("mosquitto", "openssl")
    openssl = _which("openssl")
    assert openssl is not None
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(
        [openssl, "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
         "-keyout", str(key), "-out", str(cert), "-subj", "/CN=127.0.0.1",
         "-addext", "subjectAltName=IP:127.0.0.1,DNS:localhost"],
        check=True, capture_output=True,
    )
    port = free_port()
    config = _config(tmp_path, port, "allow_anonymous true", f"certfile {cert}", f"keyfile {key}")
    yield from _run(config, port, ca_file=cert)
