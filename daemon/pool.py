"""The encoder's worker pool: processes that encode frames, results back in order.

::

    pool = WorkerPool(context, 2, worker_main)     # spawned; returns once every worker said hello
    pool.submit(parts)                             # any free worker
    pool.submit(parts, pin="cam0")                 # always the same worker for this key
    pool.collect()                                 # take the replies that have arrived
    for reply in pool.released(timeout_s=5):       # in submission order, timeouts included
        ...
    pool.restart_dead()                            # liveness: a dead worker is started again
    pool.close()

Workers PULL from a shared PUSH socket (a frame goes to whichever worker is free, and
a dead worker is skipped) and from one PUSH socket of their own (a pinned key, such
as a sensor whose stream keeps its previous frame, always goes to the same worker);
results come back on one PULL.  All over loopback TCP, so the same design spreads
over machines by pointing workers at another host.

A reply is ``[task id, b"ok", figures, record frames...]`` or ``[task id, b"error",
reason, message]``; a task with no reply within ``timeout_s`` is released as the
error ``encode_timeout`` (its worker may have died: :meth:`restart_dead` restarts it).
"""

import multiprocessing
import struct
import time
import zlib

__all__ = ["WorkerPool", "PoolError"]

_ID = struct.Struct("<Q")
_HELLO = [b"hello"]


class PoolError(RuntimeError):
    """The pool could not start."""


class WorkerPool:
    """``workers`` processes running ``target(task_endpoints, result_endpoint)``."""

    def __init__(self, context, workers, target, start_timeout_s=60.0):
        import zmq
        self._zmq = zmq
        self._target = target
        self.results = context.socket(zmq.PULL)
        self.results.setsockopt(zmq.LINGER, 0)
        result_endpoint = f"tcp://127.0.0.1:{self.results.bind_to_random_port('tcp://127.0.0.1')}"
        self._shared = context.socket(zmq.PUSH)
        self._shared.setsockopt(zmq.LINGER, 0)
        shared = f"tcp://127.0.0.1:{self._shared.bind_to_random_port('tcp://127.0.0.1')}"
        self._own, self._args = [], []
        for _ in range(workers):
            sock = context.socket(zmq.PUSH)
            sock.setsockopt(zmq.LINGER, 0)
            port = sock.bind_to_random_port("tcp://127.0.0.1")
            self._own.append(sock)
            self._args.append(([shared, f"tcp://127.0.0.1:{port}"], result_endpoint))
        self.processes = [self._spawn(index) for index in range(workers)]
        self._pending = {}             # task id -> reply, or None while it is being encoded
        self._submitted_at = {}
        self._next_id = self._next_release = 0
        self._wait_for_hellos(start_timeout_s)

    def _spawn(self, index):
        worker = multiprocessing.get_context("spawn").Process(target=self._target, args=self._args[index],
                                                               daemon=True)
        worker.start()
        return worker

    def _wait_for_hellos(self, timeout_s):
        """Return when every worker has imported the codec and said hello: a frame
        submitted earlier would wait in the queue and could time out."""
        waiting_for = len(self.processes)
        deadline = time.monotonic() + timeout_s
        while waiting_for and time.monotonic() < deadline:
            if self.results.poll(200) and self.results.recv_multipart() == _HELLO:
                waiting_for -= 1
            if any(worker.exitcode is not None for worker in self.processes):
                self.close()
                raise PoolError("a worker process died while starting")
        if waiting_for:
            self.close()
            raise PoolError(f"workers did not start within {timeout_s:g} s")

    @property
    def inflight(self):
        """Tasks submitted and not yet released."""
        return len(self._pending)

    def submit(self, parts, pin=None):
        """Queue a task (its frames after the task id); ``pin`` sends it to the worker
        that key always goes to.  False when that worker cannot take it now (it is
        restarting): nothing was queued."""
        task_id = self._next_id
        task = [_ID.pack(task_id), *parts]
        if pin is None:
            self._shared.send_multipart(task, copy=False)
        else:
            worker = zlib.crc32(pin.encode()) % len(self._own)
            try:
                self._own[worker].send_multipart(task, self._zmq.NOBLOCK, copy=False)
            except self._zmq.Again:
                return False
        self._next_id += 1
        self._pending[task_id] = None
        self._submitted_at[task_id] = time.monotonic()
        return True

    def collect(self):
        """Take every reply that has arrived."""
        while self.results.poll(0):
            reply = self.results.recv_multipart()
            if reply == _HELLO:                      # a restarted worker is up
                continue
            task_id = _ID.unpack(reply[0])[0]
            if task_id in self._pending:
                self._pending[task_id] = reply

    def released(self, timeout_s):
        """The replies at the head of the queue, in submission order; a head that has
        waited longer than ``timeout_s`` is released as ``encode_timeout``."""
        now = time.monotonic()
        while self._next_release in self._pending:
            reply = self._pending[self._next_release]
            if reply is None:
                if now - self._submitted_at[self._next_release] <= timeout_s:
                    return
                reply = [b"", b"error", b"encode_timeout", f"no result within {timeout_s:g} s".encode()]
            del self._pending[self._next_release], self._submitted_at[self._next_release]
            self._next_release += 1
            yield reply

    def restart_dead(self):
        """Start again every worker that died; return (pid, exit code) of each."""
        dead = []
        for index, worker in enumerate(self.processes):
            if worker.exitcode is not None:
                dead.append((worker.pid, worker.exitcode))
                self.processes[index] = self._spawn(index)
        return dead

    def close(self):
        """Tell every worker to stop (each has its own socket), wait 2 s, terminate the
        rest, close the sockets.  Tasks still pending are abandoned."""
        for sock in self._own:
            try:
                sock.send_multipart([b"stop"], self._zmq.NOBLOCK)
            except self._zmq.Again:
                pass
        for worker in self.processes:
            worker.join(timeout=2)
            if worker.is_alive():
                worker.terminate()
        for sock in [*self._own, self._shared, self.results]:
            sock.close(linger=0)
