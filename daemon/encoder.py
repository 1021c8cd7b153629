"""The streaming encoder daemon: depth frames in, ASCII records out.

::

    scanner(s) --SUB/PULL--> [main loop] --PUSH--> worker 1..N --PUSH--> [main loop] --XPUB--> receivers
                              validate,                encode            reorder,
                              count, dispatch                            publish in order

The main process owns every external socket.  It validates each frame's header (no
array is built there), counts it, and hands it with the current codec config to a pool
of worker processes over ZeroMQ PUSH/PULL (so the same design spreads over machines by
pointing workers at another host).  Results come back tagged with their dispatch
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

:func:`encode_frame` is the pure step (frame message in, record message out); the
workers and the tests call it directly.
"""

import multiprocessing
import os
import struct
import time
import zlib
from collections import Counter

import msgpack

from surfpatch.codec import SurfpatchError, get_codec, profile_codec, warm_up

from .delivery import ReliableSender
from .lifecycle import (SequenceGaps, Signals, TooManyParts, Watchdog, bind_retrying, network_socket, open_context,
                        recv_bounded, sd_notify, setup_logging)
from .security import CurveServer, make_curve_client
from .spool import Spool, SpoolError
from .frames import frame_grid
from .wire import CONTROL_FRAMES, MESSAGE_FRAMES, WireError, pack_parts, pack_record, unpack

__all__ = ["encode_frame", "Encoder", "codec_config", "stream_settings", "check_settings", "StreamTable",
           "worker_main"]

_ID = struct.Struct("<Q")


def codec_config(settings):
    """The codec config the settings describe (what travels in every record header)."""
    return profile_codec(settings["profile"], transform=settings["transform"], q=settings["q"],
                         precision=settings["precision"], max_error_mm=settings["max-error"],
                         relative_error=settings["relative-error"]).get_config()


def stream_settings(settings):
    """The stream settings (how a sensor's frames are coded in order), apart from the
    codec config: a decoder needs none of them."""
    return {"key_interval": settings["key-interval"]}


def check_settings(settings):
    """Refuse settings the encoder cannot start with (SurfpatchError, one line):
    what ``--check-config`` and the start-up both check before opening anything."""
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
    try:
        get_codec(codec_config(s)).stream_encoder(**stream_settings(s))
    except ValueError as exc:
        raise SurfpatchError(f"encoder: codec settings: {exc}") from None


class StreamTable:
    """A worker's stream encoders, one per sensor and settings: all of a sensor's
    frames go to the same worker when its stream is stateful, so the reference is
    always the frame this worker coded last.  At most ``limit`` streams are kept (the
    least recently used goes), so a flood of sensor names cannot grow it."""

    def __init__(self, limit=256):
        self.limit = limit
        self._streams = {}

    def get(self, sensor, config, stream):
        key = (sensor, repr(sorted(config.items())), repr(sorted(stream.items())))
        coder = self._streams.pop(key, None)
        if coder is None:
            coder = get_codec(config).stream_encoder(**stream)
            if len(self._streams) >= self.limit:
                del self._streams[next(iter(self._streams))]
        self._streams[key] = coder                    # most recently used last
        return coder


def encode_frame(parts, config, streams=None, stream=None):
    """Encode one frame message; return (record parts, figures).  Raises WireError
    (reason = the failed check) or SurfpatchError.  ``streams`` (a worker's
    :class:`StreamTable`) and ``stream`` (its settings) code the frame in its
    sensor's stream; without them it is coded alone."""
    message = unpack(parts)
    if message.kind != "frame":
        raise WireError("bad_topic", "the encoder takes frame messages")
    grid = frame_grid(message)
    if not grid.valid.any():
        raise WireError("nan_flood", "frame has no valid sample")
    started = time.perf_counter()
    if streams is not None:
        record = streams.get(message.sensor, config, stream or {}).encode(grid, message.seq)
    else:
        record = get_codec(config).encode(grid)
    encode_ms = 1e3 * (time.perf_counter() - started)
    header = message.header
    extra = {k: header[k] for k in ("intrinsics", "pose") if k in header}
    out = pack_record(record, sensor=message.sensor, seq=message.seq, capture_ns=message.capture_ns,
                      shape=header["shape"], codec=config, encode_ms=round(encode_ms, 3),
                      frame_bytes=len(message.payload), **extra)
    return out, {"encode_ms": encode_ms, "record_bytes": len(record), "frame_bytes": len(message.payload)}


