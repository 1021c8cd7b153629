"""The daemons' Prometheus metrics, named and shaped as Prometheus asks.

* Names are ``surfpatch_<daemon>_<what>[_<unit>]``; counters get ``_total`` from the
  client, so bytes counters read ``..._received_bytes_total``.
* Every reason a daemon knows is a label value from the start (at 0), so ``rate()`` and
  alerts see a series before its first event.
* ``sensor`` labels are bounded: the first :data:`MAX_SENSORS` sensors get their own,
  later ones share ``other``, so a flood of sensor names cannot grow the registry.
* Each registry has the process and platform collectors and
  ``surfpatch_build_info{daemon, version, codec_id}``; no ``_created`` series.
"""

from collections.abc import Callable, Iterable, Iterator
from importlib import metadata
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from prometheus_client import CollectorRegistry, Counter, Gauge
    from prometheus_client.core import Metric

    from .delivery import ReliableSender
    from .spool import Spool

__all__ = ["new_registry", "reason_counter", "held_gauge", "SensorLabels", "MAX_SENSORS", "WIRE_REASONS",
           "SpoolCollector", "MetricsServer"]

MAX_SENSORS = 32

#: The wire's rejection reasons (:mod:`.wire`, :func:`.lifecycle.recv_bounded`).
WIRE_REASONS = ("bad_parts", "bad_signature", "bad_version", "bad_topic", "bad_header", "header_too_large",
                "bad_shape", "oversize", "bad_dtype", "size_mismatch", "bad_sensor", "bad_camera", "too_many_parts",
                "bad_checksum")


def new_registry(daemon: str, codec_id: str = "") -> "CollectorRegistry":
    """A registry of the daemon's own, with the process, platform and build metrics."""
    from prometheus_client import CollectorRegistry, Gauge, PlatformCollector, ProcessCollector
    from prometheus_client import disable_created_metrics
    disable_created_metrics()
    registry = CollectorRegistry()
    ProcessCollector(registry=registry)
    PlatformCollector(registry=registry)
    build = Gauge("surfpatch_build_info", "the surfpatch daemon running, its version and codec",
                  ["daemon", "version", "codec_id"], registry=registry)
    try:
        version = metadata.version("surfpatch")       # the installed distribution's (the app's own __version__)
    except metadata.PackageNotFoundError:
        version = "unknown"
    build.labels(daemon, version, codec_id).set(1)
    return registry


def reason_counter(name: str, documentation: str, reasons: "Iterable[str]",
                   registry: "CollectorRegistry", label: str = "reason") -> "Counter":
    """A counter labelled by ``label`` (``reason``), every known value present at 0."""
    from prometheus_client import Counter
    counter = Counter(name, documentation, [label], registry=registry)
    for reason in reasons:
        counter.labels(reason)
    return counter


def held_gauge(name: str, documentation: str, sources: "dict[str, Callable[[], float]]",
               registry: "CollectorRegistry") -> "Gauge":
    """A gauge labelled ``what``, each value read at scrape time from ``sources[what]()``
    (what a daemon holds: cache bytes, decoders, queued records)."""
    from prometheus_client import Gauge
    gauge = Gauge(name, documentation, ["what"], registry=registry)
    for what, read in sources.items():
        gauge.labels(what).set_function(read)
    return gauge


class SensorLabels:
    """The ``sensor`` label value of each sensor: its own name for the first
    :data:`MAX_SENSORS`, ``other`` after that."""

    def __init__(self, limit: int = MAX_SENSORS) -> None:
        self.limit = limit
        self._known: "set[str]" = set()

    def __call__(self, sensor):
        if sensor in self._known:
            return sensor
        if len(self._known) < self.limit:
            self._known.add(sensor)
            return sensor
        return "other"


class SpoolCollector:
    """The reliable encoder's spool and receivers, read at each scrape (the main loop
    owns them; these reads are of sizes and copies, safe from the metrics thread):

    * ``surfpatch_encoder_spool_bytes`` and ``..._spool_entries``: what is stored;
    * ``..._spool_unacked_age_seconds``: since the segment holding the oldest
      unacknowledged record was last written (a lower bound of that record's age;
      0 when every receiver is up to date);
    * ``..._receiver_lag_records{receiver}``: records stored beyond each receiver's
      acknowledgement (the first :data:`MAX_SENSORS` receivers by name, the rest as
      ``other``, their largest lag);
    * ``..._spool_evicted_total`` (unacknowledged records removed for age) and
      ``..._resent_total`` (records sent again to a receiver that came back).
    Gaps the receivers are told of are ``surfpatch_encoder_drops_total{reason="spool_gap"}``."""

    def __init__(self, spool: "Spool", sender: "ReliableSender", clock: "Callable[[], float] | None" = None) -> None:
        import time
        self.spool, self.sender, self.clock = spool, sender, clock or time.monotonic    # the spool's ages

    def collect(self) -> "Iterator[Metric]":
        from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
        spool = self.spool
        segments = list(spool.segments)
        acks = dict(spool.acks)
        last = spool.durable_seq - 1
        yield GaugeMetricFamily("surfpatch_encoder_spool_bytes", "bytes in the spool",
                                value=sum(segment.size for segment in segments))
        yield GaugeMetricFamily("surfpatch_encoder_spool_entries", "records in the spool",
                                value=sum(len(segment.entries) for segment in segments))
        acked_by_all = min(acks.values()) if acks else last
        behind = [segment for segment in segments if segment.last_seq > acked_by_all]
        yield GaugeMetricFamily("surfpatch_encoder_spool_unacked_age_seconds",
                                "since the segment of the oldest unacknowledged record was written",
                                value=max(0.0, self.clock() - behind[0].written_s) if behind else 0.0)
        lag = GaugeMetricFamily("surfpatch_encoder_receiver_lag_records", "records beyond a receiver's "
                                "acknowledgement", labels=["receiver"])
        names = sorted(acks)
        for name in names[:MAX_SENSORS]:
            lag.add_metric([name], max(0, last - acks[name]))
        if len(names) > MAX_SENSORS:
            lag.add_metric(["other"], max(max(0, last - acks[name]) for name in names[MAX_SENSORS:]))
        yield lag
        yield CounterMetricFamily("surfpatch_encoder_spool_evicted", "unacknowledged records removed for age",
                                  value=spool.counts["evicted"])
        yield CounterMetricFamily("surfpatch_encoder_resent", "records sent again to a receiver that came back",
                                  value=self.sender.resent)


