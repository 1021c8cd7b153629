"""The receiver daemon: records in, reconstructed surfaces out.

::

    encoder(s) --SUB--> backlog --> workers: decode, densify --> in arrival order, sinks
                (main loop: unpack,   (--workers threads,          |-> DIR/frames.jsonl (a line per record)
                 gaps, drop-oldest)    :mod:`.reconstruct`)         |-> DIR/<sensor>_<seq>.<npy|png|ply|...>
                                                                   |-> --record MCAP
                                                                   '-> XPUB frame.<sensor> (float32 grids)

Each record's header carries its codec config, so the receiver needs no out-of-band
knowledge.  The main loop takes everything off the sockets as it comes, so ZeroMQ's
queue never fills; the records wait in the backlog for a worker (:mod:`.pipeline`),
and come back in arrival order, each sensor's frames in sequence.  Sequence gaps are
counted per sensor on arrival (PUB/SUB drops silently under load).  A live receiver
that falls behind keeps at most ``--queue`` records waiting and drops the oldest,
each counted as ``behind`` with its sensor, so new frames keep flowing.  A malformed
record is logged and counted, and the receiver goes on.  With ``--delivery
reliable`` it connects one DEALER per encoder (:mod:`.delivery`), delivers each
spool seq once, drops nothing (its credit bounds what the encoder sends), and keeps
its position in frames.jsonl, fsynced before each acknowledgement, so a restart
resumes where it stopped.
"""

import json
import os
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from surfpatch.codec import SurfpatchError, rays_cache_bytes, warm_up

from . import config
from .base import Daemon
from .checkpoint import Checkpoint, Quarantine, lock_folder
from .delivery import ReliableReceiver, describe_event
from .grids import grid_frame
from .lifecycle import TooManyParts, host_name, network_socket, recv_bounded
from .metrics import WIRE_REASONS, SensorLabels, held_gauge, new_registry, reason_counter
from .outputs import SAVE_FORMATS, check_outputs
from .pipeline import Arrival, Pipeline
from .reconstruct import StreamDecoders, not_a_record, reconstruct, reconstruct_message, stream_key
from .security import CurveServer, check_keys, make_curve_client
from .sinks import Frame, SinkContext, Sinks, open_sinks
from .wire import CONTROL_FRAMES, MESSAGE_FRAMES, NAME, Parts, WireError, pack_frame, unpack

__all__ = ["reconstruct", "Receiver", "check_settings", "SAVE_FORMATS"]


#: What the receiver counts a record or message under, besides the wire's reasons.
ERROR_REASONS = (*WIRE_REASONS, "bad_codec", "bad_record", "record_failed", "save_failed", "bad_kind",
                 "link_dropped", "over_budget", "quarantine_failed", "internal")


def check_settings(settings: config.Settings) -> None:
    """Refuse settings the receiver cannot start with (SurfpatchError, one line):
    what ``--check-config`` and the start-up both check before opening anything."""
    s = settings
    check_outputs(s)
    if not s["connect"]:
        raise SurfpatchError("receiver: no --connect endpoint")
    if s["name"] is not None and not NAME.match(s["name"]):
        raise SurfpatchError(f"receiver: --name {s['name']!r}: use 1 to 64 of A-Z a-z 0-9 _ . -")
    if s["curve-server-key"] and not s["curve-secret"]:
        raise SurfpatchError("receiver: --curve-server-key needs --curve-secret (this receiver's own key)")
    if s["curve-secret"] and not (s["curve-server-key"] or s["publish-clients"]):
        raise SurfpatchError("receiver: --curve-secret needs --curve-server-key (to connect with CURVE) "
                             "or --publish-clients (to publish with it)")
    if s["publish-clients"] and not (s["publish"] and s["curve-secret"]):
        raise SurfpatchError("receiver: --publish-clients needs --publish and --curve-secret")
    check_keys(s, "receiver", ("curve-server-key",))


