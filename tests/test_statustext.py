"""STATUSTEXT as ground stations show it: ASCII, at most 50 characters a piece, words whole."""

from __future__ import annotations

import pytest

from companion.link.statustext import MAX_CHARS, split_statustext, to_ascii

LONG = ("companion: waiting to push: disarm (predicted heading error 0.08°, headings span "
        "360°, σ 0.02°)")


@pytest.mark.parametrize(("text", "ascii_text"), [
    ("READY: predicted heading error 0.08°", "READY: predicted heading error 0.08 deg"),
    ("span 270 °", "span 270 deg"),
    ("σ → 1.5 µs — ok…", "sigma -> 1.5 us - ok..."),
    ("Café", "Cafe"),
    ("tab\there", "tab here"),
])
def test_ascii(text: str, ascii_text: str) -> None:
    assert to_ascii(text) == ascii_text
    assert to_ascii(text).isascii()


@pytest.mark.parametrize("text", [LONG, "x" * 49, "x" * 50, "word " * 40, ""])
def test_pieces_fit_keep_words_and_join_back(text: str) -> None:
    pieces = split_statustext(text)
    assert all(len(p) <= MAX_CHARS and p.isascii() for p in pieces)
    assert "".join(pieces) == " ".join(to_ascii(text).split())
    words = set(to_ascii(text).split())
    for p in pieces:
        assert set(p.split()) <= words  # no word cut in two


def test_one_piece_when_it_fits() -> None:
    assert split_statustext("companion: READY: predicted heading error 0.08°") == [
        "companion: READY: predicted heading error 0.08 deg"]  # exactly 50
    assert len(split_statustext(LONG)) == 3
