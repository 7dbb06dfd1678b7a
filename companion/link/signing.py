"""MAVLink 2 message signing: the key, the timestamp and a parser that checks signatures.

A signed MAVLink 2 frame carries 13 more bytes (mavlink-devguide, *Message Signing*)::

    link_id (8 bits) | timestamp (48 bits) | signature (48 bits)
    signature = SHA-256(secret_key ‖ header ‖ payload ‖ CRC ‖ link_id ‖ timestamp)[:6]

- ``secret_key``: 32 bytes. From a passphrase it is ``SHA-256(passphrase)``, as MAVProxy's
  ``signing setup PASSPHRASE`` / ``signing key PASSPHRASE`` derive it (MAVProxy encodes the
  passphrase as ASCII; UTF-8 here, which is the same bytes for every passphrase MAVProxy takes).
- ``timestamp``: 10 µs units since 2015-01-01T00:00:00Z. A sender adds 1 per packet and raises
  it to its clock now and then (MAVProxy every 10 s, ArduPilot at GPS lock), so that an idle
  link does not fall behind.
- A receiver accepts a frame whose signature matches and whose timestamp is later than the last
  one of the same stream (link id, system, component) — or, for a stream not heard before, at
  most one minute behind the receiver's own timestamp. Anything else is a replay or a forgery.

:class:`SigningParser` is pymavlink's parser with one fix: pymavlink records a stream's
timestamp *before* it compares the signature, so one forged frame with a far-future timestamp
would make every genuine frame of that stream look old. Here the signature is checked first,
as MAVLink's C library (``mavlink_signature_check``) does.
"""

from __future__ import annotations

import argparse
import hashlib
import hmac
import os
import time
from collections.abc import Callable, Mapping

from pymavlink.dialects.v20 import ardupilotmega as mavlink

__all__ = ["ENV_VAR", "KEY_BYTES", "SIGNING_EPOCH_UNIX_S", "SigningParser", "add_signing_argument",
           "frame_is_signed", "key_from_passphrase", "new_signing", "raise_timestamp",
           "signing_key_from", "signing_timestamp"]

ENV_VAR = "COMPANION_SIGNING_KEY"
KEY_BYTES = 32
SIGNING_EPOCH_UNIX_S = 1_420_070_400  # 2015-01-01T00:00:00Z
TICKS_PER_S = 100_000  # timestamp unit: 10 µs
NEW_STREAM_MAX_LAG = 60 * TICKS_PER_S  # a new stream may be this far behind our timestamp

AllowUnsigned = Callable[[mavlink.MAVLink, int], bool]


def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte secret key of a passphrase: SHA-256 of its UTF-8 bytes (MAVProxy's)."""
    if not passphrase:
        raise ValueError("the signing passphrase is empty")
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def signing_timestamp(unix_s: float) -> int:
    """A signing timestamp (10 µs units since 2015-01-01) from UNIX seconds."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * TICKS_PER_S))


def new_signing(key: bytes, *, link_id: int = 0, sign_outgoing: bool = True,
                allow_unsigned: AllowUnsigned | None = None,
                unix_s: float | None = None) -> mavlink.MAVLinkSigning:
    """Signing state for one link (share it between the sender and the parser: the sender's
    timestamp must also stay above what it has received). The timestamp starts at the clock."""
    if len(key) != KEY_BYTES:
        raise ValueError(f"a signing key is {KEY_BYTES} bytes, got {len(key)}")
    if not 0 <= link_id <= 255:
        raise ValueError("the signing link id is 0..255")
    signing = mavlink.MAVLinkSigning()
    signing.secret_key = bytes(key)
    signing.link_id = link_id
    signing.sign_outgoing = sign_outgoing
    signing.allow_unsigned_callback = allow_unsigned
    signing.timestamp = signing_timestamp(time.time() if unix_s is None else unix_s)
    return signing


def raise_timestamp(signing: mavlink.MAVLinkSigning, unix_s: float) -> None:
    """Never let the timestamp fall behind the clock (it only ever goes up)."""
    signing.timestamp = max(signing.timestamp, signing_timestamp(unix_s))


def frame_is_signed(frame: bytes | bytearray) -> bool:
    """A MAVLink 2 frame with the signed flag (MAVLink 1 frames cannot be signed)."""
    return len(frame) > 2 and frame[0] == mavlink.PROTOCOL_MARKER_V2 \
        and bool(frame[2] & mavlink.MAVLINK_IFLAG_SIGNED)


class SigningParser(mavlink.MAVLink):
    """pymavlink's parser (``robust_parsing``: rejected frames come out as BAD_DATA with the
    reason ``Invalid signature``, and parsing goes on), checking the signature before the
    timestamp (see the module doc)."""

    def __init__(self, signing: mavlink.MAVLinkSigning | None = None) -> None:
        super().__init__(None)
        self.robust_parsing = True
        if signing is not None:
            self.signing = signing

    def check_signature(self, msgbuf: bytearray, srcSystem: int,  # pymavlink's names
                        srcComponent: int) -> bool:
        signing = self.signing
        assert signing.secret_key is not None
        expected = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
            return False
        link_id = msgbuf[-13]
        tlow, thigh = self.mav_sign_unpacker.unpack(msgbuf[-12:-6])
        timestamp = tlow + (thigh << 32)
        stream = (link_id, srcSystem, srcComponent)
        last = signing.stream_timestamps.get(stream)
        if last is not None and timestamp <= last:
            return False  # a replay (or a reordered frame)
        if last is None and timestamp + NEW_STREAM_MAX_LAG < signing.timestamp:
            return False  # a new stream from long ago: a replay
        signing.stream_timestamps[stream] = timestamp
        signing.timestamp = max(signing.timestamp, timestamp)
        return True

    def frame_signature_ok(self, frame: bytes | bytearray) -> bool:
        """Check a whole frame the parser let through undecoded (an unknown message id, which
        pymavlink returns before it looks at the signature)."""
        if self.signing.secret_key is None:
            return True
        if not frame_is_signed(frame) or len(frame) < 10 + 2 + 13:
            return False
        return self.check_signature(bytearray(frame), frame[5], frame[6])


# --- command line --------------------------------------------------------------------------------

def add_signing_argument(p: argparse.ArgumentParser | argparse._ArgumentGroup,
                         what: str = "sign what we send and accept only signed packets") -> None:
    """``--signing-key PASSPHRASE`` (or the environment variable, which keeps it off the
    command line and out of ``ps``)."""
    p.add_argument("--signing-key", metavar="PASSPHRASE",
                   help=f"MAVLink 2 signing: {what}; the key is SHA-256(PASSPHRASE), as "
                        f"MAVProxy's 'signing setup'. Better: set {ENV_VAR}")


def signing_key_from(value: str | None, environ: Mapping[str, str] | None = None
                     ) -> bytes | None:
    """The key from ``--signing-key`` (``value``), else from ``COMPANION_SIGNING_KEY`` (an empty
    variable counts as unset); None for no signing. Raises ValueError for an empty option."""
    if value is not None:
        if not value:
            raise ValueError("--signing-key: the passphrase is empty")
        return key_from_passphrase(value)
    env = (os.environ if environ is None else environ).get(ENV_VAR, "")
    return key_from_passphrase(env) if env else None
