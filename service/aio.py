"""Small asyncio helpers.

``asyncio.wait_for`` in Python 3.11 can lose a cancellation that arrives while its inner
awaitable completes (the shutdown path is cancellation, so that would hang the service);
these use ``asyncio.timeout`` instead, which never swallows an outside cancel.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable
from typing import TypeVar

T = TypeVar("T")


async def wait_event(event: asyncio.Event, timeout_s: float) -> bool:
    """Wait up to ``timeout_s`` for ``event``; True if it is set."""
    if event.is_set():
        return True
    try:
        async with asyncio.timeout(timeout_s):
            await event.wait()
    except TimeoutError:
        return False
    return True


async def with_timeout(aw: Awaitable[T], timeout_s: float) -> T:
    """``await aw`` with a deadline; raises TimeoutError when it passes."""
    async with asyncio.timeout(timeout_s):
        return await aw
