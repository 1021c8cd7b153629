"""The streaming encoder daemon: depth frames in, ASCII records out.

::

    scanner(s) --SUB/PULL--> [main loop] --task--> worker 1..N --PUSH--> [main loop] --XPUB--> receivers
                              validate,                encode            reorder,
                              count, dispatch                            publish in order

The main thread owns every external socket.  It validates each frame's header (no
array is built there), counts it, and hands it with the current codec config to a pool
of workers (:mod:`.pool`): threads of this process by default, each frame passed by
reference, or processes over loopback ZeroMQ PUSH/PULL (``--worker-kind processes``).  The loop, reload and shutdown are the
daemons' common skeleton (:mod:`.base`).  Results come back tagged with their dispatch
number and leave in dispatch order, hence in sequence order per sensor.

Every frame that enters is accounted for: it becomes a record, or is counted (and
logged) under an error reason (the wire's reasons, ``nan_flood`` for a frame with no
valid sample, ``encode_failed``, ``encode_timeout`` when no result came back within
``task-timeout-s``, e.g. from a worker that died: it is restarted), or, with SUB ingest while
``max-inflight`` frames are already in the workers, under the drop reason ``behind``
(and ``shutdown`` for frames still queued when the daemon stops).  With PULL ingest the loop
stops reading instead, and the scanner sees back-pressure.

With ``--delivery reliable`` the publish socket is a ROUTER and every record goes
through the spool first (:mod:`.spool`, committed once per loop turn) and then to each
receiver within its credit (:mod:`.delivery`); a full spool stops PULL ingest and
makes SUB ingest count ``spool_full`` drops.  With ``--curve-secret`` the publish
socket is a CURVE server (:mod:`.security`).

Its workers run :func:`.encoding.worker_loop`, which codes each frame with
:func:`.encoding.encode_frame`, the pure step (frame message in, record message out).
"""

import time
from collections.abc import Callable
from typing import Any

import msgpack

from surfpatch.codec import SurfpatchError, choose_codec, get_codec
from surfpatch.codec.params import CODEC_PARAMS

from . import config
from .base import Daemon
from .delivery import ReliableSender
from .encoding import worker_loop
from .lifecycle import TooManyParts, network_socket, recv_bounded
from .metrics import WIRE_REASONS, SensorLabels, SpoolCollector, new_registry, reason_counter
from .pool import PoolError, WorkerPool
from .security import CurveServer, check_keys, make_curve_client
from .spool import Spool, SpoolError
from .wire import CONTROL_FRAMES, MESSAGE_FRAMES, WireError, pack_parts, unpack

__all__ = ["Encoder", "codec_choice", "check_settings"]


def codec_choice(settings: config.Settings) -> "tuple[dict[str, Any], dict[str, int], str]":
    """``(codec config, stream settings, description)`` of resolved :class:`.config.Settings`:
    the config travels in every record header, the key interval stays here.  A codec
    setting the choice would ignore, from any layer, is refused (``encode``'s rule)."""
    names = list(CODEC_PARAMS)
    given = {n: settings[n] for n in names if n in settings.given}
    codec, stream, described = choose_codec(settings["profile"], given, {n: settings[n] for n in names},
                                            settings.spell)
    return codec.get_config(), stream, described


def check_settings(settings: config.Settings) -> str:
    """Refuse settings the encoder cannot start with (SurfpatchError, one line), else
    describe its codec: what ``--check-config`` and the start-up check before opening anything."""
    s = settings
    if not s["ingest"]:
        raise SurfpatchError("encoder: no --ingest endpoint")
    if not s["publish"]:
        raise SurfpatchError("encoder: no --publish endpoint")
    if bool(s["curve-secret"]) != bool(s["curve-clients"]):
        raise SurfpatchError("encoder: CURVE needs both --curve-secret and --curve-clients")
    if s["ingest-server-key"] and not s["curve-secret"]:
        raise SurfpatchError("encoder: --ingest-server-key needs --curve-secret (the encoder's own key)")
    if s["delivery"] == "reliable" and not s["spool"]:
        raise SurfpatchError("encoder: --delivery reliable needs --spool DIR")
    if s["delivery"] == "reliable" and not s["curve-secret"] and not s["allow-unauthenticated"]:
        raise SurfpatchError("encoder: --delivery reliable without CURVE lets any peer claim a receiver and "
                             "acknowledge its records: give --curve-secret and --curve-clients, or "
                             "--allow-unauthenticated on a trusted network")
    check_keys(s, "encoder", ("ingest-server-key",))
    try:
        config, stream, described = codec_choice(s)
        get_codec(config).stream_encoder(**stream)
    except ValueError as exc:
        raise SurfpatchError(f"encoder: codec settings: {exc}") from None
    return described


