"""The receiver's worker pool: records reconstructed on threads, released in order.

::

    pipeline = Pipeline(workers=2)
    pipeline.submit(item, work, stream=key)      # work(ready) runs on a worker thread
    pipeline.place(item)                         # no work, only a place in the order
    for item, result, error in pipeline.released():
        ...                                      # in submission order
    pipeline.wake_fd                             # readable when a result is ready (poll it)
    pipeline.close()

``work`` is called on a worker thread with one argument, ``ready``: a callable the
work calls once it has finished the part that must run in stream order (a sensor's
stream decoder keeps its previous frame, so the records of one stream decode one
after the other).  Everything after ``ready()`` (densification) runs in parallel
with the next record of the same stream; records of other streams never wait.  The
numerical kernels release the GIL (numba ``nogil``), so two threads use two cores.

Ordering without deadlock: the task queue hands tasks out in submission order, so the
task a worker waits on (the previous record of its stream) was handed out earlier
and is running or done; the wait never reaches a task still in the queue.

The pool holds only what it was given: the caller bounds it (``inflight``) and keeps
its own backlog, which is where a live receiver drops the oldest record when it falls
behind.
"""

import os
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Hashable, Iterator
from typing import Any

from .wire import Message, Parts

#: A worker's job: its task, the work, the event of the stream's task before it, its own event.
Job = tuple["_Task", "Callable[[Callable[[], None]], Any]", "threading.Event | None", threading.Event]

__all__ = ["Pipeline", "Arrival"]


class Pipeline:
    """``workers`` threads; results released in the order the work was submitted."""

    def __init__(self, workers: int, name: str = "reconstruct") -> None:
        if workers < 1:
            raise ValueError(f"a pipeline needs at least one worker, got {workers}")
        self.workers = workers
        self._tasks: "queue.SimpleQueue[Job | None]" = queue.SimpleQueue()   # None stops a worker
        self._queue: "deque[tuple[Any, _Task]]" = deque()          # (item, task), in submission order
        self._streams: "dict[Hashable, threading.Event]" = {}     # stream -> the event its last task sets
        self._working = 0
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        # Daemon threads: a worker stuck in a record cannot hold the process's exit
        # (concurrent.futures joins its threads at exit).
        self._threads = [threading.Thread(target=self._worker, name=f"{name}-{index}", daemon=True)
                         for index in range(workers)]
        for thread in self._threads:
            thread.start()

    @property
    def wake_fd(self) -> int:
        """A file descriptor that becomes readable when a result is ready."""
        return self._wake_r

    @property
    def inflight(self) -> int:
        """Tasks with work submitted and not yet released."""
        return self._working

    @property
    def queued(self) -> int:
        """Everything not yet released: the tasks and the places."""
        return len(self._queue)

    def submit(self, item: Any, work: "Callable[[Callable[[], None]], Any]", stream: "Hashable | None" = None) -> None:
        """Run ``work(ready)`` on a worker; ``item`` comes back with its result.  Tasks
        with the same ``stream`` key run their part before ``ready()`` one at a time,
        in submission order."""
        before = self._streams.get(stream) if stream is not None else None
        turn = threading.Event()
        if stream is not None:
            self._streams[stream] = turn
        task = _Task()
        task.work, task.stream, task.turn = True, stream, turn
        self._working += 1
        self._tasks.put((task, work, before, turn))
        self._queue.append((item, task))

    def place(self, item: Any) -> None:
        """``item`` comes back in its place in the order, with no result: what needs no
        work (a record refused on arrival, or dropped) keeps the output in arrival order."""
        task = _Task()
        task.done = True
        self._queue.append((item, task))

    def _worker(self):
        while True:
            job = self._tasks.get()
            if job is None:
                return
            task, work, before, turn = job
            if before is not None:
                before.wait()
            try:
                task.result = work(turn.set)
            except BaseException as exc:          # the record's failure, handed to the caller
                task.error = exc
            finally:
                turn.set()                        # also when the work failed or never called ready()
                task.done = True
                self._wake()

    def _wake(self):
        try:
            os.write(self._wake_w, b"\0")
        except OSError:                           # full (a wake is pending anyway) or closed
            pass

    def released(self) -> "Iterator[tuple[Any, Any, BaseException | None]]":
        """(item, result, exception) of the finished tasks at the head, in submission order."""
        try:
            while os.read(self._wake_r, 4096):
                pass
        except BlockingIOError:
            pass
        while self._queue and self._queue[0][1].done:
            item, task = self._queue.popleft()
            self._working -= task.work
            if task.stream is not None and self._streams.get(task.stream) is task.turn:
                del self._streams[task.stream]        # nothing of that stream is pending: no state kept
            yield item, task.result, task.error

    @property
    def streams(self) -> int:
        """Streams with a task pending (their ordering is kept until it is released)."""
        return len(self._streams)

    def close(self, wait_s: float = 2.0) -> None:
        """Stop the workers once what is running is done, waiting at most ``wait_s`` in
        all (a worker stuck in a record is abandoned: a daemon thread, it ends with the
        process).  Work not yet started is dropped."""
        self._queue.clear()
        self._working = 0
        try:
            while True:
                self._tasks.get_nowait()
        except queue.Empty:
            pass
        for _ in self._threads:
            self._tasks.put(None)
        deadline = time.monotonic() + wait_s
        for thread in self._threads:
            thread.join(max(0.0, deadline - time.monotonic()))
        if not any(thread.is_alive() for thread in self._threads):    # else one may still write to it
            for fd in (self._wake_r, self._wake_w):
                os.close(fd)


class Arrival:
    """A message in the receiver's hands, from arrival to its sinks: its frames, where
    it came from (reliable: endpoint, epoch, spool seq), when, the unpacked message,
    the sequence gap before it, and, for what needs no work, its ``action`` (a
    delivery event, or a drop)."""

    __slots__ = ("parts", "delivery", "received_ns", "message", "gap", "action")

    def __init__(self, parts: "Parts | None", delivery: "tuple[str, int, int] | None", received_ns: int,
                 action: "tuple[Any, ...] | None" = None) -> None:
        self.parts, self.delivery, self.received_ns, self.action = parts, delivery, received_ns, action
        self.message: "Message | None" = None
        self.gap = 0

    def dropped(self) -> "Arrival":
        """This record as dropped (``behind``): what its log line needs, not its bytes."""
        assert self.message is not None                   # only an unpacked record waits to be dropped
        self.action = ("behind", self.message.sensor, self.message.seq, len(self.message.payload))
        self.parts = self.message = None
        return self

    def delivery_fields(self) -> "dict[str, Any]":
        """Its log line's endpoint, epoch and spool_seq (reliable), or nothing."""
        return {} if self.delivery is None else dict(zip(("endpoint", "epoch", "spool_seq"), self.delivery))


class _Task:
    __slots__ = ("done", "result", "error", "work", "stream", "turn")

    def __init__(self) -> None:
        self.done, self.work = False, False
        self.result: Any = None
        self.error: "BaseException | None" = None
        self.stream: "Hashable | None" = None
        self.turn: "threading.Event | None" = None
