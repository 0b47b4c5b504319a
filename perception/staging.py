"""A chain of stages, each in its own thread, joined by bounded queues, so they overlap.

While the detector works on frame n, the reader decodes frame n + 1 and the tracker steps on
frame n − 1. That is real parallelism on a 2-core vehicle because the expensive calls release the
GIL: OpenCV's DNN forward pass and its video decoding run in C++ without it. The queues are FIFO,
so every stage sees the items in the source's order; they are bounded, so a slow stage holds the
ones before it back instead of piling frames up in memory.

A stage is one thread, or, given replicas of its step, several workers side by side (frame-level
parallelism of the detector, whose forward pass is the chain's cost). Each worker has its own
step, since a ``cv2.dnn.Net`` is not thread-safe. They take the items in turn and hand their
results on in the same turns, so the next stage still sees the source's order: a worker done
early waits for the one before it, holding at most its one finished item.

The last stage runs in the caller's thread, where a KeyboardInterrupt lands. An exception in any
stage travels down the queues behind the items before it (so those are still finished) and is
raised again in the caller, the same exception with a note naming the stage; then, as on any
exit, every thread is told to stop and is joined before ``run`` returns or raises.

Threads pay only where a stage lets go of the GIL. When none does (a chain fed detections, from a
det.txt or an emulator, is Python from end to end) they can only hand items over, so a run made
with ``threaded=False`` does the same stages one after another in the caller's thread: the same
order, timings, notes and stop, without the hand-offs.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Generator, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

_POLL_S = 0.05  # how often a thread blocked on a queue checks whether the run is over


@dataclass(frozen=True)
class Stage:
    """A named step taking one item and returning what the next stage takes; each replica (an equal
    step with state of its own) is one more worker running the stage beside it."""

    name: str
    step: Callable[[Any], Any]
    replicas: tuple[Callable[[Any], Any], ...] = ()

    @property
    def steps(self) -> tuple[Callable[[Any], Any], ...]:
        return (self.step, *self.replicas)


@dataclass(frozen=True)
class _Failure:
    error: BaseException


_END = object()


class _Turns:
    """The order of one stage's items: numbered as its workers take them, handed on in that order."""

    def __init__(self) -> None:
        self._take_lock = threading.Lock()
        self._handed = threading.Condition()
        self._taken = 0
        self._next_out = 0
        self._closed = threading.Event()  # the end or a failure was taken, or a worker failed: nothing more is taken

    def take(self, get: Callable[[], Any]) -> tuple[int, Any] | None:
        """The next item and its number, or None once the stage's input has ended or failed."""
        with self._take_lock:
            if self._closed.is_set():
                return None
            item = get()
            if item is _END or isinstance(item, _Failure):
                self._closed.set()
            self._taken += 1
            return self._taken - 1, item

    def close(self) -> None:
        """A worker failed: no further items are taken; those already taken still go on in turn."""
        self._closed.set()

    def wait(self, number: int, halt: threading.Event) -> bool:
        """Until item ``number`` may be handed on; False when the run is over first."""
        with self._handed:
            while self._next_out != number:
                if halt.is_set():
                    return False
                self._handed.wait(_POLL_S)
            return True

    def handed(self) -> None:
        with self._handed:
            self._next_out += 1
            self._handed.notify_all()