#: What the encoder counts a frame or message under, besides the wire's reasons.
ERROR_REASONS = (*WIRE_REASONS, "nan_flood", "encode_failed", "encode_timeout", "worker_died", "bad_kind", "bad_seq",
                 "link_dropped", "record_too_large", "bad_identity", "identity_in_use", "too_many_receivers",
                 "spool_failed")
DROP_REASONS = ("behind", "spool_full", "worker_unavailable", "shutdown", "spool_gap", "too_large", "spool_failed")


class _Metrics:
    """Prometheus metrics in a registry of this daemon's own (:mod:`.metrics`)."""

    def __init__(self, codec_id):
        from prometheus_client import Counter, Gauge, Histogram
        self.registry = r = new_registry("encoder", codec_id)
        self.sensor = SensorLabels()
        self.frames_in = Counter("surfpatch_encoder_frames_received", "frames received", registry=r)
        self.bytes_in = Counter("surfpatch_encoder_received_bytes", "bytes of frames received", registry=r)
        self.records_out = Counter("surfpatch_encoder_records_published", "records published, by sensor", ["sensor"],
                                   registry=r)
        self.bytes_out = Counter("surfpatch_encoder_published_bytes", "bytes of records published", registry=r)
        self.errors = reason_counter("surfpatch_encoder_errors", "frames rejected, by reason", ERROR_REASONS, r)
        self.drops = reason_counter("surfpatch_encoder_drops", "frames dropped, by reason", DROP_REASONS, r)
        self.gaps = Counter("surfpatch_encoder_sequence_gaps", "frames missing in a sensor's sequence", registry=r)
        self.ratio = Gauge("surfpatch_encoder_compression_ratio", "raw frame bytes / record bytes, last record",
                           registry=r)
        self.inflight = Gauge("surfpatch_encoder_inflight", "frames in the workers", registry=r)
        self.latency = Histogram("surfpatch_encoder_encode_seconds", "encode time per frame in a worker",
                                 buckets=(0.002, 0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0,
                                          2.0), registry=r)
        self.record_size = Histogram("surfpatch_encoder_record_size_bytes", "record payload bytes",
                                     buckets=tuple(2 ** k for k in range(10, 25)), registry=r)