class MetricsServer:
    """``GET /metrics`` of ``registry`` from one thread, whatever the connections.

    prometheus_client's own server starts a thread per connection, against the units'
    task limit, and a thousand idle connections spun it.  Here one thread multiplexes
    every connection with a selector: a client gets ``timeout_s`` to send its request
    and take the answer, at most ``max_connections`` are open (the oldest is closed for
    a new one), and a request is read into at most 8 KiB.  A scrape answers while any
    number of clients sit idle."""

    def __init__(self, registry: "CollectorRegistry", host: str, port: int, timeout_s: float = 5.0,
                 max_connections: int = 64) -> None:
        import selectors
        import socket
        import threading
        self.registry, self.timeout_s, self.max_connections = registry, timeout_s, max_connections
        self.listener = socket.create_server((host, port), backlog=128)
        self.listener.setblocking(False)
        self.port = self.listener.getsockname()[1]
        self.selector = selectors.DefaultSelector()
        self.selector.register(self.listener, selectors.EVENT_READ)
        self.clients: "dict[socket.socket, list[Any]]" = {}   # socket -> [deadline, received, to send]
        self.failures = 0                                # turns that raised (each closed every client)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, name="metrics", daemon=True)
        self.thread.start()

    def _answer(self, request):
        from prometheus_client.exposition import choose_encoder
        head_line, *header_lines = request.split(b"\r\n")
        line = head_line.split()
        if len(line) < 2 or line[0] not in (b"GET", b"HEAD"):
            return b"HTTP/1.1 405 Method Not Allowed\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
        if line[1].split(b"?")[0] not in (b"/metrics", b"/"):
            return b"HTTP/1.1 404 Not Found\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
        # Prometheus asks for OpenMetrics (Accept: application/openmetrics-text); anything
        # else gets the classic text format, as prometheus_client's own server does.
        accept = next((value for name, _, value in (h.partition(b":") for h in header_lines)
                       if name.strip().lower() == b"accept"), b"")
        encoder, content_type = choose_encoder(accept.decode("latin-1").strip())
        body = encoder(self.registry)
        head = (f"HTTP/1.1 200 OK\r\nContent-Type: {content_type}\r\nContent-Length: {len(body)}\r\n"
                f"Connection: close\r\n\r\n").encode()
        return head + (body if line[0] == b"GET" else b"")

    def _close(self, sock):
        try:
            self.selector.unregister(sock)
        except (KeyError, ValueError):
            pass
        self.clients.pop(sock, None)
        sock.close()

    def _serve(self):
        while not self._stop.is_set():
            try:
                self._turn()
            except Exception:                            # noqa: BLE001 (this server must not die of one client)
                self.failures += 1
                for sock in list(self.clients):
                    self._close(sock)
        for sock in list(self.clients):
            self._close(sock)
        self.selector.close()
        self.listener.close()

    @property
    def alive(self) -> bool:
        """Whether the server thread still serves (the daemons check, and restart it)."""
        return self.thread.is_alive()

    def _turn(self):
        """One select: serve what is ready, close who is out of time."""
        import selectors
        import time
        for key, _ in self.selector.select(0.2):
            sock = key.fileobj
            if sock is self.listener:
                self._accept(time.monotonic())
                continue
            state = self.clients.get(sock)
            if state is None:                        # closed earlier in this batch (an eviction)
                continue
            try:
                if state[2] is None:
                    chunk = sock.recv(4096)
                    state[1] += chunk
                    if not chunk or len(state[1]) > 8192:
                        self._close(sock)
                    elif b"\r\n\r\n" in state[1]:
                        state[2] = memoryview(self._answer(state[1]))
                        self.selector.modify(sock, selectors.EVENT_WRITE)
                else:
                    state[2] = state[2][sock.send(state[2]):]
                    if not state[2]:
                        self._close(sock)
            except OSError:
                self._close(sock)
        now = time.monotonic()
        for sock in [s for s, state in self.clients.items() if state[0] < now]:
            self._close(sock)                        # too slow: its time is up

    def _accept(self, now):
        import selectors
        try:
            sock, _ = self.listener.accept()
        except OSError:
            return
        if len(self.clients) >= self.max_connections:
            self._close(min(self.clients, key=lambda s: self.clients[s][0]))     # the oldest goes
        sock.setblocking(False)
        self.clients[sock] = [now + self.timeout_s, b"", None]
        self.selector.register(sock, selectors.EVENT_READ)

    def shutdown(self) -> None:
        self._stop.set()
        self.thread.join(2)
