"""``within``: a per-await timeout that never loses the caller's cancellation (Ctrl-C)."""

import asyncio
import sys

import pytest

from ceda.flight.timeouts import within


async def _cancelled_as_inner_finishes(wait) -> bool:
    """Cancel the waiting task in the very loop iteration its inner await completes;
    True when the cancellation reached the task."""
    loop = asyncio.get_running_loop()
    inner = loop.create_future()

    async def caller() -> None:
        await wait(inner, 5.0)
        await asyncio.sleep(1.0)  # an episode that would fly on if the cancel were lost

    task = asyncio.ensure_future(caller())
    await asyncio.sleep(0)  # the caller now waits on inner
    inner.set_result("ack")  # the acknowledgement arrives ...
    task.cancel()  # ... together with Ctrl-C
    try:
        await asyncio.wait_for(task, 2.0)
    except asyncio.CancelledError:
        return True
    return False


def test_within_keeps_a_cancellation_that_meets_a_finishing_await():
    assert asyncio.run(_cancelled_as_inner_finishes(within))


@pytest.mark.skipif(sys.version_info >= (3, 12), reason="wait_for was fixed in CPython 3.12")
def test_wait_for_loses_it_here_which_is_why_flight_code_uses_within():
    """The defect the flight code avoids: this interpreter's wait_for swallows it."""
    assert not asyncio.run(
        _cancelled_as_inner_finishes(lambda aw, t: asyncio.wait_for(aw, timeout=t))
    )


def test_within_times_out_with_timeout_error():
    async def main() -> None:
        await within(asyncio.sleep(10.0), 0.05)

    with pytest.raises(TimeoutError):
        asyncio.run(main())


def test_within_returns_the_result():
    async def main() -> str:
        async def work() -> str:
            await asyncio.sleep(0)
            return "done"

        return await within(work(), 1.0)

    assert asyncio.run(main()) == "done"
