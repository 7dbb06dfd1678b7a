"""STATUSTEXT as ArduPilot and ground stations show it: ASCII, 50 characters a message.

MAVLink's STATUSTEXT.text is ``char[50]`` (no terminator when full), shown as received by
Mission Planner, QGroundControl and MAVProxy; bytes outside ASCII arrive as garbage ("°" is two
bytes of UTF-8). So a text is first made ASCII ("0.53°" -> "0.53 deg", "σ" -> "sigma"), then
split at word boundaries into messages of at most 50 characters. A text of several messages
carries the same non-zero ``id`` and counting ``chunk_seq`` (the MAVLink 2 extension fields):
ground stations that know them join the pieces; the others show each piece whole.
"""

from __future__ import annotations

import re
import unicodedata
from typing import Any

__all__ = ["MAX_CHARS", "send_statustext", "split_statustext", "to_ascii"]

MAX_CHARS = 50  # STATUSTEXT.text is char[50]

_WORDS = {"°": " deg", "σ": "sigma", "→": "->", "←": "<-", "—": "-", "–": "-", "…": "...",
          "±": "+/-", "×": "x", "≤": "<=", "≥": ">=", "Δ": "d", "ψ": "psi", "θ": "theta",
          "µ": "u", "·": "*", "’": "'", "‘": "'", "“": '"', "”": '"'}


def to_ascii(text: str) -> str:
    """``text`` in printable ASCII: degree signs as " deg" (one space before), other symbols
    spelt out, accents dropped, anything else as "?"."""
    out = re.sub(r"\s*°", " deg", text)
    out = "".join(_WORDS.get(ch, ch) for ch in out)
    out = unicodedata.normalize("NFKD", out).encode("ascii", "ignore").decode("ascii") \
        if not out.isascii() else out
    return "".join(ch if " " <= ch <= "~" else " " for ch in out)


def split_statustext(text: str, width: int = MAX_CHARS) -> list[str]:
    """``text`` as ASCII pieces of at most ``width`` characters, split between words (a word
    longer than a piece alone is cut). Every piece but the last ends with the space that
    followed it, so that the joined pieces give the text back."""
    flat = " ".join(to_ascii(text).split())
    if len(flat) <= width:
        return [flat]
    words: list[str] = []
    for word in flat.split(" "):
        while len(word) > width - 1:  # no boundary to split at
            words.append(word[:width - 1])
            word = word[width - 1:]
        words.append(word)
    pieces: list[str] = []
    line = ""
    for word in words:
        if line and len(line) + 1 + len(word) > width - 1:
            pieces.append(line + " ")
            line = word
        else:
            line = f"{line} {word}" if line else word
    pieces.append(line)
    return pieces


_next_id = 0


def send_statustext(link: Any, severity: int, text: str) -> int:
    """Send ``text`` as STATUSTEXT messages on ``link`` (a :class:`MavlinkLink`); returns how
    many. Raises what ``link.send_nowait`` raises (the link is down)."""
    global _next_id
    pieces = split_statustext(text)
    if len(pieces) > 1:
        _next_id = _next_id % 65535 + 1
    text_id = _next_id if len(pieces) > 1 else 0
    for seq, piece in enumerate(pieces):
        link.send_nowait(link.mav.statustext_encode(severity, piece.encode("ascii"),
                                                    text_id, seq))
    return len(pieces)
