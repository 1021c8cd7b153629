"""The receiver daemon: records in, reconstructed surfaces out.

::

    encoder(s) --SUB--> decode --> densify (--densify M --method ...) --> sinks
                                                                      |-> DIR/frames.jsonl (one line per record)
                                                                      |-> DIR/<sensor>_<seq>.<npy|png|ply|obj>
                                                                      '-> XPUB frame.<sensor> (float32 grids)

Each record's header carries its codec config, so the receiver needs no out-of-band
knowledge.  Sequence gaps are detected per sensor (PUB/SUB drops silently under load)
and counted; a malformed record is logged and counted, and the receiver goes on.
With ``--delivery reliable`` it connects one DEALER per encoder (:mod:`.delivery`),
delivers each spool seq once, and keeps its position in frames.jsonl, fsynced
before each acknowledgement, so a restart resumes where it stopped.
:func:`reconstruct` is the pure step; the loop around it owns the sockets.
"""

import json
import os
import re
import socket
import time
from collections import deque
from pathlib import Path

from surfpatch.codec import SurfpatchError, densify, get_codec, output_rows, save_grid, warm_up
from surfpatch.codec.files import declared_shape

from .base import Daemon
from .checkpoint import Checkpoint, Quarantine
from .delivery import ReliableReceiver
from .frames import grid_frame
from .lifecycle import TooManyParts, network_socket, recv_bounded
from .metrics import WIRE_REASONS, SensorLabels, new_registry, reason_counter
from .security import CurveServer, check_keys, make_curve_client
from .wire import CONTROL_FRAMES, MESSAGE_FRAMES, NAME, WireError, pack_frame, unpack

__all__ = ["reconstruct", "Receiver", "check_settings", "SAVE_FORMATS"]


def _host_name():
    """The host name as a receiver name (characters a name may not have become '-')."""
    return re.sub(r"[^A-Za-z0-9_.-]", "-", socket.gethostname())[:64] or "receiver"



def reconstruct(parts, densify_m=0, method="laplace", streams=None, timings=None, max_samples=None):
    """Decode (and densify) one record message; return (message, grid).  ``timings``
    (a dict) gets ``decode_s`` and ``densify_s``.  A record whose grid, or densified
    grid, would have more than ``max_samples`` samples is refused (``over_budget``)
    before anything is decoded.

    ``streams`` (a dict the caller keeps) holds each sensor's stream decoder
    (``codec.stream_decoder()``), so records coded against the sensor's previous
    frame decode; without it every record is decoded alone, and such records are
    refused.  Raises WireError (reason = the failed check) or SurfpatchError
    (``bad_record``)."""
    message = unpack(parts)
    if message.kind != "record":
        raise WireError("bad_topic", "the receiver takes record messages")
    try:
        codec = get_codec(message.header["codec"])
    except (TypeError, ValueError) as exc:
        raise WireError("bad_codec", f"record codec config: {exc}") from None
    try:
        text = bytes(message.payload).decode("ascii")
    except UnicodeDecodeError:
        raise WireError("bad_record", "record payload is not ASCII") from None
    source = f"record {message.sensor}#{message.seq}"
    declared = declared_shape(text, source)
    if list(declared) != list(message.header["shape"]):
        # Before decoding: what a record declares is what it allocates.
        raise WireError("bad_record", f"record declares {declared[0]} x {declared[1]}, its header "
                                      f"{message.header['shape'][0]} x {message.header['shape'][1]}")
    samples = output_rows(declared[0], densify_m) * declared[1]
    if max_samples is not None and samples > max_samples:
        raise WireError("over_budget", f"record of {declared[0]} x {declared[1]} would make {samples} samples "
                                       f"(with --densify {densify_m}); --max-samples is {max_samples}")
    started = time.perf_counter()
    if streams is not None:
        key = (message.sensor, repr(sorted(message.header["codec"].items())))
        decoder = streams.get(key)
        if decoder is None:
            decoder = streams[key] = codec.stream_decoder()
        grid = decoder.decode(text, source=source)
    else:
        grid = codec.decode(text, source=source)
    if list(grid.shape) != list(message.header["shape"]):
        raise WireError("bad_record", f"record decodes to {grid.shape}, header says {message.header['shape']}")
    if grid.camera is None and message.camera is not None:    # a paper record's travels in the wire header
        grid = grid.replace(camera=message.camera)
    decoded = time.perf_counter()
    if densify_m:
        grid = densify(grid, densify_m, method)
    if timings is not None:
        timings.update(decode_s=decoded - started, densify_s=time.perf_counter() - decoded)
    return message, grid