class Receiver(Daemon):
    """The receiver daemon.  ``settings`` is a resolved dict (:mod:`.config`)."""

    name = "receiver"
    settings_table = config.RECEIVER_SETTINGS

    def __init__(self, settings: config.Settings, reload_settings: "Callable[[], config.Settings] | None" = None,
                 emit: "Callable[[Any], object]" = print) -> None:
        super().__init__(settings, reload_settings, emit)
        check_settings(settings)
        from prometheus_client import Counter as PCounter, Histogram
        self.registry = r = new_registry("receiver")
        self.m_sensor = SensorLabels()
        self.m_records = PCounter("surfpatch_receiver_records_reconstructed", "records reconstructed, by sensor",
                                  ["sensor"], registry=r)
        self.m_bytes = PCounter("surfpatch_receiver_received_bytes", "bytes of records received", registry=r)
        self.m_errors = reason_counter("surfpatch_receiver_errors", "records rejected, by reason", ERROR_REASONS, r)
        self.m_gaps = PCounter("surfpatch_receiver_sequence_gaps", "records missing per sensor", registry=r)
        self.m_quarantined = PCounter("surfpatch_receiver_quarantined_records", "records kept in --out/quarantine "
                                      "(a sink could not store them)", registry=r)
        steps = (0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0)
        self.m_decode = Histogram("surfpatch_receiver_decode_seconds", "record decode time", buckets=steps, registry=r)
        self.m_densify = Histogram("surfpatch_receiver_densify_seconds", "densification time per record (with "
                                   "--densify)", buckets=steps, registry=r)
        self.m_latency = Histogram("surfpatch_receiver_latency_seconds", "encoder intake to reconstructed",
                                   buckets=(0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 1, 2, 5), registry=r)
        self.m_behind = PCounter("surfpatch_receiver_behind_records", "live records dropped because newer ones "
                                 "waited (the backlog held --queue), by sensor", ["sensor"], registry=r)
        self.streams = StreamDecoders()          # (sensor, codec config) -> its stream decoder, the last 64
        self.backlog: "deque[Arrival]" = deque()   # arrived, waiting for a worker
        held_gauge("surfpatch_receiver_held", "what the receiver holds, each bounded", {
            "rays_cache_bytes": rays_cache_bytes, "stream_decoders": lambda: len(self.streams),
            "backlog_records": lambda: len(self.backlog)}, r)
        self.sub = self.jsonl = self.pipeline = self.checkpoint = self.quarantine = self.out_lock = None
        self.sinks = Sinks([])                   # where each reconstructed frame goes (.sinks)
        self.links: "dict[Any, tuple[str, ReliableReceiver]]" = {}     # reliable: DEALER -> its encoder
        self.reason_metrics = {"error": self.m_errors}

    def _prepare(self):
        warm_up()                        # the compact and densify kernels: the first record is not the slow one

    def _open_sockets(self, context):
        import zmq
        s = self.settings

        def secure(sock):
            if s["curve-server-key"]:
                make_curve_client(sock, s["curve-secret"], s["curve-server-key"])
            return sock

        self.pipeline = Pipeline(s["workers"])
        if s["out"]:
            out = Path(s["out"])
            self.out_lock = lock_folder(out)     # one receiver a folder: refused before anything in it is touched
            # The position (reliable) and the log's length: read in O(1), whatever the uptime.
            self.checkpoint = Checkpoint.open(out, reliable=s["delivery"] == "reliable", report=self.log.error)
            self.quarantine = Quarantine(out / "quarantine", s["quarantine-max-mb"] << 20)
        if s["delivery"] == "reliable":
            # One DEALER per encoder, each with its own position in that encoder's spool.
            # The name goes in the hello; the routing id is the ROUTER's to choose, so
            # no connection can claim another's.
            name = s["name"] or host_name()
            positions = self.checkpoint.positions if self.checkpoint is not None else {}
            for endpoint in s["connect"]:
                dealer = secure(network_socket(context, zmq.DEALER))
                dealer.setsockopt(zmq.MAXMSGSIZE, s["max-message-mb"] << 20)
                dealer.setsockopt(zmq.RCVHWM, s["credit"] + 16)   # credit bounds what can arrive
                dealer.connect(endpoint)
                self._watch_links(dealer, [endpoint])
                epoch, seq = positions.get(endpoint, (None, None))
                self.links[dealer] = (endpoint, ReliableReceiver(dealer, epoch, seq, s["credit"], name=name,
                                                                 max_bytes=s["max-message-mb"] << 20))
        else:
            self.sub = secure(network_socket(context, zmq.SUB))
            self.sub.setsockopt(zmq.MAXMSGSIZE, s["max-message-mb"] * 2 ** 20)
            self.sub.setsockopt(zmq.RCVHWM, s["queue"])
            self.sub.setsockopt(zmq.SUBSCRIBE, b"")       # every topic: bad topics are counted
            for endpoint in s["connect"]:
                self.sub.connect(endpoint)
            self._watch_links(self.sub, s["connect"])
        if s["publish-clients"]:
            self.curve = CurveServer(context, s["curve-secret"], s["publish-clients"])   # before the bind
        if s["publish"]:
            self._rebind_publisher(s["publish"])
        if s["out"]:
            self.jsonl = open(Path(s["out"]) / "frames.jsonl", "a", buffering=1)
        self.open_outputs()

    def open_outputs(self) -> None:
        """The sinks the settings ask for (:mod:`.sinks`), with their metrics."""
        s = self.settings
        try:
            self.sinks = open_sinks(s, SinkContext(lambda: self.publisher, self.log.warning, self.watchdog.tick, self.registry),
                                    self.registry)
        except OSError as exc:
            raise SurfpatchError(f"receiver: --record {s['record']}: {exc.strerror or exc}") from None

    def _rebind_publisher(self, endpoint):
        zmq = self.zmq
        self._bind_publisher(zmq.XPUB, endpoint)
        if self.curve is not None:
            self.curve.self_test(self.publisher.getsockopt(zmq.LAST_ENDPOINT).decode(), zmq.SUB)

    def _polled_sockets(self):
        return [*self._inputs(), self.pipeline.wake_fd]       # a worker's result wakes the loop

    def _ready_event(self):
        for _, link in self.links.values():
            link.hello()
        ready = {"event": "ready"}
        if self.publisher is not None:
            ready["publish"] = self.publisher.getsockopt(self.zmq.LAST_ENDPOINT).decode()
        return ready

    def _log_line(self, **entry):
        if self.jsonl is not None:
            self.jsonl.write(json.dumps(entry) + "\n")

    def _sink_failures(self, sink, failures, item=None, message=None):
        """Count and log a sink's failures; a sink that quarantines keeps the record."""
        where = {"sensor": message.sensor, "seq": message.seq} if message is not None else {}
        for reason, line in failures:
            self._count("error", reason, line, **where)
        if failures and sink.quarantines and item is not None:
            self._quarantine(item.parts, failures[0][0], "; ".join(line for _, line in failures), item.received_ns,
                             **where, **item.delivery_fields())

    def _quarantine(self, parts, reason, error, received_ns, **fields):
        """Keep a record a sink could not store under --out/quarantine/, with why."""
        if self.quarantine is None:
            return
        try:
            path = self.quarantine.keep(parts, reason, error, received_ns, **fields)
        except OSError as exc:
            self._count("error", "quarantine_failed", f"quarantine: {exc.strerror or exc}")
            return
        self.counts["quarantined"] += 1
        self.m_quarantined.inc()
        self.log.warning(f"record quarantined as {path.name}", extra={"fields": {"reason": reason}})

    # ------------------------------------------------------------------ one record
    def _arrive(self, parts, delivery=None):
        """A message off the wire: unpacked and checked here (cheap), gaps counted at
        arrival (a record dropped later as ``behind`` is not a gap); an Arrival, or
        None when the message was refused (counted)."""
        item = Arrival(parts, delivery, time.time_ns())
        self.counts["messages_in"] += 1
        self.m_bytes.inc(sum(len(p) for p in parts))
        try:
            message = unpack(parts)
            if message.kind != "record":
                raise not_a_record(message)
            if self.sinks.max_capture_ns is not None and message.capture_ns > self.sinks.max_capture_ns:
                raise WireError("bad_header", f"capture_ns {message.capture_ns} is after 2038-01-19, past what a "
                                              "ROS 2 stamp (int32 seconds) in --record holds")
        except WireError as exc:
            self._refuse(item, exc)
            return None
        item.message = message
        item.gap = self.sequences.missing_before(message.sensor, message.seq)
        if item.gap:
            self.counts["sequence_gaps"] += item.gap
            self.m_gaps.inc(item.gap)
            self.log.warning("sequence gap", extra={"fields": {"sensor": message.sensor, "missing": item.gap,
                                                               "after": message.seq - item.gap - 1}})
        return item

    def _work(self, item):
        """What a worker runs for ``item``: (grid, timings, the message --publish sends)."""
        s = self.settings
        densify_m, method, budget = s["densify"], s["method"], s["max-samples"]   # as they are now (a reload)

        publish = self.publisher is not None
        # The rays of a camera (an undistortion over every pixel) are worked out here, off
        # the main loop, when a sink will need them: the sinks then find them cached.
        rays = self.sinks.needs_rays
        message = item.message

        def work(decoded):
            timings = {}
            grid = reconstruct_message(message, densify_m, method, self.streams, timings, budget, decoded)
            if rays and grid.camera is not None:
                grid.camera.rays()
            if not publish:
                return grid, timings, None
            depth, fields = grid_frame(grid, floats=True)        # float32 and its CRC, off the main thread
            return grid, timings, pack_frame(depth, sensor=message.sensor, seq=message.seq,
                                             capture_ns=message.capture_ns, **fields)
        return work

    def handle(self, parts: Parts, delivery: "tuple[str, int, int] | None" = None) -> None:
        """Reconstruct one message in this thread and feed the sinks, as the loop does through
        its workers; ``delivery`` (reliable: endpoint, epoch, seq) goes into its log line."""
        item = self._arrive(parts, delivery)
        if item is not None:
            try:
                result, error = self._work(item)(lambda: None), None
            except Exception as exc:              # noqa: BLE001 (a record's failure is the record's)
                result, error = None, exc
            self._finish_record(item, result, error)

    def _finish_record(self, item, result, error):
        """A reconstructed record to the sinks, in order; or its failure counted.  One
        guard: whatever a sink raises is this record's failure, never the daemon's."""
        if error is None:
            try:
                self._to_sinks(item, *result)
                return
            except Exception as exc:              # noqa: BLE001 (counted as internal, with its traceback)
                error = exc
        self._refuse(item, error)

    def _to_sinks(self, item, grid, timings, published):
        message = item.message
        delivery = item.delivery_fields()
        frame = Frame(message, grid, published)
        for sink, failures in self.sinks.write(frame):
            self._sink_failures(sink, failures, item, message)
        latency_ms = (time.time_ns() - message.entered_ns) / 1e6     # a replay's stamps are years old
        self.counts["records"] += 1
        self.m_records.labels(self.m_sensor(message.sensor)).inc()
        self.m_latency.observe(latency_ms / 1e3)
        self.m_decode.observe(timings["decode_s"])
        if self.settings["densify"]:
            self.m_densify.observe(timings["densify_s"])
        self._log_line(sensor=message.sensor, seq=message.seq, ok=True, error=None, record_bytes=len(message.payload),
                       latency_ms=round(latency_ms, 3), shape=list(grid.shape), gap_before=item.gap, **delivery)

    def _refuse(self, item, exc):
        """Count, log and quarantine a record that could not be reconstructed."""
        if not isinstance(exc, (WireError, SurfpatchError)):
            unexpected = not isinstance(exc, (ValueError, MemoryError))    # (a decoder's refusal)
            if unexpected:
                self.log.error("a record failed unexpectedly (a bug): counted as internal", exc_info=exc)
            exc = SurfpatchError(f"{type(exc).__name__}: {exc}")      # this record only
            exc.reason = "internal" if unexpected else "record_failed"
        reason = self._reject(exc, "record")
        delivery = item.delivery_fields()
        self._log_line(ok=False, error=f"{reason}: {exc}", record_bytes=len(item.parts[-1]) if item.parts else 0,
                       received_ns=item.received_ns, **delivery)
        self._quarantine(item.parts, reason, str(exc), item.received_ns, **delivery)

    def _behind(self, item):
        """A live record dropped unreconstructed: newer ones were waiting."""
        _, sensor, seq, record_bytes = item.action
        self.counts["drop:behind"] += 1
        self.m_behind.labels(self.m_sensor(sensor)).inc()
        self._log_line(sensor=sensor, seq=seq, ok=False, error=f"behind: dropped, {self.settings['queue']} newer "
                       f"records were waiting", record_bytes=record_bytes, received_ns=item.received_ns,
                       gap_before=item.gap)

    def summary(self) -> "dict[str, Any]":
        c = self.counts
        summary = {"event": "summary", "messages_in": c["messages_in"], "records": c["records"],
                   "errors": {k[6:]: v for k, v in c.items() if k.startswith("error:")},
                   "drops": {k[5:]: v for k, v in c.items() if k.startswith("drop:")},
                   "sequence_gaps": c["sequence_gaps"], "quarantined": c["quarantined"], **self.sinks.summary()}
        if self.links:
            summary["delivery"] = {**{k: c[k] for k in ("spool_gap_records", "epoch_changes", "spool_rollbacks")},
                                   **{k: sum(link.counts[k] for _, link in self.links.values())
                                      for k in ("duplicates", "out_of_order", "gap_seqs", "hellos")}}
        return summary

    # ------------------------------------------------------------------ the loop
    def _turn(self, events, stopping):
        if self.publisher is not None and self.publisher in events:
            self._tally_subscriptions("publishing")
        self._release()
        if not self._waiting:
            if self.sub is not None:
                self._receive_live()
            for dealer, (endpoint, link) in self.links.items():
                self._receive_reliably(dealer, endpoint, link)
        self._feed()
        self._release()
        for _, link in self.links.values():
            link.tick(busy=self.pipeline.queued > 0)

    def _feed(self):
        """Hand the backlog to the workers, a few records each: the rest wait in the
        backlog, where a live receiver that falls behind drops the oldest."""
        while self.backlog and self.pipeline.inflight < self.pipeline.workers + 1:
            item = self.backlog.popleft()
            if item.message is not None:
                self.pipeline.submit(item, self._work(item), stream=stream_key(item.message))
            else:                                 # refused on arrival, or a delivery event: only its place
                self.pipeline.place(item)

    def _release(self):
        """What the workers finished, to the sinks in arrival order; then (reliable)
        the log made durable, the position checkpointed and acknowledged."""
        positions = {}
        for item, result, error in self.pipeline.released():
            if item.action is not None and item.action[0] == "behind":
                self._behind(item)
            elif item.action is not None:
                self._delivery_event(item)
            elif item.message is not None:        # (else refused on arrival, counted then)
                self._finish_record(item, result, error)
            if item.delivery is not None:
                positions[item.delivery[0]] = item.delivery[1:]
        if not positions:                        # live: the log rotates as it grows (reliable: in save)
            self.jsonl = self.checkpoint.rotated(self.jsonl) if self.sub and self.jsonl else self.jsonl
            return
        if self.jsonl is not None:               # durable, then checkpointed, then acknowledged
            self.jsonl.flush()
            os.fsync(self.jsonl.fileno())
        for endpoint, link in self.links.values():
            if endpoint in positions:
                link.completed(*positions[endpoint])
        if self.checkpoint is not None:
            self.jsonl = self.checkpoint.save({ep: (ln.done_epoch, ln.done) for ep, ln in self.links.values()
                                               if ln.done_epoch is not None}, self.jsonl)
        for endpoint, link in self.links.values():
            if endpoint in positions:
                link.ack()

    def _drained(self, stopping_for_s):
        """Drain what is already queued and in the workers, within the drain bound, then stop."""
        queued = self.backlog or self.pipeline.queued or any(sock.poll(0) for sock in self._inputs())
        return not queued or stopping_for_s > self.settings["drain-s"]

    def _status(self):
        c, errors = self.counts, sum(v for k, v in self.counts.items() if k.startswith("error:"))
        return f"records {c['records']}, gaps {c['sequence_gaps']}, behind {c['drop:behind']}, errors {errors}"

    def _finish(self):
        for sink, failures in self.sinks.finish():
            self._sink_failures(sink, failures)

    def _receive_live(self):
        """Everything the SUB holds, into the backlog: ZeroMQ's queue never fills, so its
        input never stops (libzmq aborts in ``restart_input`` when a connection whose
        input stopped on a full queue is replaced after a heartbeat timeout: libzmq
        issue 3937).  Past ``queue`` waiting, the oldest is dropped as ``behind``."""
        zmq = self.zmq
        dropped = 0
        for _ in range(4096):
            try:
                parts = recv_bounded(self.sub, MESSAGE_FRAMES, zmq.NOBLOCK)
            except zmq.Again:
                break
            except TooManyParts as exc:
                self._reject(exc)
                continue
            item = self._arrive(parts)
            if item is None:
                continue
            self.backlog.append(item)
            while len(self.backlog) > self.settings["queue"]:
                self.pipeline.place(self.backlog.popleft().dropped())   # counted and logged in its place
                dropped += 1
        if dropped:
            self.log.warning(f"{dropped} records dropped unreconstructed: the receiver is behind",
                             extra={"fields": {"reason": "behind", "dropped": dropped,
                                               "queue": self.settings["queue"]}})

    def _reject(self, exc, what="message"):
        """Count and log a rejected input under its reason; return the reason."""
        reason = getattr(exc, "reason", "bad_record")
        self._count("error", reason, f"rejected {what}: {exc}")
        return reason

    def _inputs(self):
        """The sockets records arrive on: the SUB (live) or one DEALER per encoder (reliable)."""
        return [self.sub] if self.sub is not None else list(self.links)

    def _receive_reliably(self, dealer, endpoint, link):
        """What one encoder sent, into the backlog in spool order: its credit bounds it,
        and nothing is dropped.  Acknowledged once released (:meth:`_release`)."""
        zmq = self.zmq
        for _ in range(4096):
            try:
                frames = recv_bounded(dealer, CONTROL_FRAMES + MESSAGE_FRAMES, zmq.NOBLOCK)
                action = link.handle(frames)
            except zmq.Again:
                break
            except (WireError, TooManyParts) as exc:
                self._reject(exc)
                continue
            if action is None:
                continue
            kind, body = action
            delivery = (endpoint, link.epoch, link.delivered)
            if kind == "rec":                     # refused on arrival: still in the stream, for its place
                item = self._arrive(body, delivery) or Arrival(body, delivery, time.time_ns())
            else:
                item = Arrival(None, delivery, time.time_ns(), action=(kind, body))
            self.backlog.append(item)

    def _delivery_event(self, item):
        """A reliable link's gap or spool change, counted and logged in its place in the stream."""
        kind, body = item.action
        endpoint, epoch, seq = item.delivery
        if kind == "gap":
            self.counts["spool_gap_records"] += body[1] - body[0] + 1
        else:
            self.counts["epoch_changes" if kind == "epoch" else "spool_rollbacks"] += 1
        level, text, fields, error = describe_event(kind, body, endpoint)
        self.log.log(level, text, extra={"fields": fields})
        self._log_line(ok=False, error=error, endpoint=endpoint, epoch=epoch,
                       spool_seq=body[1] if kind == "gap" else seq)

    def _apply_reload(self, fresh):
        for key in ("densify", "method"):
            self.settings[key] = fresh[key]
        self.log.info("reloaded", extra={"fields": {"densify": fresh["densify"], "method": fresh["method"]}})

    def _close_sockets(self):
        if self.pipeline is not None:
            left = len(self.backlog) + self.pipeline.inflight
            if left:                              # past --drain-s: counted, never silently gone
                self.counts["drop:shutdown"] += left
                self.log.warning(f"{left} records not reconstructed by the end of --drain-s",
                                 extra={"fields": {"reason": "shutdown", "dropped": left}})
            self.pipeline.close()
        for sock in self._inputs():
            sock.close(linger=0)
        if self.jsonl is not None:
            self.jsonl.close()
        for sink in self.sinks:
            try:
                sink.close()
            except OSError as exc:               # the others still close
                self.log.error(f"{type(sink).__name__}: closing failed: {exc.strerror or exc}")