class StagedRun:
    """One pass of items through the stages; ``busy_s`` and ``items_done`` are kept up to date, so
    they are right after an interrupt too.

    A stage's busy time is summed over its workers: divided by the items, it is the time one item
    spends in the stage, whatever the number of workers (``workers`` tells it, per stage).
    """

    def __init__(self, read_stage: str, stages: Sequence[Stage], queue_items: int, *, threaded: bool = True) -> None:
        if not stages:
            raise ValueError("a staged run needs at least one stage after reading")
        names = [read_stage, *(stage.name for stage in stages)]
        if len(set(names)) != len(names):
            raise ValueError(f"stage names must differ, got {names}")
        if queue_items < 1:
            raise ValueError(f"queue_items must be >= 1, got {queue_items}")
        if stages[-1].replicas:
            raise ValueError(f"the last stage ({stages[-1].name}) runs in the caller's thread: it takes no replicas")
        if not threaded and (replicated := [stage.name for stage in stages if stage.replicas]):
            raise ValueError(f"a run in the caller's thread has one worker per stage; {replicated} have replicas")
        self._threaded = threaded
        self._read_stage = read_stage
        self._stages = tuple(stages)
        self._queues: list[queue.Queue[Any]] = [queue.Queue(maxsize=queue_items) for _ in stages]
        self._halt = threading.Event()
        self.workers: dict[str, int] = {read_stage: 1} | {stage.name: len(stage.steps) for stage in stages}
        # one entry per worker, each written by its worker's thread only
        self._busy_s: dict[str, list[float]] = {name: [0.0] * count for name, count in self.workers.items()}
        self.items_done = 0

    @property
    def busy_s(self) -> dict[str, float]:
        """Seconds each stage spent working, summed over its workers."""
        return {name: sum(per_worker) for name, per_worker in self._busy_s.items()}

    def run(
        self, items: Iterable[Any], until: threading.Event | None = None, on_done: Callable[[], object] | None = None
    ) -> None:
        """Every item through every stage, or until ``until`` is set (then like the end of ``items``);
        ``on_done`` is called in the caller's thread after each item's last stage."""
        if self._halt.is_set():
            raise RuntimeError("a staged run runs once: its queues are spent")
        if not self._threaded:
            self._run_inline(items, until, on_done)
            return
        threads = [threading.Thread(target=self._read, args=(items, until), name=f"fedvru-{self._read_stage}", daemon=True)]
        for index, stage in enumerate(self._stages[:-1]):
            turns = _Turns()
            threads += [
                threading.Thread(
                    target=self._work, args=(index, worker, turns), name=f"fedvru-{stage.name}-{worker}", daemon=True
                )
                for worker in range(len(stage.steps))
            ]
        for thread in threads:
            thread.start()
        last = self._stages[-1]
        try:
            while (item := self._get(self._queues[-1])) is not _END:
                if isinstance(item, _Failure):
                    raise item.error
                self._timed(last.name, 0, last.step, item)
                self.items_done += 1
                if on_done is not None:
                    on_done()
        finally:
            self._halt.set()
            for thread in threads:
                thread.join()

    def _run_inline(
        self, items: Iterable[Any], until: threading.Event | None, on_done: Callable[[], object] | None
    ) -> None:
        iterator = iter(items)
        try:
            while until is None or not until.is_set():
                try:
                    item = self._timed(self._read_stage, 0, next, iterator)
                except StopIteration:
                    break
                except Exception as error:
                    self._noted(self._read_stage, error)
                    raise
                for stage in self._stages:
                    try:
                        item = self._timed(stage.name, 0, stage.step, item)
                    except Exception as error:
                        self._noted(stage.name, error)
                        raise
                self.items_done += 1
                if on_done is not None:
                    on_done()
        finally:
            self._halt.set()
            if isinstance(iterator, Generator):
                iterator.close()

    def _timed(self, stage: str, worker: int, step: Callable[[Any], Any], item: Any) -> Any:
        start_s = time.perf_counter()
        try:
            return step(item)
        finally:
            self._busy_s[stage][worker] += time.perf_counter() - start_s

    def _put(self, target: queue.Queue[Any], item: Any) -> bool:
        """Hand an item on; False when the run is over (nobody will take it)."""
        while not self._halt.is_set():
            try:
                target.put(item, timeout=_POLL_S)
                return True
            except queue.Full:
                continue
        return False

    def _get(self, source: queue.Queue[Any]) -> Any:
        while True:
            try:
                return source.get(timeout=_POLL_S)
            except queue.Empty:
                if self._halt.is_set():
                    return _END

    @staticmethod
    def _noted(stage: str, error: BaseException) -> BaseException:
        error.add_note(f"raised in the {stage} stage of the perception chain")
        return error

    @classmethod
    def _failure(cls, stage: str, error: BaseException) -> _Failure:
        return _Failure(cls._noted(stage, error))

    def _read(self, items: Iterable[Any], until: threading.Event | None) -> None:
        iterator = iter(items)
        downstream = self._queues[0]
        try:
            while until is None or not until.is_set():
                start_s = time.perf_counter()
                try:
                    item = next(iterator)
                except StopIteration:
                    break
                finally:
                    self._busy_s[self._read_stage][0] += time.perf_counter() - start_s
                if not self._put(downstream, item):
                    return
            self._put(downstream, _END)
        except BaseException as error:  # noqa: BLE001 - handed to the caller, which raises it
            self._put(downstream, self._failure(self._read_stage, error))
        finally:
            if isinstance(iterator, Generator):
                iterator.close()  # in this thread: a capture is released where it was read

    def _work(self, index: int, worker: int, turns: _Turns) -> None:
        """One worker of a stage: items taken in turn, results (an end, a failure too) handed on in turn."""
        stage, upstream, downstream = self._stages[index], self._queues[index], self._queues[index + 1]
        step = stage.steps[worker]
        while (taken := turns.take(lambda: self._get(upstream))) is not None:
            number, item = taken
            result = item
            if item is not _END and not isinstance(item, _Failure):
                try:
                    result = self._timed(stage.name, worker, step, item)
                except BaseException as error:  # noqa: BLE001 - handed to the caller, which raises it
                    result = self._failure(stage.name, error)
                    turns.close()
            if not turns.wait(number, self._halt):
                return
            handed = self._put(downstream, result)
            turns.handed()
            if not handed or result is _END or isinstance(result, _Failure):
                return