class Encoder(Daemon):
    """The encoder daemon.  ``settings`` is a resolved dict (:mod:`.config`)."""

    name = "encoder"
    settings_table = config.ENCODER_SETTINGS

    def __init__(self, settings: config.Settings, reload_settings: "Callable[[], config.Settings] | None" = None,
                 emit: "Callable[[Any], object]" = print) -> None:
        super().__init__(settings, reload_settings, emit)
        self._set_codec(*codec_choice(settings)[:2])
        self.metrics = _Metrics(self.config["id"])
        self.registry = self.metrics.registry
        self.reason_metrics = {"error": self.metrics.errors, "drop": self.metrics.drops}
        self.spool: "Spool | None" = None
        self.sender: "ReliableSender | None" = None
        self.pool: "WorkerPool | None" = None
        self.ingest: "list[Any]" = []                # the ingest sockets
        self._ingest_registered = False
        self._last_trim = 0.0

    def _set_codec(self, config, stream):
        self.config, self.stream = config, stream
        self._task_settings = {"codec": config, "stream": stream}
        # A stateful stream keeps each sensor on one worker (its reference is there).
        self._pinned = get_codec(config).stream_encoder(**stream).stateful

    # ------------------------------------------------------------------ set-up
    def _open_sockets(self, context):
        import zmq
        s = self.settings
        check_settings(s)
        if s["curve-secret"]:
            self.curve = CurveServer(context, s["curve-secret"], s["curve-clients"])   # before any bind
        if s["delivery"] == "reliable":
            try:
                self.spool = Spool.open(s["spool"], s["spool-max-mb"] * 2 ** 20, s["spool-max-age-s"])
            except SpoolError as exc:
                raise SurfpatchError(f"encoder: {exc}") from None
            for problem in self.spool.problems:
                self.log.error(problem)
            self.sender = ReliableSender(None, self.spool, self._count,
                                         names=self.curve.name_of if self.curve is not None else None,
                                         declared=s["receivers"], ttl_s=s["receiver-ttl-s"],
                                         max_unacked=s["max-unacked"], max_record_bytes=s["max-record-mb"] << 20,
                                         log=self.log.info)
            if self.curve is None:
                self.log.warning("reliable delivery without CURVE (--allow-unauthenticated): any peer that reaches "
                                 "--publish can claim a receiver's name")
            self.registry.register(SpoolCollector(self.spool, self.sender))
            self.poll_ms = 20                    # the spool's group commit is once a turn
        self._rebind_publisher(s["publish"])
        if self.curve is not None:
            endpoint = self.publisher.getsockopt(zmq.LAST_ENDPOINT).decode()
            self.curve.self_test(endpoint, zmq.DEALER if self.sender is not None else zmq.SUB)
        for endpoint in s["ingest"]:
            sock = network_socket(context, zmq.SUB if s["ingest-mode"] == "sub" else zmq.PULL)
            if s["ingest-server-key"]:
                make_curve_client(sock, s["curve-secret"], s["ingest-server-key"])
            # Bounded memory: at most `queue` messages of at most max-message-mb each.
            sock.setsockopt(zmq.MAXMSGSIZE, s["max-message-mb"] * 2 ** 20)
            sock.setsockopt(zmq.RCVHWM, s["queue"])
            if s["ingest-mode"] == "sub":
                sock.setsockopt(zmq.SUBSCRIBE, b"")    # every topic: bad topics are counted, not ignored
            sock.connect(endpoint)
            self._watch_links(sock, [endpoint])
            self.ingest.append(sock)
        # READY only when every worker has imported the codec and said hello.
        try:
            self.pool = WorkerPool(context, s["workers"], worker_loop, s["worker-kind"], s["start-timeout-s"])
        except PoolError as exc:
            raise SurfpatchError(f"encoder: {exc}") from None

    def _rebind_publisher(self, endpoint):
        """The publishing socket: XPUB live, ROUTER reliable (credit bounds what is in
        flight)."""
        zmq = self.zmq
        if self.sender is not None:
            def configure(sock):
                # Receivers are named in their hellos, not by routing ids: a connection
                # claiming another's routing id is never handed it.
                sock.setsockopt(zmq.ROUTER_HANDOVER, 0)
                # A send to a connection that has closed fails (EHOSTUNREACH) instead of
                # vanishing: the sender learns that a receiver's old connection is gone.
                sock.setsockopt(zmq.ROUTER_MANDATORY, 1)
                sock.setsockopt(zmq.SNDHWM, 100000)
                sock.setsockopt(zmq.MAXMSGSIZE, 4096)         # hellos and acks are a few dozen bytes
            self.sender.socket = self._bind_publisher(zmq.ROUTER, endpoint, configure)
        else:
            self._bind_publisher(zmq.XPUB, endpoint, lambda sock: sock.setsockopt(zmq.SNDHWM, 1000))
        self.subscribers = 0

    def _polled_sockets(self):
        return [self.pool.results]

    def _ready_event(self):
        endpoint = self.publisher.getsockopt(self.zmq.LAST_ENDPOINT).decode()
        return {"event": "ready", "publish": endpoint, "workers": len(self.pool.workers), "worker_kind": self.pool.kind,
                "codec": self.config}

    # --------------------------------------------------------------- the loop
    def _pull_blocked(self):
        """PULL ingest waits (the scanner is pushed back) while the workers are full or
        the spool is."""
        return (self.pool.inflight >= self.settings["max-inflight"]
                or (self.spool is not None and self.spool.full()))

    def _poll(self, stopping):
        # Ingest only when running, subscribed to, and (PULL) not over the in-flight bound.
        pull = self.settings["ingest-mode"] == "pull"
        want = not stopping and not self._waiting and not (pull and self._pull_blocked())
        if want != self._ingest_registered:
            for sock in self.ingest:
                self.poller.register(sock, self.zmq.POLLIN) if want else self.poller.unregister(sock)
            self._ingest_registered = want
        return super()._poll(stopping)

    def _turn(self, events, stopping):
        if self.publisher in events:
            self._drain_subscriptions()
        self.pool.collect()
        self._release_ready()
        if self.spool is not None:
            try:
                self.spool.commit()              # group commit: this turn's records are now stored
            except SpoolError as exc:
                self._count("error", "spool_failed", str(exc))
            self.sender.pump()
            if time.monotonic() - self._last_trim > 1.0:
                for name in self.sender.expire():
                    self.counts["receivers_expired"] += 1
                    self.log.warning(f"receiver {name!r} silent for --receiver-ttl-s: the spool no longer keeps "
                                     f"records for it", extra={"fields": {"receiver": name}})
                try:
                    self.spool.trim()
                except SpoolError as exc:
                    self._count("error", "spool_failed", str(exc))
                self._last_trim = time.monotonic()
        if not stopping:
            for description in self.pool.restart_dead():
                self._count("error", "worker_died", f"{description}; restarting")
        for sock in self.ingest:
            if sock in events:
                self._ingest_from(sock)

    def _ingest_from(self, sock):
        """Take what is queued on one ingest socket (at most 50, to let results in)."""
        zmq = self.zmq
        pull = self.settings["ingest-mode"] == "pull"
        for _ in range(50):
            if pull and self._pull_blocked():
                break                            # PULL: leave the rest queued (back-pressure)
            try:
                parts = recv_bounded(sock, MESSAGE_FRAMES, zmq.NOBLOCK)
            except zmq.Again:
                break
            except TooManyParts as exc:
                self.counts["frames_in"] += 1
                self.metrics.frames_in.inc()          # a message refused for its parts still came in
                self._count("error", exc.reason, f"rejected frame: {exc}")
                continue
            self._accept(parts)

    def _accept(self, parts):
        """Validate one ingested message; dispatch it or count why not."""
        received_ns = time.time_ns()                 # the frame enters the pipeline: latency counts from here
        self.counts["frames_in"] += 1
        self.metrics.frames_in.inc()
        self.metrics.bytes_in.inc(sum(len(p) for p in parts))
        try:
            message = unpack(parts)
            if message.kind != "frame":
                raise WireError("bad_topic", f"not a frame: {message.kind}.{message.sensor}")
            rows, cols = message.header["shape"]
            if rows * cols > self.settings["max-samples"]:
                raise WireError("oversize", f"frame of {rows} x {cols} is over --max-samples "
                                            f"({self.settings['max-samples']})")
        except WireError as exc:
            self._count("error", exc.reason, f"rejected frame: {exc}")
            return
        missing = self.sequences.missing_before(message.sensor, message.seq)
        if missing:
            self.counts["sequence_gaps"] += missing
            self.metrics.gaps.inc(missing)
        where = {"sensor": message.sensor, "seq": message.seq}
        if self.pool.inflight >= self.settings["max-inflight"]:
            self._count("drop", "behind", "encoder behind: frame dropped", **where)
        elif self.spool is not None and self.spool.full():
            self._count("drop", "spool_full", "spool full (receivers behind): frame dropped", **where)
        elif not self.pool.submit(msgpack.packb({**self._task_settings, "received_ns": received_ns}), parts,
                                  pin=message.sensor if self._pinned else None):
            # A stateful stream: the sensor's own worker is restarting.
            self._count("drop", "worker_unavailable", "sensor's worker restarting: frame dropped", **where)

    def _release_ready(self):
        """Publish, in dispatch order, every result at the head of the queue."""
        for reply in self.pool.released(self.settings["task-timeout-s"]):
            self._release(reply)
        self.metrics.inflight.set(self.pool.inflight)

    def _release(self, reply):
        if reply[1] != b"ok":
            self._count("error", reply[2].decode(), f"frame not encoded: {reply[3].decode(errors='replace')}")
            return
        figures = msgpack.unpackb(reply[2])
        record = reply[3:]
        limit = self.settings["max-record-mb"] << 20
        if len(record[3]) > limit:
            self._count("error", "record_too_large", f"record of {len(record[3])} bytes is over --max-record-mb "
                        f"({limit} bytes): not published")
            return
        if self.spool is not None:
            try:
                self.spool.append(pack_parts(record))    # sent once committed (a turn: every turn)
            except SpoolError as exc:
                self._count("drop", "spool_failed", str(exc))
                return
        else:
            self.publisher.send_multipart(record, copy=False)
        self.counts["records_out"] += 1
        self.metrics.records_out.labels(self.metrics.sensor(bytes(record[0])[7:].decode("ascii", "replace"))).inc()
        self.metrics.bytes_out.inc(len(record[3]))
        self.metrics.record_size.observe(figures["record_bytes"])
        self.metrics.latency.observe(figures["encode_ms"] / 1e3)
        self.metrics.ratio.set(figures["frame_bytes"] / max(1, figures["record_bytes"]))
        self.counts["record_bytes"] += figures["record_bytes"]
        self.counts["encode_ms"] += figures["encode_ms"]

    def _drain_subscriptions(self):
        """Subscription events (live) or receivers' hello/ack messages (reliable)."""
        if self.sender is not None:
            for _ in range(1000):
                connection = {}
                try:
                    # The ROUTER adds the routing id; a hello may add a name.
                    frames = recv_bounded(self.publisher, 2 + CONTROL_FRAMES, self.zmq.NOBLOCK, connection)
                    self.sender.handle(frames, connection.get("user_id"))
                except self.zmq.Again:
                    break
                except TooManyParts as exc:
                    self._count("error", exc.reason, f"rejected delivery message: {exc}")
            self.subscribers = len(self.sender.peers)
            self._stop_waiting("ingesting")
        else:
            self._tally_subscriptions("ingesting")

    def _apply_reload(self, fresh):
        config, stream, _ = codec_choice(fresh)
        get_codec(config).stream_encoder(**stream)       # refused here, not in the workers
        self._set_codec(config, stream)
        self.log.info("reloaded codec settings", extra={"fields": {**config, **stream}})

    def _drained(self, stopping_for_s):
        return not self.pool.inflight or stopping_for_s > self.settings["drain-s"]

    def _status(self):
        c = self.counts
        errors = sum(v for k, v in c.items() if k.startswith("error:"))
        drops = sum(v for k, v in c.items() if k.startswith("drop:"))
        return (f"frames in {c['frames_in']}, records out {c['records_out']}, errors {errors}, "
                f"dropped {drops}, in flight {self.pool.inflight}")

    def summary(self) -> "dict[str, Any]":
        c = self.counts
        return {"event": "summary", "frames_in": c["frames_in"], "records_out": c["records_out"],
                "errors": {k[6:]: v for k, v in c.items() if k.startswith("error:")},
                "drops": {k[5:]: v for k, v in c.items() if k.startswith("drop:")},
                "sequence_gaps": c["sequence_gaps"],
                "record_bytes_mean": c["record_bytes"] / c["records_out"] if c["records_out"] else None,
                "encode_ms_mean": c["encode_ms"] / c["records_out"] if c["records_out"] else None,
                **({"spool": {**self.spool.counts, "next_seq": self.spool.next_seq, "bytes": self.spool.stored_bytes,
                              "acks": dict(self.spool.acks)}} if self.spool is not None else {})}

    def _finish(self):
        """Frames still in the workers, and queued but never read, are counted."""
        lost = self.pool.inflight if self.pool is not None else 0
        for sock in self.ingest:
            while sock.poll(0):
                sock.recv_multipart()
                self.counts["frames_in"] += 1
                lost += 1
        if lost:
            self.counts["drop:shutdown"] += lost
            self.metrics.drops.labels("shutdown").inc(lost)
            self.log.warning(f"{lost} frames not encoded at shutdown", extra={"fields": {"reason": "shutdown"}})

    def _close_sockets(self):
        if self.pool is not None:
            self.pool.close()
        for sock in self.ingest:
            sock.close(linger=0)
        if self.spool is not None:
            self.spool.close()                  # commits, and keeps the receivers' acks
