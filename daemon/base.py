"""The skeleton both daemons share: lifecycle, the loop, reload, metrics, shutdown.

:class:`Daemon` runs the part every surfpatch daemon has in common, and calls its
subclass at fixed points::

    run()
      _prepare()                         before the sockets (warm the kernels)
      open_context(_open_sockets)        the sockets; a failure is one line, exit 2
      READY=1, the "ready" event         (_ready_event)
      loop until SIGTERM/SIGINT, then drained (_drained, at most --drain-s):
        WATCHDOG=1
        SIGHUP -> reload()               _apply_reload(fresh settings), then the CURVE keys
        _turn(poll events, stopping)     the daemon's own work
        STATUS= every 5 s                (_status)
      _finish(), _close()                what is left is counted; every socket closed
      the "summary" event                (summary)

Signal handlers only set flags (:class:`.lifecycle.Signals`); the loop acts on them.
"""

import time
from collections import Counter
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from surfpatch.base import SurfpatchError

from .config import Settings
from .lifecycle import SequenceGaps, Signals, Watchdog, bind_retrying, network_socket, open_context, \
    raise_descriptor_limit, sd_notify, setup_logging

if TYPE_CHECKING:
    from .links import LinkWatch

__all__ = ["Daemon"]


class Daemon:
    """A daemon over resolved ``settings`` (:mod:`.config`); ``emit`` takes its
    machine-readable events (JSON lines on stdout from the command line)."""

    name = "daemon"                      # the subclass's: "encoder", "receiver"
    settings_table: list = []            # the subclass's: its config.Setting rows
    poll_ms = 100

    def __init__(self, settings: Settings, reload_settings: "Callable[[], Settings] | None" = None,
                 emit: "Callable[[Any], object]" = print) -> None:
        self.settings = settings
        self._reload_settings = reload_settings
        self.emit = emit
        self.log = setup_logging(f"surfpatch.{self.name}", settings["log-format"], settings["log-level"])
        self.counts: "Counter[str]" = Counter()          # plain mirror of the metrics, for the summary
        self.reason_metrics: "dict[str, Any]" = {}       # "error" / "drop" -> its labelled Prometheus counter
        self.sequences = SequenceGaps()
        self.subscribers = 0
        self._waiting = settings.get("wait-subscribers", 0) > 0
        # Opened by run(): a CurveServer, the PUB/XPUB socket, the /metrics server, the poller.
        self.curve: Any = None
        self.publisher: Any = None
        self.metrics_server: Any = None
        self.poller: Any = None
        self.link_watches: "list[LinkWatch]" = []        # one per connecting socket (:mod:`.links`)
        self.watchdog = Watchdog()       # ticked by the loop, and by long work in it (a large mesh)

    # ----------------------------------------------------------- the subclass's part
    def _prepare(self):
        """Before the sockets open."""

    def _open_sockets(self, context):
        raise NotImplementedError

    def _polled_sockets(self):
        """Sockets the loop always waits on, besides the publisher."""
        return []

    def _ready_event(self):
        return {"event": "ready"}

    def _turn(self, events, stopping):
        """One turn of the loop: ``events`` from the poller, ``stopping`` once a stop
        signal came."""
        raise NotImplementedError

    def _drained(self, stopping_for_s):
        """Whether the daemon may stop now (``stopping_for_s`` after the signal)."""
        return True

    def _apply_reload(self, fresh):
        """Take what reloads from ``fresh`` settings; raise ValueError or
        SurfpatchError to refuse them (the running settings stay)."""

    def _status(self):
        return ""

    def _finish(self):
        """After the loop, before the sockets close."""

    def _close_sockets(self):
        """Close the daemon's own sockets (the publisher is closed by :meth:`_close`)."""

    def summary(self) -> "dict[str, Any]":
        raise NotImplementedError

    # --------------------------------------------------------------------- shared
    def run(self, signals: "Signals | None" = None) -> int:
        """Serve until SIGTERM/SIGINT; return the exit status."""
        import zmq
        self.zmq = zmq
        signals = signals or Signals().install()
        raise_descriptor_limit()
        self._prepare()
        self.context = open_context(self._open, self.name)
        self.poller = zmq.Poller()
        for sock in ([self.publisher] if self.publisher is not None else []) + self._polled_sockets():
            self.poller.register(sock, zmq.POLLIN)
        sd_notify("READY=1")
        ready = self._ready_event()
        self.emit(ready)
        self.log.info("ready", extra={"fields": {k: v for k, v in ready.items() if k != "event"}})
        started, stopping_at, last_status = time.monotonic(), None, 0.0
        try:
            while True:
                self.watchdog.tick()
                for watch in self.link_watches:
                    watch.check()
                if signals.reload:
                    signals.reload = False
                    self.reload()
                if signals.stop and stopping_at is None:
                    sd_notify("STOPPING=1")
                    self.log.info("stopping")
                    stopping_at = time.monotonic()
                if stopping_at is not None and self._drained(time.monotonic() - stopping_at):
                    break
                self._turn(self._poll(stopping_at is not None), stopping_at is not None)
                if time.monotonic() - last_status > 5:
                    sd_notify(f"STATUS={self._status()}")
                    self._check_metrics_server()
                    last_status = time.monotonic()
        finally:
            self._finish()
            self._close()
        summary = self.summary()
        summary["elapsed_s"] = round(time.monotonic() - started, 3)
        self.emit(summary)
        self.log.info("stopped")
        return 0

    def _poll(self, stopping):
        return dict(self.poller.poll(self.poll_ms))

    def _open(self, context):
        self.context = context
        if self.settings["metrics-port"]:        # first: a taken port fails before any worker starts
            from .metrics import MetricsServer
            try:
                self.metrics_server = MetricsServer(self.registry, self.settings["metrics-host"],
                                                    self.settings["metrics-port"])
            except OSError as exc:
                raise SurfpatchError(f"{self.name}: --metrics-port {self.settings['metrics-port']}: "
                                     f"{exc.strerror or exc}") from None
        try:
            self._open_sockets(context)
        except BaseException:
            if self.metrics_server is not None:
                self.metrics_server.shutdown()
                self.metrics_server = None
            raise

    def _check_metrics_server(self):
        """A metrics server whose thread died is started again (counted, logged): a
        daemon must not run on with its monitoring blind."""
        if self.metrics_server is None or self.metrics_server.alive:
            return
        from .metrics import MetricsServer
        self.counts["metrics_restarts"] += 1
        self.log.error("the metrics server had stopped: starting it again")
        try:
            self.metrics_server = MetricsServer(self.registry, self.settings["metrics-host"],
                                                self.settings["metrics-port"])
        except OSError as exc:
            self.log.error(f"the metrics server cannot start again: {exc.strerror or exc}")

    def _bind_publisher(self, kind, endpoint, configure=None):
        """The publishing socket of ``kind`` (a CURVE server when keys are set), bound
        to ``endpoint`` with retries while a restarted daemon's old port is released."""
        sock = network_socket(self.context, kind, self.settings["linger-ms"])
        if configure is not None:
            configure(sock)
        if self.curve is not None:
            self.curve.apply(sock)
        bind_retrying(sock, endpoint)
        self.publisher = sock
        return sock

    def reload(self) -> None:
        """SIGHUP: the settings that reload, then the CURVE client keys.  A refused
        reload keeps everything that runs and is logged; a revoked key resets every
        session, since ZAP only runs at the handshake."""
        if self._reload_settings is None:
            return
        # systemd's reload protocol (Type=notify-reload, and what `systemctl reload` waits
        # for): RELOADING=1 with the monotonic time, then READY=1 once it is done.
        sd_notify(f"RELOADING=1\nMONOTONIC_USEC={time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000}")
        try:
            fresh = self._reload_settings()
            self._apply_reload(fresh)
            revoked = self.curve.reload() if self.curve is not None else False
        except (ValueError, SurfpatchError) as exc:
            self.log.error(f"reload refused, keeping the running settings: {exc}")
            self.counts["reloads_refused"] += 1
            sd_notify(f"STATUS=reload refused, running settings kept: {str(exc)[:200]}\nREADY=1")
            return
        restart = [s.name for s in self.settings_table if not s.reloadable and s.name != "config"
                   and fresh.get(s.name) != self.settings.get(s.name)]
        if restart:
            # Said, not silently ignored: these keep their running values until a restart.
            self.log.warning(f"reload: {', '.join(restart)} changed, and take effect only at a restart",
                             extra={"fields": {"need_restart": restart}})
        sd_notify("READY=1" + (f"\nSTATUS=reloaded; {', '.join(restart)} need a restart"[:250] if restart else ""))
        if revoked:
            endpoint = self.publisher.getsockopt(self.zmq.LAST_ENDPOINT).decode()
            self.poller.unregister(self.publisher)
            self.publisher.close(linger=0)
            self._rebind_publisher(endpoint)
            self.poller.register(self.publisher, self.zmq.POLLIN)
            self.counts["curve_sessions_reset"] += 1
            self.log.warning("a client key was revoked: every session was reset")

    def _rebind_publisher(self, endpoint):
        raise NotImplementedError

    def _watch_links(self, sock, endpoints):
        """Reconnect ``sock``'s links that libzmq drops for good (:mod:`.links`): each is
        counted and logged as the error ``link_dropped``."""
        from .links import LinkWatch

        def report(kind, endpoint):
            if kind == "dropped":
                self._count("error", "link_dropped", f"ZeroMQ dropped the link to {endpoint} (a protocol error: "
                            f"a message over --max-message-mb, or a bad greeting); connected again",
                            endpoint=endpoint)
            else:
                self.counts["links_closed_by_peer"] += 1
                self.log.info(f"the peer at {endpoint} closed the link; ZeroMQ reconnects")
        self.link_watches.append(LinkWatch(sock, endpoints, report))

    def _count(self, kind, reason, message=None, **fields):
        """Count an ``error`` or ``drop`` under its ``reason`` (the summary's counts and
        the metric in :attr:`reason_metrics`), and log ``message`` when given."""
        self.counts[f"{kind}:{reason}"] += 1
        self.reason_metrics[kind].labels(reason).inc()
        if message:
            self.log.warning(message, extra={"fields": {"reason": reason, **fields}})

    def _tally_subscriptions(self, ready_event):
        """Count the XPUB publisher's (un)subscription events; once ``wait-subscribers``
        are there, stop waiting and emit ``ready_event`` (the loop starts its work)."""
        while self.publisher.poll(0):
            event = self.publisher.recv()
            if event[:1] == b"\x01":
                self.subscribers += 1
            elif event[:1] == b"\x00":
                self.subscribers = max(0, self.subscribers - 1)
        self._stop_waiting(ready_event)

    def _stop_waiting(self, ready_event):
        if self._waiting and self.subscribers >= self.settings["wait-subscribers"]:
            self._waiting = False
            self.emit({"event": ready_event, "subscribers": self.subscribers})

    def _close(self):
        for watch in self.link_watches:
            watch.close()
        self._close_sockets()
        if self.publisher is not None:
            self.publisher.close()          # LINGER bounds this
        if self.curve is not None:
            self.curve.stop()
        if self.metrics_server is not None:
            self.metrics_server.shutdown()
        self.context.term()