#: --save types: a file suffix, or ``points`` (a .ply point cloud in metres).
SAVE_FORMATS = ("npy", "png", "ply", "obj", "pcd", "points")
#: What the receiver counts a record or message under, besides the wire's reasons.
ERROR_REASONS = (*WIRE_REASONS, "bad_codec", "bad_record", "record_failed", "save_failed", "bad_kind",
                 "link_dropped", "over_budget", "quarantine_failed")


def _check_sinks(s):
    for ext in s["save"]:
        if ext not in SAVE_FORMATS:
            raise SurfpatchError(f"receiver: --save {ext}: choose {', '.join(SAVE_FORMATS)}")
    if (s["save"] or s["save-last"]) and not s["out"]:
        raise SurfpatchError("receiver: --save and --save-last need --out DIR")
    if s["record"] and Path(s["record"]).exists():
        raise SurfpatchError(f"receiver: --record {s['record']} exists already; it is never overwritten")
    if s["record"] and not Path(s["record"]).resolve().parent.is_dir():
        raise SurfpatchError(f"receiver: --record {s['record']}: its folder does not exist")


def check_settings(settings):
    """Refuse settings the receiver cannot start with (SurfpatchError, one line):
    what ``--check-config`` and the start-up both check before opening anything."""
    s = settings
    _check_sinks(s)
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

    def __init__(self, settings, reload_settings=None, emit=print):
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
        self.m_decode = Histogram("surfpatch_receiver_decode_seconds", "decode time per record", buckets=steps,
                                  registry=r)
        self.m_densify = Histogram("surfpatch_receiver_densify_seconds", "densification time per record (with "
                                   "--densify)", buckets=steps, registry=r)
        self.m_latency = Histogram("surfpatch_receiver_latency_seconds", "capture to reconstructed",
                                   buckets=(0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 1, 2, 5), registry=r)
        self.streams = {}                        # (sensor, codec config) -> its stream decoder
        self.saved = {}
        self.last_grid = {}
        self.sub, self.links, self.jsonl, self.recorder = None, {}, None, None
        self.checkpoint = self.quarantine = None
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

        if s["out"]:
            out = Path(s["out"])
            out.mkdir(parents=True, exist_ok=True)
            # The position (reliable) and the log's length: read in O(1), whatever the uptime.
            self.checkpoint = Checkpoint.open(out, reliable=s["delivery"] == "reliable")
            self.quarantine = Quarantine(out / "quarantine", s["quarantine-max-mb"] << 20)
        if s["delivery"] == "reliable":
            # One DEALER per encoder, each with its own position in that encoder's spool.
            # The name goes in the hello; the routing id is the ROUTER's to choose, so
            # no connection can claim another's.
            name = s["name"] or _host_name()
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
        if s["record"]:
            from .recorder import McapRecorder
            try:
                self.recorder = McapRecorder(s["record"], s["record-encoding"], s["record-points"])
            except OSError as exc:
                raise SurfpatchError(f"receiver: --record {s['record']}: {exc.strerror}") from None

    def _rebind_publisher(self, endpoint):
        zmq = self.zmq
        self._bind_publisher(zmq.XPUB, endpoint)
        if self.curve is not None:
            self.curve.self_test(self.publisher.getsockopt(zmq.LAST_ENDPOINT).decode(), zmq.SUB)

    def _polled_sockets(self):
        return self._inputs()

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

    def _save(self, message, grid, types=None):
        """Write the --save files; return what failed, as one line (None: nothing)."""
        s = self.settings
        keep = s["keep-last"]
        paths, failed = [], []
        for ext in types or s["save"]:
            name = f"{message.sensor}_{message.seq:08d}" + ("_points.ply" if ext == "points" else f".{ext}")
            path = Path(s["out"]) / name
            try:
                save_grid(grid, path, points=ext == "points")
            except (SurfpatchError, OSError) as exc:
                # A frame a file type cannot hold (a PNG of negative depths) or a full disk:
                # counted, and the other types and the stream go on. Exiting would
                # crash-loop a reliable receiver on the same record for ever.
                self._count("error", "save_failed", f"--save {ext}: {exc}", sensor=message.sensor, seq=message.seq)
                failed.append(f"--save {ext}: {exc}")
                continue
            paths.append(path)
        if keep:
            history = self.saved.setdefault(message.sensor, deque())
            history.append(paths)
            while len(history) > keep:
                for old in history.popleft():
                    old.unlink(missing_ok=True)
        return "; ".join(failed) or None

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

    def handle(self, parts, delivery=None):
        """Reconstruct one message and feed the sinks; count what goes wrong.
        ``delivery`` (reliable mode: endpoint, epoch, seq) goes into its log line."""
        delivery = {} if delivery is None else dict(zip(("endpoint", "epoch", "spool_seq"), delivery))
        received_ns = time.time_ns()
        self.counts["messages_in"] += 1
        self.m_bytes.inc(sum(len(p) for p in parts))
        try:
            timings = {}
            message, grid = reconstruct(parts, self.settings["densify"], self.settings["method"], self.streams,
                                        timings, self.settings["max-samples"])
        except (WireError, SurfpatchError, ValueError, MemoryError) as exc:
            if not isinstance(exc, (WireError, SurfpatchError)):
                exc = SurfpatchError(f"{type(exc).__name__}: {exc}")      # a decoder bug: this record only
                exc.reason = "record_failed"
            reason = self._reject(exc, "record")
            self._log_line(ok=False, error=f"{reason}: {exc}", record_bytes=len(parts[-1]) if parts else 0,
                           received_ns=received_ns, **delivery)
            self._quarantine(parts, reason, str(exc), received_ns, **delivery)
            return
        gap = self.sequences.missing_before(message.sensor, message.seq)
        if gap:
            self.counts["sequence_gaps"] += gap
            self.m_gaps.inc(gap)
            self.log.warning("sequence gap", extra={"fields": {"sensor": message.sensor, "missing": gap,
                                                               "after": message.seq - gap - 1}})
        if self.settings["save-last"]:
            self.last_grid[message.sensor] = (message, grid)
        failed = self._save(message, grid) if self.settings["save"] else None
        if failed:
            self._quarantine(parts, "save_failed", failed, received_ns, sensor=message.sensor, seq=message.seq,
                             **delivery)
        if self.recorder is not None:
            try:
                self.recorder.write(message.sensor, message.seq, message.capture_ns, grid)
            except OSError as exc:               # a full disk: counted, and the frame still goes on
                self._count("error", "record_failed", f"--record: {exc.strerror}", sensor=message.sensor,
                            seq=message.seq)
        if self.publisher is not None:
            depth, fields = grid_frame(grid, floats=True)
            self.publisher.send_multipart(pack_frame(depth, sensor=message.sensor, seq=message.seq,
                                               capture_ns=message.capture_ns, **fields), copy=False)
        latency_ms = (time.time_ns() - message.capture_ns) / 1e6
        self.counts["records"] += 1
        self.m_records.labels(self.m_sensor(message.sensor)).inc()
        self.m_latency.observe(latency_ms / 1e3)
        self.m_decode.observe(timings["decode_s"])
        if self.settings["densify"]:
            self.m_densify.observe(timings["densify_s"])
        self._log_line(sensor=message.sensor, seq=message.seq, ok=True, error=None, record_bytes=len(message.payload),
                       latency_ms=round(latency_ms, 3), shape=list(grid.shape), gap_before=gap, **delivery)

    def summary(self):
        c = self.counts
        summary = {"event": "summary", "messages_in": c["messages_in"], "records": c["records"],
                   "errors": {k[6:]: v for k, v in c.items() if k.startswith("error:")},
                   "sequence_gaps": c["sequence_gaps"], "quarantined": c["quarantined"]}
        if self.links:
            summary["delivery"] = {"spool_gap_records": c["spool_gap_records"], "epoch_changes": c["epoch_changes"],
                                   **{k: sum(link.counts[k] for _, link in self.links.values())
                                      for k in ("duplicates", "out_of_order", "gap_seqs", "hellos")}}
        return summary

    def _turn(self, events, stopping):
        if self.publisher is not None and self.publisher in events:
            self._tally_subscriptions("publishing")
        if self.sub in events and not self._waiting:
            self._receive_live()
        for dealer, (endpoint, link) in self.links.items():
            if dealer in events and not self._waiting:
                self._receive_reliably(dealer, endpoint, link)
            link.tick()

    def _drained(self, stopping_for_s):
        """Drain what is already queued, within the drain bound, then stop."""
        queued = any(sock.poll(0) for sock in self._inputs())
        return not queued or stopping_for_s > self.settings["drain-s"]

    def _status(self):
        errors = sum(v for k, v in self.counts.items() if k.startswith("error:"))
        return f"records {self.counts['records']}, gaps {self.counts['sequence_gaps']}, errors {errors}"

    def _finish(self):
        for message, grid in self.last_grid.values():
            self._save(message, grid, self.settings["save"] or ["ply"])

    def _receive_live(self):
        zmq = self.zmq
        for _ in range(50):
            try:
                parts = recv_bounded(self.sub, MESSAGE_FRAMES, zmq.NOBLOCK)
            except zmq.Again:
                break
            except TooManyParts as exc:
                self._reject(exc)
                continue
            self.handle(parts)

    def _reject(self, exc, what="message"):
        """Count and log a rejected input under its reason; return the reason."""
        reason = getattr(exc, "reason", "bad_record")
        self._count("error", reason, f"rejected {what}: {exc}")
        return reason

    def _inputs(self):
        """The sockets records arrive on: the SUB (live) or one DEALER per encoder (reliable)."""
        return [self.sub] if self.sub is not None else list(self.links)

    def _receive_reliably(self, dealer, endpoint, link):
        """Deliver what one encoder sent, make the log durable, then acknowledge."""
        zmq = self.zmq
        delivered = False
        for _ in range(50):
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
            if kind == "rec":
                self.handle(body, (endpoint, link.epoch, link.delivered))
            elif kind == "gap":
                first, last, reason = body
                self.counts["spool_gap_records"] += last - first + 1
                why = ("over this receiver's --max-message-mb" if reason == "too_large"
                       else "lost by the encoder's spool")
                self.log.warning(f"spool seqs {first}..{last} will not come: {why}",
                                 extra={"fields": {"first": first, "last": last, "reason": reason or "spool_gap"}})
                self._log_line(ok=False, error=f"gap: spool seqs {first}..{last} {why}", endpoint=endpoint,
                               epoch=link.epoch, spool_seq=last)
            else:
                old_epoch, old_seq = body
                self.counts["epoch_changes"] += 1
                self.log.error(f"the encoder at {endpoint} has a new spool: records after seq {old_seq} of its old "
                               f"spool {old_epoch:016x} that were not delivered are lost", extra={"fields": {
                                   "old_epoch": f"{old_epoch:016x}", "last_seq": old_seq}})
                self._log_line(ok=False, error=f"epoch: the encoder's spool {old_epoch:016x} is gone; records after "
                               f"seq {old_seq} not delivered are lost", endpoint=endpoint, epoch=link.epoch,
                               spool_seq=link.delivered)
            delivered = True
        if delivered:
            if self.jsonl is not None:           # durable, then checkpointed, then acknowledged
                self.jsonl.flush()
                os.fsync(self.jsonl.fileno())
                self.jsonl = self.checkpoint.save({ep: (ln.epoch, ln.delivered) for ep, ln in self.links.values()
                                                   if ln.epoch is not None}, self.jsonl)
            link.ack()

    def _apply_reload(self, fresh):
        for key in ("densify", "method"):
            self.settings[key] = fresh[key]
        self.log.info("reloaded", extra={"fields": {"densify": fresh["densify"], "method": fresh["method"]}})

    def _close_sockets(self):
        for sock in self._inputs():
            sock.close(linger=0)
        if self.jsonl is not None:
            self.jsonl.close()
        if self.recorder is not None:
            self.recorder.close()                # the MCAP summary and index
