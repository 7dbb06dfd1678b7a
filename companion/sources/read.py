"""``read_log(path)``: a recorded log of either kind -> :class:`LogData`, or one clear LogError.

The kind is told by content: a DataFlash log opens with a record header ``A3 95`` (its first
FMT record), a text DataFlash dump with an ``FMT,`` line (after a short preamble), a tlog with
an 8-byte time then a MAVLink marker ``FD``/``FE``. A ``.tlog`` whose
start is damaged is still tried as a tlog (the readers resynchronise on the next packet); a
``.bin`` must open like one, since DFReader prints a line to stderr for every byte it cannot
place. A log must give at least one compass and the attitude; the error names the messages
that were looked for.

Tlogs are read by :mod:`companion.sources.fasttlog` and .bin logs by
:mod:`companion.sources.fastbin` (numpy, the default) or, with ``reader="pymavlink"``, by
:mod:`companion.sources.tlog` and :mod:`companion.sources.dataflash`, the references they
reproduce; text dumps by DFReader_text (:mod:`companion.sources.dataflash`) whichever reader
is asked for. The fast .bin reader reads on past a damaged record (``resync``) where DFReader stops
and drops the rest of the log: one flipped type byte must not cost the whole flight.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from companion.sources import LogData, LogError, dataflash, fastbin, fasttlog, tlog

HEAD_BYTES = dataflash.TEXT_PREAMBLE_BYTES
Reader = Callable[[str], LogData]
TLOG_READERS: dict[str, Reader] = {"fast": fasttlog.read_tlog_fast, "pymavlink": tlog.read_tlog}
BIN_READERS: dict[str, Reader] = {"fast": lambda p: fastbin.read_dataflash_fast(p, resync=True),
                                  "pymavlink": dataflash.read_dataflash}
TEXT_READERS: dict[str, Reader] = {"fast": dataflash.read_dataflash,
                                    "pymavlink": dataflash.read_dataflash}
SUFFIXES = {".tlog": "tlog"}
MAG_MESSAGES = {"tlog": tuple(tlog.MAG_MESSAGES), "bin": dataflash.MAG_MESSAGES}
ATTITUDE_MESSAGES = {"tlog": tlog.ATTITUDE_MESSAGES, "bin": dataflash.ATTITUDE_MESSAGES}


def read_log(path: str | os.PathLike[str], *, reader: str = "fast") -> LogData:
    """Read a tlog or a DataFlash .bin; LogError (one line, starting with the path) otherwise.

    ``reader`` picks the reader: "fast" (numpy) or "pymavlink" (the reference)."""
    data = read_streams(path, reader=reader)
    require_streams(data)
    return data


def read_streams(path: str | os.PathLike[str], *, reader: str = "fast") -> LogData:
    """:func:`read_log` without its demand for a compass and attitude (streams may be empty)."""
    if reader not in TLOG_READERS:
        raise ValueError(f"unknown tlog reader {reader!r} (expected one of "
                         f"{', '.join(TLOG_READERS)})")
    p = Path(path)
    head = _head(p)
    kind = log_kind(head, p.suffix)
    if kind is None:
        raise LogError(f"{p}: not a MAVLink telemetry log or DataFlash log")
    read = {"tlog": TLOG_READERS, "bin": BIN_READERS, "text": TEXT_READERS}[kind][reader]
    return read(str(p))


def log_kind(head: bytes, suffix: str = "") -> str | None:
    """"tlog", "bin", "text" (a DataFlash text dump) or None from a file's first bytes, else
    (tlog only) from its extension."""
    if dataflash.is_dataflash(head):
        return "bin"
    if dataflash.is_text_dataflash(head):
        return "text"
    if tlog.is_tlog(head):
        return "tlog"
    return SUFFIXES.get(suffix.lower())


def require_streams(data: LogData) -> None:
    """LogError unless the log has at least one compass and some attitude."""
    if not data.mags:
        names = MAG_MESSAGES[data.kind]
        seen = [n for n in names if data.counts.get(n)]
        if seen:
            raise LogError(f"{data.path}: no magnetometer data ({'/'.join(seen)} "
                           "carry only zero fields: no compass)")
        raise LogError(f"{data.path}: no magnetometer messages ({'/'.join(names)})")
    if len(data.attitude.t_s) == 0:
        names = ATTITUDE_MESSAGES[data.kind]
        raise LogError(f"{data.path}: no attitude messages ({'/'.join(names)})")


def _head(p: Path) -> bytes:
    try:
        with p.open("rb") as f:
            head = f.read(HEAD_BYTES)
    except OSError as exc:
        raise LogError.from_os_error(p, exc) from None
    if not head:
        raise LogError(f"{p}: empty file")
    return head
