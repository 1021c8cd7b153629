"""The encoder's worker pool: threads (or processes) that encode frames, results back in order.

::

    pool = WorkerPool(context, 2, worker_loop)     # returns once every worker said hello
    pool.submit(spec, parts)                       # any free worker
    pool.submit(spec, parts, pin="cam0")           # always the same worker for this key
    pool.collect()                                 # take the replies that have arrived
    for reply in pool.released(timeout_s=5):       # in submission order, timeouts included
        ...
    pool.restart_dead()                            # liveness: a dead worker is started again
    pool.close()

Workers PULL from a shared PUSH socket (a frame goes to whichever worker is free, and
a dead worker is skipped) and from one PUSH socket of their own (a pinned key, such
as a sensor whose stream keeps its previous frame, always goes to the same worker);
results come back on one PULL.  ``target(context, task_endpoints, result_endpoint,
alive, handoff)`` is the worker's loop; it runs until told ``stop`` or until ``alive()``
is false.  A task is ``[task id, spec, frames...]``; a thread worker's frames are not on
the socket but in ``handoff[task id]`` (a dict the threads share), which it pops.

Two kinds of worker, one protocol:

* ``kind="threads"`` (the default): threads of this process over ``inproc://``
  sockets.  A frame is handed over by reference (``handoff``), and the compact
  kernels release the GIL (``nogil``), so two threads encode on two cores.  Measured
  in ``results/pipeline.md``: 5.8-7.0 ms of CPU a frame at 30-90 fps against
  6.5-8.1 ms with processes, and READY in 0.9 s against 1.2-1.4 s.
* ``kind="processes"``: spawned processes over loopback TCP.  Each 600 KB frame
  crosses a socket a second time, but a worker that crashes (a segfault in a native
  library) takes only itself down, and the same design spreads over machines by
  pointing workers at another host.

A reply is ``[task id, b"ok", figures, record frames...]`` or ``[task id, b"error",
reason, message]``; a task with no reply within ``timeout_s`` is released as the
error ``encode_timeout`` (its worker may have died: :meth:`restart_dead` restarts it).
"""

import itertools
import multiprocessing
import os
import struct
import threading
import time
import zlib
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import zmq

    from .wire import Parts            # (not at run time: the settings table imports this module)

__all__ = ["WorkerPool", "PoolError", "WORKER_KINDS", "TASK_ID"]

WORKER_KINDS = ("threads", "processes")
TASK_ID = struct.Struct("<Q")               # a task's first frame
_HELLO = [b"hello"]
_pools = itertools.count()               # inproc names are per context: one prefix per pool


class PoolError(RuntimeError):
    """The pool could not start."""


def _process_main(target, task_endpoints, result_endpoint):
    """A worker process: its own context, and it stops when its parent is gone.

    An encoder killed outright (SIGKILL) cannot tell its workers to stop; a worker left
    behind would reconnect to the dead encoder's ports for ever and take frames from
    whatever binds them next.  So ``alive`` checks that the parent lives."""
    import signal

    import zmq
    signal.signal(signal.SIGINT, signal.SIG_IGN)     # the main process decides when we stop
    parent = os.getppid()
    context = zmq.Context()
    target(context, task_endpoints, result_endpoint, lambda: os.getppid() == parent, None)
    context.term()


def _until_closed(target, *args):
    """Run a worker thread's ``target``; the daemon's context closing under it (a start
    that failed after the pool began) ends it quietly, not with the thread's traceback."""
    import zmq
    try:
        target(*args)
    except zmq.ContextTerminated:
        pass


class _ThreadWorker:
    """A worker thread, with the liveness calls of a multiprocessing.Process."""

    def __init__(self, target, context, task_endpoints, result_endpoint, handoff, name):
        self._stop = threading.Event()
        self.thread = threading.Thread(target=_until_closed, name=name, daemon=True,
                                       args=(target, context, task_endpoints, result_endpoint,
                                             lambda: not self._stop.is_set(), handoff))
        self.thread.start()

    @property
    def exitcode(self):
        return None if self.thread.is_alive() else 1

    def describe(self):
        return f"worker thread {self.thread.name} stopped"

    def join(self, timeout):
        self._stop.set()
        self.thread.join(timeout)

    def is_alive(self):
        return self.thread.is_alive()

    def terminate(self):
        """A thread cannot be killed: it is a daemon thread and dies with the process."""


