"""Reports: heading.csv spelt exactly as np.savetxt spelt it, and deviation.png drawn by a child
forked before the log is read."""

from __future__ import annotations

import copy
import io
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import sitl
from companion.outputs import report
from companion.pipeline import Settings, calibrate
from companion.sources.read import read_log


def savetxt_rows(table: np.ndarray) -> str:
    """The formatting heading.csv had before fixed4_rows, the reference."""
    buf = io.StringIO()
    np.savetxt(buf, table, delimiter=",", fmt="%.4f")
    return buf.getvalue().replace("nan", "")


def waited_for(pid: int) -> bool:
    """True once ``pid`` is no child of ours any more: it ended and was waited for."""
    try:
        os.waitpid(pid, os.WNOHANG)
    except ChildProcessError:
        return True
    return False


@pytest.fixture(scope="module")
def cal(tmp_path_factory):
    tlog = tmp_path_factory.mktemp("report") / "short.tlog"
    sitl.generate_tlog("moderate_turn", tlog, 120.0, seed=3, rate_hz=10.0)
    return calibrate(read_log(tlog), Settings())


EDGES = [0.0, -0.0, 1e-5, -1e-5, 2.5e-5, -2.5e-5, 5e-5, -5e-5, 0.03125, -0.03125, 0.5, 1.00005,
         0.99995, 9.99995, 9999.99995, 123456.78905, 359.99996, -179.99995, 3599.98,
         2.0**52 / 1e4, 2.0**52 / 1e4 - 0.5, 1e15, -3e20, 1e300, np.nan, -np.nan, np.inf,
         -np.inf, np.nextafter(0.00015, 1.0), np.nextafter(0.00015, 0.0), 5e-324]


@pytest.mark.parametrize("value", EDGES)
def test_fixed4_rows_spells_each_edge_as_savetxt(value):
    table = np.array([[value, -value, 1.0], [3.0, value, value * 10]])
    assert report.fixed4_rows(table) == savetxt_rows(table)


@settings(max_examples=200, deadline=None)
@given(hnp.arrays(np.float64, hnp.array_shapes(min_dims=2, max_dims=2, max_side=12),
                  elements=st.one_of(st.floats(allow_subnormal=True),
                                     st.integers(-10**9, 10**9).map(lambda n: n / 2**14),
                                     st.integers(-10**9, 10**9).map(lambda n: n * 5e-5))))
def test_fixed4_rows_is_savetxt(table):
    assert report.fixed4_rows(table) == savetxt_rows(table)


def test_fixed4_rows_of_no_rows():
    assert report.fixed4_rows(np.empty((0, 4))) == savetxt_rows(np.empty((0, 4))) == ""


def test_heading_csv_is_the_savetxt_text(cal, monkeypatch):
    """A real calibration, with holes: the same bytes as the savetxt-based table had."""
    cal = copy.deepcopy(cal)  # its arrays are spoilt here
    second = cal.compasses[1]
    second.heading_raw_deg[::7] = np.nan
    second.measured.declination_deg[::3] = np.nan
    cal.compasses[0].heading_compensated_deg[5] = -0.0
    got = report.heading_csv(cal)
    monkeypatch.setattr(report, "fixed4_rows", savetxt_rows)
    want = report.heading_csv(cal)
    assert got == want
    assert ",," in got and "nan" not in got and len(got.splitlines()) > 1000


def test_plot_child_draws_when_sent(cal, tmp_path):
    png = tmp_path / "deviation.png"
    with report.PlotChild() as plot:
        pid = plot._pid
        plot.draw(report.deviation_cards(cal), png)
        plot.wait()
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert [p.name for p in tmp_path.iterdir()] == ["deviation.png"]  # no temporary left
    assert pid > 0 and waited_for(pid)


def test_a_parent_that_fails_first_leaves_no_file_and_no_child(tmp_path):
    with pytest.raises(RuntimeError), report.PlotChild() as plot:
        pid = plot._pid
        raise RuntimeError("the log was bad")
    assert list(tmp_path.iterdir()) == []
    assert pid > 0 and waited_for(pid)


def test_a_plot_that_cannot_be_written_is_a_report_error(cal, tmp_path):
    png = tmp_path / "deviation.png"
    png.mkdir()  # a directory where the plot should go
    with report.PlotChild() as plot:
        plot.draw(report.deviation_cards(cal), png)
        with pytest.raises(report.ReportError, match=r"could not write .*deviation\.png: "):
            plot.wait()
    assert [p.name for p in tmp_path.iterdir()] == ["deviation.png"] and png.is_dir()


def test_write_reports_in_process_and_with_the_child_write_the_same(cal, tmp_path):
    here = report.write_reports(cal, tmp_path / "here", "test")
    with report.PlotChild() as plot:
        child = report.write_reports(cal, tmp_path / "child", "test", plot=plot)
    for kind in here:
        assert here[kind].read_bytes() == child[kind].read_bytes(), kind


def test_no_fork_draws_in_wait(cal, tmp_path, monkeypatch):
    monkeypatch.delattr(os, "fork")
    png = tmp_path / "deviation.png"
    with report.PlotChild() as plot:
        plot.draw(report.deviation_cards(cal), png)
        assert not png.exists()
        plot.wait()
    assert png.stat().st_size > 10_000
