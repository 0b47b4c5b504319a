"""A chain of stages, each in its own thread, joined by bounded queues, so they overlap.

While the detector works on frame n, the reader decodes frame n + 1 and the tracker steps on
frame n − 1. That is real parallelism on a 2-core vehicle because the expensive calls release the
GIL: OpenCV's DNN forward pass and its video decoding run in C++ without it. Each stage is one
thread and the queues are FIFO, so every stage sees the items in the source's order; the queues
are bounded, so a slow stage holds the ones before it back instead of piling frames up in memory.

The last stage runs in the caller's thread, where a KeyboardInterrupt lands. An exception in any
stage travels down the queues behind the items before it (so those are still finished) and is
raised again in the caller, the same exception with a note naming the stage; then, as on any
exit, every thread is told to stop and is joined before ``run`` returns or raises.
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
    """A named step taking one item and returning what the next stage takes."""

    name: str
    step: Callable[[Any], Any]


@dataclass(frozen=True)
class _Failure:
    error: BaseException


_END = object()


class StagedRun:
    """One pass of items through the stages; ``busy_s`` and ``items_done`` are kept up to date, so
    they are right after an interrupt too."""

    def __init__(self, read_stage: str, stages: Sequence[Stage], queue_items: int) -> None:
        if not stages:
            raise ValueError("a staged run needs at least one stage after reading")
        names = [read_stage, *(stage.name for stage in stages)]
        if len(set(names)) != len(names):
            raise ValueError(f"stage names must differ, got {names}")
        if queue_items < 1:
            raise ValueError(f"queue_items must be >= 1, got {queue_items}")
        self._read_stage = read_stage
        self._stages = tuple(stages)
        self._queues: list[queue.Queue[Any]] = [queue.Queue(maxsize=queue_items) for _ in stages]
        self._halt = threading.Event()
        self.busy_s: dict[str, float] = dict.fromkeys(names, 0.0)  # each entry written by its stage's thread only
        self.items_done = 0

    def run(
        self, items: Iterable[Any], until: threading.Event | None = None, on_done: Callable[[], object] | None = None
    ) -> None:
        """Every item through every stage, or until ``until`` is set (then like the end of ``items``);
        ``on_done`` is called in the caller's thread after each item's last stage."""
        if self._halt.is_set():
            raise RuntimeError("a staged run runs once: its queues are spent")
        threads = [threading.Thread(target=self._read, args=(items, until), name=f"fedvru-{self._read_stage}", daemon=True)]
        threads += [
            threading.Thread(target=self._work, args=(index,), name=f"fedvru-{stage.name}", daemon=True)
            for index, stage in enumerate(self._stages[:-1])
        ]
        for thread in threads:
            thread.start()
        last = self._stages[-1]
        try:
            while (item := self._get(self._queues[-1])) is not _END:
                if isinstance(item, _Failure):
                    raise item.error
                self._timed(last, item)
                self.items_done += 1
                if on_done is not None:
                    on_done()
        finally:
            self._halt.set()
            for thread in threads:
                thread.join()

    def _timed(self, stage: Stage, item: Any) -> Any:
        start_s = time.perf_counter()
        try:
            return stage.step(item)
        finally:
            self.busy_s[stage.name] += time.perf_counter() - start_s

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

    def _fail(self, stage: str, error: BaseException, downstream: queue.Queue[Any]) -> None:
        error.add_note(f"raised in the {stage} stage of the perception chain")
        self._put(downstream, _Failure(error))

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
                    self.busy_s[self._read_stage] += time.perf_counter() - start_s
                if not self._put(downstream, item):
                    return
            self._put(downstream, _END)
        except BaseException as error:  # noqa: BLE001 - handed to the caller, which raises it
            self._fail(self._read_stage, error, downstream)
        finally:
            if isinstance(iterator, Generator):
                iterator.close()  # in this thread: a capture is released where it was read

    def _work(self, index: int) -> None:
        stage, upstream, downstream = self._stages[index], self._queues[index], self._queues[index + 1]
        while (item := self._get(upstream)) is not _END:
            if isinstance(item, _Failure):
                self._put(downstream, item)
                return
            try:
                result = self._timed(stage, item)
            except BaseException as error:  # noqa: BLE001 - handed to the caller, which raises it
                self._fail(stage.name, error, downstream)
                return
            if not self._put(downstream, result):
                return
        self._put(downstream, _END)
