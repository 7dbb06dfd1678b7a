"""``companion run --state-dir``: killed with SIGKILL while collecting, restarted on the same
directory, it has every sample it had committed, and never uses a damaged state file.

The simulator serves MAVLink over TCP on its own thread (BackgroundServer, 40× real time); the
companion runs as a real process (``python -m companion run``) and is killed at random moments
after a state save. What is on disk after the kill is what was committed: samples.npz is only
ever replaced whole (temporary file, fsync, rename, fsync of the directory).
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import sitl
from companion.service import _ARRAYS

SPEEDUP = 40.0
REPO = Path(__file__).resolve().parents[1]


def companion_run(port: int, state_dir: Path, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "companion", "run", "--connect", f"tcp:127.0.0.1:{port}",
         "--state-dir", str(state_dir), "--solve-period-s", "0.3", *extra],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def version(path: Path) -> tuple[int, int] | None:
    """Which save ``path`` is (each renames a new file over it: inode and time of writing)."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return st.st_ino, st.st_mtime_ns


def saves_seen(path: Path, n: int, old: tuple[int, int] | None,
               timeout_s: float = 120.0) -> None:  # generous: a loaded machine
    """Wait until ``path`` has been saved ``n`` times since version ``old``."""
    seen = {old}
    deadline = time.monotonic() + timeout_s
    while len(seen - {old, None}) < n:
        assert time.monotonic() < deadline, f"only {len(seen - {old, None})} saves of {path}"
        seen.add(version(path))
        time.sleep(0.01)


def committed(path: Path) -> dict[int, dict[str, np.ndarray]]:
    """The samples in a state file, by compass (np.load raises on a damaged one)."""
    with np.load(path) as z:
        return {i: {name: z[f"c{i}_{name}"] for name in _ARRAYS} for i in (1, 2, 3)
                if f"c{i}_t_s" in z}


def keys(arrays: dict[str, np.ndarray]) -> np.ndarray:
    return arrays["boot"] * 1e9 + arrays["t_s"]


def contains(outer: dict[str, np.ndarray], inner: dict[str, np.ndarray]) -> bool:
    """Every sample of ``inner`` is in ``outer``, with the same values."""
    where = {k: j for j, k in enumerate(keys(outer).tolist())}
    rows = [where.get(k) for k in keys(inner).tolist()]
    if None in rows:
        return False
    return all(np.array_equal(outer[name][rows], inner[name]) for name in _ARRAYS)


def test_sigkill_during_collection_loses_nothing_committed(tmp_path):
    state = tmp_path / "state"
    rng = random.Random(7)
    sim = sitl.Simulator(sitl.load_scenario("moderate_turn"), seed=2)
    history: list[dict[int, dict[str, np.ndarray]]] = []
    with sitl.BackgroundServer(sim, listen="tcp:127.0.0.1:0", speedup=SPEEDUP) as srv:
        for _ in range(2):  # run, and kill -9 at a random moment after two saves
            old = version(state / "samples.npz")
            proc = companion_run(srv.port, state)
            try:
                saves_seen(state / "samples.npz", 2, old)
                time.sleep(rng.uniform(0.0, 0.4))
                os.kill(proc.pid, signal.SIGKILL)
            finally:
                proc.kill()
                out, err = proc.communicate(timeout=10)
            assert proc.returncode == -signal.SIGKILL
            after = committed(state / "samples.npz")  # loads: never a half-written file
            assert set(after) == {1, 2} and all(len(a["t_s"]) >= 200 for a in after.values())
            if history:  # each run began with everything committed before, and kept it
                assert f"resumed with {sum(len(a['t_s']) for a in history[-1].values())} " \
                       "samples" in out
                for i, before in history[-1].items():
                    assert len(after[i]["t_s"]) > len(before["t_s"])
                    assert contains(after[i], before), i
            history.append(after)

        # a clean restart: resumes with exactly what the last kill left, and keeps it all
        proc = companion_run(srv.port, state, "--duration", "2")
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    n = sum(len(a["t_s"]) for a in history[-1].values())
    assert f"resumed with {n} samples from {state}" in out
    assert "Traceback" not in err
    final = committed(state / "samples.npz")
    for i, before in history[-1].items():
        assert contains(final[i], before), i
    assert not list(state.glob("samples.corrupt-*"))  # nothing was ever damaged


