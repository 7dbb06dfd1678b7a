"""Waiting in asyncio tests for something to become true, without long sleeps."""

from __future__ import annotations

import asyncio
from collections.abc import Callable


async def until(predicate: Callable[[], bool], timeout_s: float = 5.0, what: str = "",
                poll_s: float = 0.002) -> None:
    """Return as soon as ``predicate()`` holds; AssertionError after ``timeout_s``."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not predicate():
        if loop.time() > deadline:
            raise AssertionError(f"timed out waiting for {what or predicate}")
        await asyncio.sleep(poll_s)
