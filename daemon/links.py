"""Links that do not die in silence: a connecting socket's ZeroMQ monitor, read.

libzmq ends a connection on a *protocol error* (a frame over ``MAXMSGSIZE``, a
malformed greeting) and, unlike a connection the peer closed, never connects it again:
one oversized message from a scanner ends its ingest for good, and a PUSH scanner
then blocks for ever.  Its monitor shows the difference::

    peer closed:      DISCONNECTED, then CONNECT_RETRIED (libzmq reconnects)
    protocol error:   DISCONNECTED, and nothing more

:class:`LinkWatch` reads a socket's monitor once a loop turn.  A DISCONNECTED that
no retry follows within ``grace_s`` is a dead link: it is reported (the daemon counts
and logs it under ``link_dropped``) and connected again.  A disconnect the peer made
is reported as ``peer`` and left to libzmq.
"""

import time
from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import zmq

__all__ = ["LinkWatch"]


class LinkWatch:
    """The monitor of ``sock``, which connects to ``endpoints``; ``report(kind,
    endpoint)`` hears ``"dropped"`` (reconnected here) or ``"peer"`` (libzmq retries)."""

    def __init__(self, sock: "zmq.Socket[bytes]", endpoints: "Iterable[str]", report: "Callable[[str, str], object]",
                 grace_s: float = 0.5, clock: "Callable[[], float]" = time.monotonic) -> None:
        import zmq
        self.zmq = zmq
        self.sock = sock
        self.endpoints = set(endpoints)
        self.report = report
        self.grace_s = grace_s
        self.clock = clock
        self.monitor = sock.get_monitor_socket(zmq.EVENT_DISCONNECTED | zmq.EVENT_CONNECT_RETRIED)
        self.pending: "list[tuple[float, str]]" = []     # (time, endpoint) of disconnects not yet retried

    def check(self) -> None:
        """Read the monitor; reconnect what libzmq gave up."""
        from zmq.utils.monitor import parse_monitor_message
        zmq = self.zmq
        while self.monitor.poll(0):
            event = parse_monitor_message(self.monitor.recv_multipart())
            endpoint = event["endpoint"].decode("utf-8", "replace")
            if event["event"] == zmq.EVENT_DISCONNECTED and endpoint in self.endpoints:
                self.pending.append((self.clock(), endpoint))
            elif event["event"] == zmq.EVENT_CONNECT_RETRIED and self.pending:
                # A retry names the resolved address, not the endpoint as connected, so
                # it answers the oldest disconnect (each retry follows its disconnect).
                self.report("peer", self.pending.pop(0)[1])
        now = self.clock()
        while self.pending and now - self.pending[0][0] > self.grace_s:
            _, endpoint = self.pending.pop(0)
            try:
                self.sock.disconnect(endpoint)
            except zmq.ZMQError:
                pass                       # libzmq has forgotten it already
            self.sock.connect(endpoint)
            self.report("dropped", endpoint)

    def close(self) -> None:
        self.sock.disable_monitor()
        self.monitor.close(linger=0)