def good_state(tmp_path: Path) -> Path:
    """A state file as save_state writes it (two compasses, 300 samples each)."""
    from companion.live import Collector
    from companion.pipeline import Settings
    from companion.samples import CompassSamples, SampleReservoir
    from companion.service import save_state

    c = Collector(Settings())
    rng = np.random.default_rng(0)
    for i in (1, 2):
        n = 300
        z = np.zeros(n)
        s = CompassSamples(i, "RAW_IMU" if i == 1 else "SCALED_IMU2", np.arange(n) * 0.05,
                           np.zeros(n, np.int64), rng.normal(0, 300, (n, 3)),
                           rng.normal(0, 300, (n, 3)), z, z, np.linspace(0, 6, n), z + 56.5,
                           z + 3.0, np.tile([169.0, 5.7, 476.0], (n, 1)))
        c.reservoirs[i] = SampleReservoir()
        c.reservoirs[i].add(s, np.eye(3))
    save_state(tmp_path, c)
    return tmp_path / "samples.npz"


def damage_truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def damage_flip(path: Path) -> None:  # one bit in the middle of an array: the zip CRC fails
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x10
    path.write_bytes(bytes(data))


def damage_empty(path: Path) -> None:
    path.write_bytes(b"")


def damage_unequal(path: Path) -> None:  # a well-formed file whose arrays do not agree
    with np.load(path) as z:
        arrays = dict(z)
    arrays["c1_roll_rad"] = arrays["c1_roll_rad"][:-1]
    np.savez(path, **arrays)


@pytest.mark.parametrize("damage", [damage_truncate, damage_flip, damage_empty, damage_unequal])
def test_a_damaged_state_file_is_set_aside_and_said(tmp_path, damage, caplog):
    from companion.live import Collector
    from companion.pipeline import Settings
    from companion.service import load_state

    path = good_state(tmp_path)
    assert load_state(tmp_path, Collector(Settings())) == 600  # the good file loads whole
    damage(path)
    c = Collector(Settings())
    with caplog.at_level("WARNING"):
        assert load_state(tmp_path, c) == 0
    assert not c.reservoirs  # nothing of it is used
    assert not path.exists() and len(list(tmp_path.glob("samples.corrupt-*.npz"))) == 1
    assert any("damaged" in r.getMessage() for r in caplog.records)


def test_a_leftover_temporary_file_is_ignored(tmp_path):
    """A kill between writing the temporary file and renaming it leaves both: the committed
    file is the one used."""
    from companion.live import Collector
    from companion.pipeline import Settings
    from companion.service import load_state

    path = good_state(tmp_path)
    (tmp_path / ".samples.tmp.npz").write_bytes(path.read_bytes()[:1000])  # cut mid-write
    assert load_state(tmp_path, Collector(Settings())) == 600


def test_the_lag_is_saved_with_the_samples_aligned_with_it(tmp_path):
    """The samples were aligned with the collector's lag: a restart takes it back with them,
    so measuring it afresh finds no step and drops nothing (companion.live._update_lag)."""
    from companion.live import Collector
    from companion.pipeline import Settings
    from companion.service import load_state, save_state

    good_state(tmp_path)
    c = Collector(Settings())
    assert load_state(tmp_path, c) == 600 and c.lag_s == 0.0
    c.lag_s = 0.105
    save_state(tmp_path, c)
    again = Collector(Settings())
    assert load_state(tmp_path, again) == 600
    assert again.lag_s == pytest.approx(0.105)


def test_a_restart_waits_for_its_first_flush_to_solve(tmp_path, capsys):
    """Samples kept, but no flush yet in this run: no date for the field model, nothing to
    solve. The solve loop waits; it neither says SOLVING nor counts a solve. (It did: restarted
    at sea at 400 Hz, the companion then sat in COLLECTING, "predicted nan°", for the minutes
    until the schedule's next reason.)"""
    import asyncio

    from companion import service
    from companion.link.mavlink import MavlinkLink
    from companion.live import Collector, State
    from companion.pipeline import Settings

    good_state(tmp_path)

    async def body() -> service.Service:
        cfg = service.RunConfig(endpoint="tcp:127.0.0.1:9", solve_period_s=0.2)
        svc = service.Service(cfg, MavlinkLink(cfg.endpoint))  # (never connected)
        svc.collector = c = Collector(Settings())
        assert service.load_state(tmp_path, c) == 600
        asked, due = asyncio.Event(), svc.schedule.due
        calls = []

        def counted(*args):
            calls.append(due(*args))
            if len(calls) >= 5:
                asked.set()
            return calls[-1]

        svc.schedule.due = counted
        loop = asyncio.create_task(svc.solve_loop())
        await asyncio.wait_for(asked.wait(), 60.0)
        loop.cancel()
        await asyncio.gather(loop, return_exceptions=True)
        assert "first" in calls  # a solve was due: it had the samples for one
        return svc

    svc = asyncio.run(body())
    assert svc.collector.state == State.COLLECTING and svc.collector.solves == 0
    assert svc.schedule.reasons == {}  # no solve counted: the first still to come
    assert "SOLVING" not in capsys.readouterr().out