class WorkerPool:
    """``workers`` threads or processes (``kind``) running ``target``."""

    def __init__(self, context: "zmq.Context[Any]", workers: int, target: "Callable[..., object]",
                 kind: str = "threads", start_timeout_s: float = 300.0) -> None:
        import zmq
        if kind not in WORKER_KINDS:
            raise ValueError(f"worker kind {kind!r}: expected one of {', '.join(WORKER_KINDS)}")
        self._zmq = zmq
        self._context, self._target, self.kind = context, target, kind
        self._prefix = f"inproc://surfpatch-pool-{os.getpid()}-{next(_pools)}"
        self.results = self._bound(zmq.PULL, "results")
        result_endpoint = self._endpoint(self.results)
        self._shared = self._bound(zmq.PUSH, "shared")
        shared = self._endpoint(self._shared)
        self._own = [self._bound(zmq.PUSH, f"own-{index}") for index in range(workers)]
        self._args = [([shared, self._endpoint(sock)], result_endpoint) for sock in self._own]
        self.handoff: "dict[int, Any]" = {}      # threads: task id -> its frames, taken by the worker
        self.workers = [self._spawn(index) for index in range(workers)]
        self._pending: "dict[int, list[bytes] | None]" = {}   # task id -> reply, None while it is encoded
        self._submitted_at: "dict[int, float]" = {}
        self._next_id = self._next_release = 0
        self._wait_for_hellos(start_timeout_s)

    def _bound(self, socket_type, name):
        sock = self._context.socket(socket_type)
        sock.setsockopt(self._zmq.LINGER, 0)
        if self.kind == "threads":
            sock.bind(f"{self._prefix}-{name}")
        else:
            sock.bind_to_random_port("tcp://127.0.0.1")
        return sock

    def _endpoint(self, sock):
        return sock.getsockopt(self._zmq.LAST_ENDPOINT).decode()

    def _spawn(self, index):
        task_endpoints, result_endpoint = self._args[index]
        if self.kind == "threads":
            return _ThreadWorker(self._target, self._context, task_endpoints, result_endpoint, self.handoff,
                                 f"encode-{index}")
        worker = multiprocessing.get_context("spawn").Process(
            target=_process_main, args=(self._target, task_endpoints, result_endpoint), daemon=True)
        worker.start()
        worker.describe = lambda: f"worker process {worker.pid} exited with {worker.exitcode}"
        return worker

    def _wait_for_hellos(self, timeout_s):
        """Return when every worker has imported the codec and said hello: a frame
        submitted earlier would wait in the queue and could time out."""
        waiting_for = len(self.workers)
        deadline = time.monotonic() + timeout_s
        while waiting_for and time.monotonic() < deadline:
            if self.results.poll(200) and self.results.recv_multipart() == _HELLO:
                waiting_for -= 1
            if any(worker.exitcode is not None for worker in self.workers):
                self.close()
                raise PoolError("a worker died while starting")
        if waiting_for:
            self.close()
            raise PoolError(f"workers did not start within {timeout_s:g} s")

    @property
    def inflight(self) -> int:
        """Tasks submitted and not yet released."""
        return len(self._pending)

    def submit(self, spec: bytes, parts: "Parts", pin: "str | None" = None) -> bool:
        """Queue a task: ``spec`` (bytes) and the frames ``parts``; ``pin`` sends it to
        the worker that key always goes to.  False when that worker cannot take it now
        (it is restarting): nothing was queued."""
        task_id = self._next_id
        if self.kind == "threads":
            # The frames go by reference (the socket carries the id): a zero-copy send
            # of 600 KB costs pyzmq a message to its garbage-collector thread per frame,
            # more than the main thread's whole share of the work (profiled).
            self.handoff[task_id] = parts
            task = [TASK_ID.pack(task_id), spec]
        else:
            task = [TASK_ID.pack(task_id), spec, *parts]
        sock = self._shared if pin is None else self._own[zlib.crc32(pin.encode()) % len(self._own)]
        try:
            sock.send_multipart(task, 0 if pin is None else self._zmq.NOBLOCK)
        except self._zmq.Again:
            self.handoff.pop(task_id, None)
            return False
        self._next_id += 1
        self._pending[task_id] = None
        self._submitted_at[task_id] = time.monotonic()
        return True

    def collect(self) -> None:
        """Take every reply that has arrived."""
        while self.results.poll(0):
            reply = self.results.recv_multipart()
            if reply == _HELLO:                      # a restarted worker is up
                continue
            task_id = TASK_ID.unpack(reply[0])[0]
            if task_id in self._pending:
                self._pending[task_id] = reply

    def released(self, timeout_s: float) -> "Iterator[list[bytes]]":
        """The replies at the head of the queue, in submission order; a head that has
        waited longer than ``timeout_s`` is released as ``encode_timeout``."""
        now = time.monotonic()
        while self._next_release in self._pending:
            reply = self._pending[self._next_release]
            if reply is None:
                if now - self._submitted_at[self._next_release] <= timeout_s:
                    return
                reply = [b"", b"error", b"encode_timeout", f"no result within {timeout_s:g} s".encode()]
                self.handoff.pop(self._next_release, None)       # a dead thread's frame is not kept
            del self._pending[self._next_release], self._submitted_at[self._next_release]
            self._next_release += 1
            yield reply

    def restart_dead(self) -> "list[str]":
        """Start again every worker that died; return what each one was."""
        dead: "list[str]" = []
        for index, worker in enumerate(self.workers):
            if worker.exitcode is not None:
                dead.append(worker.describe())
                self.workers[index] = self._spawn(index)
        return dead

    def close(self) -> None:
        """Tell every worker to stop (each has its own socket), wait 2 s, terminate the
        rest, close the sockets.  Tasks still pending are abandoned."""
        for sock in self._own:
            try:
                sock.send_multipart([b"stop"], self._zmq.NOBLOCK)
            except self._zmq.Again:
                pass
        for worker in self.workers:
            worker.join(timeout=2)
            if worker.is_alive():
                worker.terminate()
        for sock in [*self._own, self._shared, self.results]:
            sock.close(linger=0)