def worker_main(task_endpoints, result_endpoint):
    """A worker process: PULL tasks, encode, PUSH results, until told to stop."""
    import signal

    import zmq
    signal.signal(signal.SIGINT, signal.SIG_IGN)     # the main process decides when we stop
    context = zmq.Context()
    tasks = context.socket(zmq.PULL)
    for endpoint in task_endpoints:                  # the shared queue and this worker's own
        tasks.connect(endpoint)
    results = context.socket(zmq.PUSH)
    results.setsockopt(zmq.LINGER, 2000)
    results.connect(result_endpoint)
    parent = os.getppid()
    warm_up()                                        # the compact kernels, loaded or compiled
    results.send_multipart([b"hello"])               # imports done: ready for work
    streams = StreamTable()
    while True:
        # An encoder killed outright (SIGKILL) cannot tell its workers to stop; a worker
        # left behind would reconnect to the dead encoder's ports for ever and take
        # frames from whatever binds them next.  So it checks that its parent lives.
        if not tasks.poll(1000):
            if os.getppid() != parent:
                break
            continue
        task = tasks.recv_multipart()
        if task[0] == b"stop":
            break
        task_id, spec = task[0], msgpack.unpackb(task[1])
        try:
            record_parts, figures = encode_frame(task[2:], spec["codec"], streams, spec["stream"])
            results.send_multipart([task_id, b"ok", msgpack.packb(figures)] + record_parts)
        except WireError as exc:
            results.send_multipart([task_id, b"error", exc.reason.encode(), str(exc).encode()[:500]])
        except (SurfpatchError, ValueError, MemoryError) as exc:
            results.send_multipart([task_id, b"error", b"encode_failed", str(exc).encode()[:500]])
    tasks.close(linger=0)
    results.close()
    context.term()


class _Metrics:
    """Prometheus metrics in a registry of this daemon's own."""

    def __init__(self):
        from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
        self.registry = CollectorRegistry()
        r = self.registry
        self.frames_in = Counter("surfpatch_encoder_frames_in", "frames received", registry=r)
        self.bytes_in = Counter("surfpatch_encoder_bytes_in", "bytes of frames received", registry=r)
        self.records_out = Counter("surfpatch_encoder_records_out", "records published", registry=r)
        self.bytes_out = Counter("surfpatch_encoder_bytes_out", "bytes of records published", registry=r)
        self.errors = Counter("surfpatch_encoder_errors", "frames rejected, by reason", ["reason"], registry=r)
        self.drops = Counter("surfpatch_encoder_drops", "frames dropped, by reason", ["reason"], registry=r)
        self.gaps = Counter("surfpatch_encoder_sequence_gaps", "frames missing in a sensor's sequence", registry=r)
        self.ratio = Gauge("surfpatch_encoder_compression_ratio", "raw frame bytes / record bytes, last record",
                           registry=r)
        self.inflight = Gauge("surfpatch_encoder_inflight", "frames in the workers", registry=r)
        self.latency = Histogram("surfpatch_encoder_encode_seconds", "encode time per frame in a worker",
                                 buckets=(0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0, 2.0),
                                 registry=r)


