"""A timeout for one await that never swallows the caller's cancellation.

``asyncio.wait_for`` on Python 3.10/3.11 returns the inner result when the waiting task is
cancelled in the same loop iteration that the inner coroutine finishes (CPython gh-86296,
fixed in 3.12). Ctrl-C reaches a flight as a cancellation of the main task, and the
closed loop awaits a setpoint acknowledgement every tick, so with ``wait_for`` an
interrupt could be lost and the episode flew on to its end (seen in CI). ``asyncio.timeout``
(3.11+) counts cancellations and re-raises the caller's; 3.10 gets an equivalent.
"""

from __future__ import annotations

import asyncio
import sys
from collections.abc import Awaitable
from typing import TypeVar

T = TypeVar("T")


async def within(aw: Awaitable[T], seconds: float) -> T:
    """``await aw``, raising :class:`TimeoutError` after ``seconds``."""
    if sys.version_info >= (3, 11):
        async with asyncio.timeout(seconds):
            return await aw
    task = asyncio.current_task()
    assert task is not None
    expired = False

    def expire() -> None:
        nonlocal expired
        expired = True
        task.cancel()

    handle = asyncio.get_running_loop().call_later(seconds, expire)
    try:
        return await aw
    except asyncio.CancelledError:
        if expired:
            raise TimeoutError(f"not done after {seconds:g} s") from None
        raise
    finally:
        handle.cancel()
