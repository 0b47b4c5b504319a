"""The chain's stages in threads: order kept (with several workers in a stage too), real overlap, errors raised in
the caller with their stage, clean shutdown."""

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


class Worker:
    """One worker's step: sleeps an item-dependent time, so that workers finish out of order, and
    records what it did; it fails if two threads ever run it at once."""

    def __init__(self, log: list[tuple[int, int]], worker: int) -> None:
        self.log, self.worker = log, worker
        self.threads: set[int] = set()
        self._busy = threading.Lock()

    def __call__(self, item: int) -> int:
        assert self._busy.acquire(blocking=False), "a worker's step ran in two threads at once"
        try:
            self.threads.add(threading.get_ident())
            time.sleep(WORK_S * (1 + item % 3))  # 50, 100, 150 ms: a later item is often done first
            self.log.append((self.worker, item))
            return item
        finally:
            self._busy.release()


def workers_stage(name: str, count: int, log: list[tuple[int, int]]) -> tuple[Stage, list[Worker]]:
    steps = [Worker(log, index) for index in range(count)]
    return Stage(name, steps[0], tuple(steps[1:])), steps


def test_workers_of_a_stage_run_side_by_side_and_hand_items_on_in_order() -> None:
    done: list[tuple[int, int]] = []
    seen: list[int] = []
    stage, steps = workers_stage("detect", 3, done)
    run = StagedRun("read", [stage, Stage("out", seen.append)], queue_items=2)
    start_s = time.perf_counter()
    run.run(range(30))
    elapsed_s = time.perf_counter() - start_s
    assert seen == list(range(30)) and run.items_done == 30
    finished = [item for _, item in done]
    assert sorted(finished) == list(range(30)) and finished != list(range(30))  # finished out of order, passed in order
    assert {worker for worker, _ in done} == {0, 1, 2} and all(len(step.threads) == 1 for step in steps)
    assert len(set().union(*(step.threads for step in steps))) == 3  # each step its own thread
    # one worker: 30 items × 100 ms on average = 3 s; three, about 1 s
    assert elapsed_s < 0.75 * 30 * 2 * WORK_S
    assert run.workers == {"read": 1, "detect": 3, "out": 1}
    assert run.busy_s["detect"] == pytest.approx(30 * 2 * WORK_S, rel=0.5)  # summed over the workers
    assert stage_threads() == []


def test_a_failing_worker_is_raised_after_the_items_before_it() -> None:
    seen: list[int] = []

    def fails_on(item: int) -> int:
        time.sleep(WORK_S * (item % 2))
        if item == 7:
            raise ValueError("frame 7 is not an image")
        return item

    stage = Stage("detect", fails_on, (fails_on, fails_on))
    with pytest.raises(ValueError, match="frame 7") as raised:
        StagedRun("read", [stage, Stage("out", seen.append)], queue_items=2).run(iter(range(1000)))
    assert raised.value.__notes__ == ["raised in the detect stage of the perception chain"]
    assert seen == list(range(7)) and stage_threads() == []


def test_an_interrupt_stops_and_joins_every_worker() -> None:
    def last(item: int) -> None:
        if item == 6:
            raise KeyboardInterrupt

    stage, _ = workers_stage("detect", 2, [])
    run = StagedRun("read", [stage, Stage("out", last)], queue_items=1)
    with pytest.raises(KeyboardInterrupt):
        run.run(iter(range(1000)))
    assert run.items_done == 6 and stage_threads() == []


def test_bad_stage_lists_are_clear_errors() -> None:
    with pytest.raises(ValueError, match="at least one stage"):
        StagedRun("read", [], queue_items=1)
    with pytest.raises(ValueError, match="stage names must differ"):
        StagedRun("read", [Stage("read", lambda item: item)], queue_items=1)
    with pytest.raises(ValueError, match="queue_items"):
        StagedRun("read", [Stage("out", lambda item: item)], queue_items=0)
    with pytest.raises(ValueError, match="caller's thread: it takes no replicas"):
        StagedRun("read", [Stage("out", lambda item: item, (lambda item: item,))], queue_items=1)


def test_a_run_in_the_callers_thread_keeps_order_timings_notes_and_the_stop() -> None:
    caller = threading.get_ident()
    ran_in: set[int] = set()
    seen: list[int] = []

    def track(item: int) -> int:
        ran_in.add(threading.get_ident())
        if item == 7:
            raise ValueError("frame 7 has no boxes")
        return item

    run = StagedRun("read", [Stage("track", track), Stage("out", seen.append)], queue_items=1, threaded=False)
    with pytest.raises(ValueError, match="frame 7") as raised:
        run.run(iter(range(1000)))
    assert raised.value.__notes__ == ["raised in the track stage of the perception chain"]
    assert seen == list(range(7)) and run.items_done == 7 and ran_in == {caller}
    assert set(run.busy_s) == {"read", "track", "out"} and run.workers == {"read": 1, "track": 1, "out": 1}

    until, closed = threading.Event(), threading.Event()

    def frames() -> Iterator[int]:
        try:
            yield from range(1000)
        finally:
            closed.set()

    def last(item: int) -> None:
        if item == 3:
            until.set()

    inline = StagedRun("read", [Stage("out", last)], queue_items=1, threaded=False)
    inline.run(frames(), until)
    assert inline.items_done == 4 and closed.is_set()
    with pytest.raises(RuntimeError, match="runs once"):
        inline.run(range(3))
    with pytest.raises(ValueError, match=r"one worker per stage; \['detect'\] have replicas"):
        StagedRun("read", [Stage("detect", int, (int,)), Stage("out", int)], queue_items=1, threaded=False)