class Encoder:
    """The encoder daemon.  ``settings`` is a resolved dict (:mod:`.config`)."""

    def __init__(self, settings, reload_settings=None, emit=print):
        self.settings = settings
        self._reload_settings = reload_settings
        self.emit = emit                         # machine-readable events (JSON lines on stdout)
        self.log = setup_logging("surfpatch.encoder", settings["log-format"], settings["log-level"])
        self._set_codec(codec_config(settings), stream_settings(settings))
        self.metrics = _Metrics()
        self.counts = Counter()                  # plain mirror of the metrics, for the summary
        self.sequences = SequenceGaps()

    def _set_codec(self, config, stream):
        self.config, self.stream = config, stream
        self._task_spec = msgpack.packb({"codec": config, "stream": stream})
        # A stateful stream keeps each sensor on one worker (its reference is there).
        self._pinned = get_codec(config).stream_encoder(**stream).stateful

    # ------------------------------------------------------------------ set-up
    def _open(self):
        import zmq
        self.zmq = zmq
        self.context = open_context(self._open_sockets, "encoder")

    def _open_sockets(self, context):
        import zmq
        self.context = context
        s = self.settings
        check_settings(s)
        self.curve = None
        if s["curve-secret"]:
            self.curve = CurveServer(self.context, s["curve-secret"], s["curve-clients"])   # before any bind
        self.spool = self.sender = None
        if s["delivery"] == "reliable":
            try:
                self.spool = Spool.open(s["spool"], s["spool-max-mb"] * 2 ** 20, s["spool-max-age-s"])
            except SpoolError as exc:
                raise SurfpatchError(f"encoder: {exc}") from None
            self.sender = ReliableSender(None, self.spool, self._count)
        self._bind_publisher(s["publish"])
        if self.curve is not None:
            endpoint = self.publisher.getsockopt(zmq.LAST_ENDPOINT).decode()
            self.curve.self_test(endpoint, zmq.DEALER if self.sender is not None else zmq.SUB)
        self.ingest = []
        for endpoint in s["ingest"]:
            sock = network_socket(self.context, zmq.SUB if s["ingest-mode"] == "sub" else zmq.PULL)
            if s["ingest-server-key"]:
                make_curve_client(sock, s["curve-secret"], s["ingest-server-key"])
            # Bounded memory: at most `queue` messages of at most max-message-mb each.
            sock.setsockopt(zmq.MAXMSGSIZE, s["max-message-mb"] * 2 ** 20)
            sock.setsockopt(zmq.RCVHWM, s["queue"])
            if s["ingest-mode"] == "sub":
                sock.setsockopt(zmq.SUBSCRIBE, b"")    # every topic: bad topics are counted, not ignored
            sock.connect(endpoint)
            self.ingest.append(sock)
        # Workers PULL from a shared PUSH socket (frames go to whichever worker is free,
        # and a dead worker is skipped) and from one PUSH socket of their own (with
        # temporal coding a sensor's frames always go to the same worker, which keeps
        # the reference); results come back on one PULL.  All over loopback TCP.
        self.results = self.context.socket(zmq.PULL)
        self.results.setsockopt(zmq.LINGER, 0)
        result_port = self.results.bind_to_random_port("tcp://127.0.0.1")
        self.tasks = self.context.socket(zmq.PUSH)
        self.tasks.setsockopt(zmq.LINGER, 0)
        shared = f"tcp://127.0.0.1:{self.tasks.bind_to_random_port('tcp://127.0.0.1')}"
        self.task_sockets, self._worker_args = [], []
        for _ in range(s["workers"]):
            sock = self.context.socket(zmq.PUSH)
            sock.setsockopt(zmq.LINGER, 0)
            port = sock.bind_to_random_port("tcp://127.0.0.1")
            self.task_sockets.append(sock)
            self._worker_args.append(([shared, f"tcp://127.0.0.1:{port}"], f"tcp://127.0.0.1:{result_port}"))
        self.workers = [self._spawn_worker(index) for index in range(s["workers"])]
        # READY only when every worker has imported the codec and said hello: frames that
        # arrive earlier would wait in the pool's queue and be counted as "behind".
        waiting_for = len(self.workers)
        deadline = time.monotonic() + 60
        while waiting_for and time.monotonic() < deadline:
            if self.results.poll(200) and self.results.recv_multipart() == [b"hello"]:
                waiting_for -= 1
            if any(w.exitcode is not None for w in self.workers):
                raise SurfpatchError("encoder: a worker process died while starting")
        if waiting_for:
            raise SurfpatchError("encoder: workers did not start within 60 s")
        if s["metrics-port"]:
            from prometheus_client import start_http_server
            self.metrics_server, _ = start_http_server(s["metrics-port"], s["metrics-host"],
                                                       registry=self.metrics.registry)

    def _bind_publisher(self, endpoint):
        """The publishing socket (XPUB live, ROUTER reliable), a CURVE server when keys
        are set, bound to ``endpoint``."""
        zmq = self.zmq
        if self.sender is not None:
            sock = network_socket(self.context, zmq.ROUTER, self.settings["linger-ms"])
            sock.setsockopt(zmq.ROUTER_HANDOVER, 1)      # a restarted receiver takes its id back
            sock.setsockopt(zmq.SNDHWM, 100000)         # credit bounds what is in flight
            self.sender.socket = sock
        else:
            sock = network_socket(self.context, zmq.XPUB, self.settings["linger-ms"])
            sock.setsockopt(zmq.SNDHWM, 1000)
        if self.curve is not None:
            self.curve.apply(sock)
        bind_retrying(sock, endpoint)
        self.publisher = sock

    def _spawn_worker(self, index):
        worker = multiprocessing.get_context("spawn").Process(target=worker_main, args=self._worker_args[index],
                                                               daemon=True)
        worker.start()
        return worker

    def _check_workers(self):
        """Restart a worker that died; its frame in flight will time out and be counted."""
        for index, worker in enumerate(self.workers):
            if worker.exitcode is not None:
                self._count("error", "worker_died", f"worker {worker.pid} exited with {worker.exitcode}; restarting")
                self.workers[index] = self._spawn_worker(index)

    # --------------------------------------------------------------- the loop
    def _count(self, kind, reason, message=None, **fields):
        self.counts[f"{kind}:{reason}"] += 1
        (self.metrics.errors if kind == "error" else self.metrics.drops).labels(reason).inc()
        if message:
            self.log.warning(message, extra={"fields": {"reason": reason, **fields}})

    def _accept(self, parts):
        """Validate one ingested message; dispatch it or count why not."""
        self.counts["frames_in"] += 1
        self.metrics.frames_in.inc()
        self.metrics.bytes_in.inc(sum(len(p) for p in parts))
        try:
            message = unpack(parts)
            if message.kind != "frame":
                raise WireError("bad_topic", f"not a frame: {message.kind}.{message.sensor}")
        except WireError as exc:
            self._count("error", exc.reason, f"rejected frame: {exc}")
            return
        missing = self.sequences.missing_before(message.sensor, message.seq)
        if missing:
            self.counts["sequence_gaps"] += missing
            self.metrics.gaps.inc(missing)
        if len(self.pending) >= self.settings["max-inflight"]:
            self._count("drop", "behind", "encoder behind: frame dropped", sensor=message.sensor, seq=message.seq)
            return
        if self.spool is not None and self.spool.full():
            self._count("drop", "spool_full", "spool full (receivers behind): frame dropped", sensor=message.sensor,
                        seq=message.seq)
            return
        task_id = self.next_task
        self.next_task += 1
        self.pending[task_id] = None
        self.dispatched_at[task_id] = time.monotonic()
        task = [_ID.pack(task_id), self._task_spec] + list(parts)
        if not self._pinned:
            self.tasks.send_multipart(task, copy=False)
            return
        # Temporal: the sensor's own worker, or a counted drop while it restarts.
        worker = zlib.crc32(message.sensor.encode()) % len(self.task_sockets)
        try:
            self.task_sockets[worker].send_multipart(task, self.zmq.NOBLOCK, copy=False)
        except self.zmq.Again:
            del self.pending[task_id], self.dispatched_at[task_id]
            self.next_task -= 1
            self._count("drop", "worker_unavailable", "sensor's worker restarting: frame dropped",
                        sensor=message.sensor, seq=message.seq)

    def _pull_blocked(self):
        """PULL ingest waits (the scanner is pushed back) while the workers are full or
        the spool is."""
        return len(self.pending) >= self.settings["max-inflight"] or (self.spool is not None and self.spool.full())

    def _collect(self, reply):
        if reply == [b"hello"]:                  # a restarted worker is up
            return
        task_id = _ID.unpack(reply[0])[0]
        if task_id in self.pending:
            self.pending[task_id] = reply
        self._release_ready()

    def _release_ready(self):
        """Publish, in dispatch order, every result at the head of the queue; a head that
        has waited longer than ``task-timeout-s`` is given up as ``encode_timeout``."""
        now = time.monotonic()
        timeout_s = self.settings["task-timeout-s"]
        while self.next_release in self.pending:
            if self.pending[self.next_release] is None:
                if now - self.dispatched_at[self.next_release] <= timeout_s:
                    break
                self.pending[self.next_release] = [b"", b"error", b"encode_timeout",
                                                   f"no result within {timeout_s:g} s".encode()]
            self._release(self.pending.pop(self.next_release))
            del self.dispatched_at[self.next_release]
            self.next_release += 1
        self.metrics.inflight.set(len(self.pending))

    def _release(self, reply):
        if reply[1] == b"ok":
            figures = msgpack.unpackb(reply[2])
            record = reply[3:]
            if self.spool is not None:
                self.spool.append(pack_parts(record))    # sent once committed (run: every turn)
            else:
                self.publisher.send_multipart(record, copy=False)
            self.counts["records_out"] += 1
            self.metrics.records_out.inc()
            self.metrics.bytes_out.inc(len(record[3]))
            self.metrics.latency.observe(figures["encode_ms"] / 1e3)
            self.metrics.ratio.set(figures["frame_bytes"] / max(1, figures["record_bytes"]))
            self.counts["record_bytes"] += figures["record_bytes"]
            self.counts["encode_ms"] += figures["encode_ms"]
        else:
            self._count("error", reply[2].decode(), f"frame not encoded: {reply[3].decode(errors='replace')}")

    def _drain_subscriptions(self):
        """Subscription events (live) or receivers' hello/ack messages (reliable)."""
        if self.sender is not None:
            for _ in range(1000):
                try:
                    # The ROUTER adds the routing id to a hello or ack.
                    self.sender.handle(recv_bounded(self.publisher, 1 + CONTROL_FRAMES, self.zmq.NOBLOCK))
                except self.zmq.Again:
                    break
                except TooManyParts as exc:
                    self._count("error", exc.reason, f"rejected delivery message: {exc}")
            self.subscribers = len(self.sender.peers)
            return
        while self.publisher.poll(0):
            event = self.publisher.recv()
            if event[:1] == b"\x01":
                self.subscribers += 1
            elif event[:1] == b"\x00":
                self.subscribers = max(0, self.subscribers - 1)

    def _reload(self):
        if self._reload_settings is None:
            return
        try:
            fresh = self._reload_settings()
            config, stream = codec_config(fresh), stream_settings(fresh)
            get_codec(config).stream_encoder(**stream)       # refused here, not in the workers
            revoked = self.curve.reload() if self.curve is not None else False
        except (ValueError, SurfpatchError) as exc:
            self.log.error(f"reload refused, keeping the running settings: {exc}")
            return
        self._set_codec(config, stream)
        self.log.info("reloaded codec settings", extra={"fields": {**config, **stream}})
        if revoked:
            # ZAP only runs at the handshake: drop every session so the revoked key
            # has to handshake again, and fails.  Reliable receivers say hello again
            # and are resent what they had not acknowledged.
            endpoint = self.publisher.getsockopt(self.zmq.LAST_ENDPOINT).decode()
            self.poller.unregister(self.publisher)
            self.publisher.close(linger=0)
            self._bind_publisher(endpoint)
            self.poller.register(self.publisher, self.zmq.POLLIN)
            self.subscribers = 0
            self.counts["curve_sessions_reset"] += 1
            self.log.warning("a client key was revoked: every session was reset")

    def _status(self):
        c = self.counts
        errors = sum(v for k, v in c.items() if k.startswith("error:"))
        drops = sum(v for k, v in c.items() if k.startswith("drop:"))
        sd_notify(f"STATUS=frames in {c['frames_in']}, records out {c['records_out']}, errors {errors}, "
                  f"dropped {drops}, in flight {len(self.pending)}")

    def summary(self):
        c = self.counts
        return {"event": "summary", "frames_in": c["frames_in"], "records_out": c["records_out"],
                "errors": {k[6:]: v for k, v in c.items() if k.startswith("error:")},
                "drops": {k[5:]: v for k, v in c.items() if k.startswith("drop:")},
                "sequence_gaps": c["sequence_gaps"],
                "record_bytes_mean": c["record_bytes"] / c["records_out"] if c["records_out"] else None,
                "encode_ms_mean": c["encode_ms"] / c["records_out"] if c["records_out"] else None,
                **({"spool": {**self.spool.counts, "next_seq": self.spool.next_seq, "bytes": self.spool.stored_bytes,
                              "acks": dict(self.spool.acks)}} if self.spool is not None else {})}

    def run(self, signals=None):
        """Serve until SIGTERM/SIGINT; return the exit status."""
        signals = signals or Signals().install()
        self._open()
        zmq = self.zmq
        self.pending, self.dispatched_at = {}, {}
        self.next_task, self.next_release, self.subscribers = 0, 0, 0
        watchdog = Watchdog()
        endpoint = self.publisher.getsockopt(zmq.LAST_ENDPOINT).decode()
        sd_notify("READY=1")
        self.emit({"event": "ready", "publish": endpoint, "workers": len(self.workers), "codec": self.config})
        self.log.info("ready", extra={"fields": {"publish": endpoint, "workers": len(self.workers)}})
        waiting = self.settings["wait-subscribers"] > 0
        stopping_at = None
        last_status = last_trim = 0.0
        poller = self.poller = zmq.Poller()
        poller.register(self.results, zmq.POLLIN)
        poller.register(self.publisher, zmq.POLLIN)
        ingest_registered = False
        started = time.monotonic()
        try:
            while True:
                watchdog.tick()
                if signals.reload:
                    signals.reload = False
                    self._reload()
                if signals.stop and stopping_at is None:
                    sd_notify("STOPPING=1")
                    self.log.info("stopping: draining frames in flight", extra={"fields": {"inflight": len(self.pending)}})
                    stopping_at = time.monotonic()
                if stopping_at is not None and (not self.pending
                                                or time.monotonic() - stopping_at > self.settings["drain-s"]):
                    break
                # Ingest only when running, subscribed to, and (PULL) not over the in-flight bound.
                pull = self.settings["ingest-mode"] == "pull"
                want_ingest = stopping_at is None and not waiting and not (pull and self._pull_blocked())
                if want_ingest != ingest_registered:
                    for sock in self.ingest:
                        poller.register(sock, zmq.POLLIN) if want_ingest else poller.unregister(sock)
                    ingest_registered = want_ingest
                events = dict(poller.poll(20 if self.spool is not None else 100))
                if self.publisher in events:
                    self._drain_subscriptions()
                    if waiting and self.subscribers >= self.settings["wait-subscribers"]:
                        waiting = False
                        self.emit({"event": "ingesting", "subscribers": self.subscribers})
                while self.results.poll(0):
                    self._collect(self.results.recv_multipart())
                self._release_ready()
                if self.spool is not None:
                    self.spool.commit()                  # group commit: this turn's records are now stored
                    self.sender.pump()
                    if time.monotonic() - last_trim > 1.0:
                        self.spool.trim()
                        last_trim = time.monotonic()
                if stopping_at is None:
                    self._check_workers()
                for sock in self.ingest:
                    if sock in events:
                        for _ in range(50):          # take what is queued, but let results in too
                            if pull and self._pull_blocked():
                                break                    # PULL: leave the rest queued (back-pressure)
                            try:
                                parts = recv_bounded(sock, MESSAGE_FRAMES, zmq.NOBLOCK)
                            except zmq.Again:
                                break
                            except TooManyParts as exc:
                                self.counts["frames_in"] += 1
                                self._count("error", exc.reason, f"rejected frame: {exc}")
                                continue
                            self._accept(parts)
                if time.monotonic() - last_status > 5:
                    self._status()
                    last_status = time.monotonic()
        finally:
            lost = len(self.pending)
            for sock in self.ingest:                  # queued but never read: counted too
                while sock.poll(0):
                    sock.recv_multipart()
                    self.counts["frames_in"] += 1
                    lost += 1
            if lost:
                self.counts["drop:shutdown"] += lost
                self.metrics.drops.labels("shutdown").inc(lost)
                self.log.warning(f"{lost} frames not encoded at shutdown", extra={"fields": {"reason": "shutdown"}})
            self._close()
        summary = self.summary()
        summary["elapsed_s"] = round(time.monotonic() - started, 3)
        self.emit(summary)
        self.log.info("stopped", extra={"fields": {"records_out": self.counts["records_out"]}})
        return 0

    def _close(self):
        for sock in self.task_sockets:          # every worker has one: each gets its stop
            try:
                sock.send_multipart([b"stop"], self.zmq.NOBLOCK)
            except self.zmq.Again:
                pass
        for worker in self.workers:
            worker.join(timeout=2)
            if worker.is_alive():
                worker.terminate()
        for sock in self.ingest + self.task_sockets + [self.tasks, self.results]:
            sock.close(linger=0)
        self.publisher.close()                  # LINGER bounds this
        if self.curve is not None:
            self.curve.stop()
        if self.spool is not None:
            self.spool.close()                  # commits, and keeps the receivers' acks
        if getattr(self, "metrics_server", None):
            self.metrics_server.shutdown()
        self.context.term()
