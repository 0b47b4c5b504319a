"""The chain's stages in threads: order kept, real overlap, errors raised in the caller with their stage, clean shutdown."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import pytest

from fedvru.perception.staging import Stage, StagedRun

WORK_S = 0.05


def sleepy(name: str, log: list[int] | None = None) -> Stage:
    """A stage that sleeps (releasing the GIL, like OpenCV's DNN) and passes its item on."""

    def step(item: int) -> int:
        time.sleep(WORK_S)
        if log is not None:
            log.append(item)
        return item

    return Stage(name, step)


def stage_threads() -> list[str]:
    return [thread.name for thread in threading.enumerate() if thread.name.startswith("fedvru-")]


def test_items_keep_their_order_and_the_stages_overlap() -> None:
    seen: list[int] = []
    run = StagedRun("read", [sleepy("detect"), sleepy("track"), sleepy("out", seen)], queue_items=2)
    start_s = time.perf_counter()
    run.run(range(20))
    elapsed_s = time.perf_counter() - start_s
    assert seen == list(range(20)) and run.items_done == 20
    # one after another: 3 × 20 × 50 ms = 3 s; overlapped, the slowest stage's 1 s plus filling the chain
    assert elapsed_s < 0.6 * 3 * 20 * WORK_S
    assert run.busy_s["detect"] == pytest.approx(20 * WORK_S, rel=0.5) and run.busy_s["read"] < 0.1
    assert stage_threads() == []


def test_an_error_is_raised_in_the_caller_with_its_stage_after_the_items_before_it() -> None:
    seen: list[int] = []

    def detect(item: int) -> int:
        if item == 5:
            raise ValueError("frame 5 is not an image")
        return item

    run = StagedRun("read", [Stage("detect", detect), sleepy("track", seen)], queue_items=2)
    with pytest.raises(ValueError, match="frame 5") as raised:
        run.run(iter(range(1000)))
    assert "raised in the detect stage of the perception chain" in raised.value.__notes__
    assert seen == [0, 1, 2, 3, 4]
    assert stage_threads() == []


def test_a_source_failing_is_named_as_the_read_stage_and_its_generator_is_closed() -> None:
    closed = threading.Event()

    def frames() -> Iterator[int]:
        try:
            yield 1
            raise OSError("camera unplugged")
        finally:
            closed.set()

    with pytest.raises(OSError, match="unplugged") as raised:
        StagedRun("read", [Stage("track", lambda item: item)], queue_items=1).run(frames())
    assert raised.value.__notes__ == ["raised in the read stage of the perception chain"]
    assert closed.is_set() and stage_threads() == []


def test_an_interrupt_in_the_caller_stops_and_joins_every_thread() -> None:
    def endless() -> Iterator[int]:
        count = 0
        while True:
            count += 1
            yield count

    def last(item: int) -> None:
        if item == 10:
            raise KeyboardInterrupt

    run = StagedRun("read", [sleepy("detect"), Stage("out", last)], queue_items=2)
    with pytest.raises(KeyboardInterrupt):
        run.run(endless())
    assert run.items_done == 9 and stage_threads() == []


def test_until_ends_the_run_like_the_end_of_the_source() -> None:
    until = threading.Event()
    seen: list[int] = []

    def last(item: int) -> None:
        seen.append(item)
        if item == 3:
            until.set()

    StagedRun("read", [Stage("out", last)], queue_items=1).run(iter(range(1000)), until)
    assert 3 <= len(seen) < 10 and seen == list(range(len(seen)))


def test_bad_stage_lists_are_clear_errors() -> None:
    with pytest.raises(ValueError, match="at least one stage"):
        StagedRun("read", [], queue_items=1)
    with pytest.raises(ValueError, match="stage names must differ"):
        StagedRun("read", [Stage("read", lambda item: item)], queue_items=1)
    with pytest.raises(ValueError, match="queue_items"):
        StagedRun("read", [Stage("out", lambda item: item)], queue_items=0)
