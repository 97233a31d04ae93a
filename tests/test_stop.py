"""The daemon's shutdown: tasks that swallow a cancellation (Python 3.11's ``wait_for`` does
when the cancel and the awaited reply come together) are cancelled again; one that never
ends is named and the shutdown goes on."""

from __future__ import annotations

import asyncio
import contextlib

from gateway.runtime.daemon import cancel_and_wait


async def _swallows_once() -> None:
    with contextlib.suppress(asyncio.CancelledError):  # as wait_for returning its reply
        await asyncio.sleep(60)
    await asyncio.sleep(60)


async def _ignores_cancels(release: asyncio.Event) -> None:
    while not release.is_set():
        with contextlib.suppress(asyncio.CancelledError):
            await asyncio.sleep(0.05)


def test_a_task_that_swallowed_a_cancel_is_cancelled_again() -> None:
    async def main() -> tuple[list[str], list[str], list[bool]]:
        tasks = [asyncio.create_task(_swallows_once(), name="link"),
                 asyncio.create_task(asyncio.sleep(60), name="notify")]  # fmt: skip
        await asyncio.sleep(0)
        once = await cancel_and_wait(tasks, tries=1, wait_s=0.2)  # one cancel: still running
        again = await cancel_and_wait(tasks, tries=3, wait_s=0.2)
        return once, again, [t.done() for t in tasks]

    once, again, done = asyncio.run(main())
    assert once == ["link"] and again == [] and done == [True, True]


def test_a_task_that_never_ends_is_named_and_the_stop_goes_on() -> None:
    async def main() -> list[str]:
        release = asyncio.Event()
        task = asyncio.create_task(_ignores_cancels(release), name="stubborn")
        await asyncio.sleep(0)
        stuck = await asyncio.wait_for(cancel_and_wait([task], tries=2, wait_s=0.1), 5)
        release.set()  # the test's own loop can then close
        await task
        return stuck

    assert asyncio.run(main()) == ["stubborn"]
