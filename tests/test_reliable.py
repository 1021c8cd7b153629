"""Reliable delivery: the spool (durability, recovery from torn and damaged segments,
bounds), the delivery protocol against a model, and the daemons over real sockets
with the receiver and the encoder killed."""

import os
import signal
import time

import pytest
import zmq
from hypothesis import settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule

from support import frame_parts, free_port, synthetic_frame, tear_down, wait_delivered
from surfpatch.daemon.delivery import ReliableReceiver, ReliableSender
from surfpatch.daemon.process import DaemonProcess
from surfpatch.daemon.spool import ENTRY_MAGIC, Spool, SpoolError
from surfpatch.daemon.wire import (NO_SEQ, WireError, pack_delivery, pack_parts, unpack_delivery, unpack_parts)

from surfpatch.daemon.wire import pack_frame as _pack_frame


def big_frame(seq):
    return _pack_frame(synthetic_frame(seq, (200, 200)), sensor="cam0", seq=seq, capture_ns=time.time_ns())


def body(n):
    return pack_parts([b"record.cam0", b"surfpatch/1", b"h%d" % n, b"payload %d " % n * 20])


# ------------------------------------------------------------------ the spool

def filled_spool(path, count):
    """A spool at ``path`` holding body(0) .. body(count - 1), not yet committed."""
    spool = Spool.open(path)
    for n in range(count):
        spool.append(body(n))
    return spool


def test_entries_survive_a_reopen_with_their_seqs(tmp_path):
    spool = Spool.open(tmp_path)
    seqs = [spool.append(body(n)) for n in range(10)]
    assert spool.commit() == 10 and seqs == list(range(10)) and spool.durable_seq == 10
    spool.close()
    again = Spool.open(tmp_path)
    assert again.epoch == spool.epoch and again.next_seq == 10
    assert [again.read(n) for n in range(10)] == [body(n) for n in range(10)]
    assert again.counts["recovered"] == 10 and again.counts["corrupt_entries"] == 0


def test_a_torn_tail_is_cut_off_and_its_seq_reused(tmp_path):
    spool = filled_spool(tmp_path, 5)
    spool.close()
    segment = next(tmp_path.glob("*.seg"))
    size = segment.stat().st_size
    with open(segment, "r+b") as f:
        f.truncate(size - 7)                         # a crash in the middle of the last entry
    again = Spool.open(tmp_path)
    assert again.counts["torn_tail_bytes"] > 0 and again.next_seq == 4
    assert again.read(3) == body(3) and again.read(4) is None
    assert again.append(body(99)) == 4               # never committed, so never sent: the seq is free


def test_a_damaged_entry_becomes_a_gap_and_the_rest_survives(tmp_path):
    spool = filled_spool(tmp_path, 6)
    spool.close()
    segment = next(tmp_path.glob("*.seg"))
    data = bytearray(segment.read_bytes())
    third = [i for i in range(len(data)) if data.startswith(ENTRY_MAGIC, i)][2]
    data[third + 40] ^= 0xFF                         # a flipped byte in entry 2's body
    segment.write_bytes(bytes(data))
    again = Spool.open(tmp_path)
    assert again.counts["corrupt_entries"] == 1
    assert again.read(2) is None and again.next_stored(2) == 3
    assert [again.read(n) for n in (0, 1, 3, 4, 5)] == [body(n) for n in (0, 1, 3, 4, 5)]


def test_acknowledgements_are_kept_by_the_next_trim(tmp_path):
    spool = filled_spool(tmp_path, 3)
    spool.commit()
    spool.acknowledge("rx", 1)
    spool.trim()                                     # nothing to delete, but the ack is saved
    assert Spool.open(tmp_path).acks == {"rx": 1}    # as after a crash: no close()


def test_a_deleted_segment_is_a_gap_and_seqs_are_never_reused(tmp_path, monkeypatch):
    monkeypatch.setattr("surfpatch.daemon.spool.SEGMENT_ENTRIES", 4)
    spool = filled_spool(tmp_path, 12)
    spool.acknowledge("rx", 11)                      # a receiver saw everything
    spool.close()
    segments = sorted(tmp_path.glob("*.seg"))
    assert len(segments) == 3
    segments[1].unlink()
    segments[2].unlink()                             # the newest one too
    again = Spool.open(tmp_path)
    assert again.next_stored(4) is None and again.read(5) is None
    assert again.next_seq == 12                      # past the receiver's acknowledgement


def test_trimming_keeps_what_a_receiver_still_needs_and_evicts_by_age(tmp_path, monkeypatch):
    monkeypatch.setattr("surfpatch.daemon.spool.SEGMENT_ENTRIES", 4)
    spool = Spool.open(tmp_path, max_age_s=60)
    for n in range(12):
        spool.append(body(n))
    spool.commit()
    spool.acknowledge("a", 11)
    spool.acknowledge("b", 5)
    assert spool.trim() == 1 and spool.next_stored(0) == 4       # b still needs 4 and 5
    assert spool.counts["evicted"] == 0
    assert spool.trim(now_s=time.monotonic() + 3600) == 1         # too old: gone, counted for b
    assert spool.counts["evicted"] == 2 and spool.next_stored(0) == 8


def test_the_byte_bound_reports_full_until_receivers_catch_up(tmp_path):
    spool = Spool.open(tmp_path, max_bytes=20000)
    while not spool.full():
        spool.append(body(1))
    spool.commit()
    assert spool.stored_bytes >= 20000 and len(spool.segments) >= 8      # rolled over by size
    spool.acknowledge("rx", spool.next_seq - 1)
    spool.trim()
    assert not spool.full() and len(spool.segments) == 1


def test_pull_ingest_is_pushed_back_while_the_spool_is_full(tmp_path):
    """No receiver and a 1 MiB spool: the encoder stops reading, the scanner's sends
    block; a receiver then drains the spool and every frame arrives."""
    context = zmq.Context()
    scanner = context.socket(zmq.PUSH)
    scanner.setsockopt(zmq.LINGER, 0)
    scanner.setsockopt(zmq.SNDHWM, 5)
    scanner_endpoint = f"tcp://127.0.0.1:{scanner.bind_to_random_port('tcp://127.0.0.1')}"
    encoder = DaemonProcess(["encoder", "--ingest", scanner_endpoint, "--ingest-mode", "pull", "--publish",
                       "tcp://127.0.0.1:*", "--delivery", "reliable", "--allow-unauthenticated", "--spool", str(tmp_path / "spool"),
                       "--spool-max-mb", "1", "--workers", "1", "--queue", "5"], tmp_path / "encoder.log")
    receiver = None
    try:
        endpoint = encoder.wait_for("ready", 60)["publish"]
        sent, blocked = 0, False
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                scanner.send_multipart(big_frame(sent), zmq.NOBLOCK)
                sent += 1
            except zmq.Again:
                time.sleep(0.5)
                try:
                    scanner.send_multipart(big_frame(sent), zmq.NOBLOCK)
                    sent += 1
                except zmq.Again:
                    blocked = True
                    break
        assert blocked and sent < 1000                  # pushed back, nothing dropped
        # Pushed back longer than a ZeroMQ heartbeat allows (5 s): 0.6's PULL link timed
        # out, and the 54-60 frames in it were lost (it showed under load, when the
        # receiver took that long to start).
        time.sleep(8)
        receiver = _receiver(tmp_path, endpoint)
        while sent < 400:
            scanner.send_multipart(big_frame(sent))       # blocks while full
            sent += 1
        lines = wait_delivered(tmp_path / "rx", sent, 120)
        assert [line["seq"] for line in lines] == list(range(sent))
        assert not encoder.stop()["drops"]
        assert "closed the link" not in (tmp_path / "encoder.log").read_text()
    finally:
        tear_down((encoder, receiver), [scanner], context)


def test_parts_and_envelopes_round_trip_and_reject_damage():
    parts = [b"a", b"", b"ccc", b"d" * 1000]
    assert unpack_parts(pack_parts(parts)) == parts
    for bad in (pack_parts(parts)[:-1], pack_parts(parts) + b"x", pack_parts([b"x"] * 5)):
        with pytest.raises(WireError):
            unpack_parts(bad)
    message = unpack_delivery(pack_delivery("rec", 7, 3, 0, parts))
    assert (message.kind, message.epoch, message.seq, message.parts) == ("rec", 7, 3, parts)
    hello = unpack_delivery(pack_delivery("hello", 7, NO_SEQ, 16 | (1024 << 32), name="rx-1.lab"))
    assert (hello.name, hello.extra & 0xFFFFFFFF, hello.extra >> 32) == ("rx-1.lab", 16, 1024)
    assert unpack_delivery(pack_delivery("hello", 7, NO_SEQ, 16)).name is None          # a 0.3 receiver's
    assert unpack_delivery(pack_delivery("gap", 7, 3, 5, reason="too_large")).reason == "too_large"
    for frames in ([b"x", b"rec", b"0" * 24], pack_delivery("rec", 1, 2)[:2] + [b"short"],
                   pack_delivery("ack", 1, 2) + [b"extra"], [pack_delivery("ack", 1, 2)[0], b"nope", b"0" * 24],
                   pack_delivery("hello", 1, 2) + [b"a name"], pack_delivery("hello", 1, 2) + [b"x" * 65],
                   pack_delivery("hello", 1, 2, name="rx") + [b"more"], pack_delivery("gap", 1, 2) + [b"\xff"]):
        with pytest.raises(WireError):
            unpack_delivery(frames)


# ------------------------------------------------------------------ the protocol against a model

class _Wire:
    """A socket stand-in: what one side sent, for the other to take."""

    def __init__(self):
        self.queue = []

    def send_multipart(self, frames, flags=0, copy=True):
        self.queue.append([bytes(f) for f in frames])


class DeliveryModel(RuleBasedStateMachine):
    """Send, deliver, acknowledge, lose messages in transit, kill and restart either
    side: every record stored is delivered exactly once, in order, and what is in
    flight never exceeds the credit."""

    CREDIT = 4
    names = None                            # CURVE's user id -> name (None: no CURVE)
    user_id = None                          # the receiver's, with CURVE

    def __init__(self):
        super().__init__()
        import tempfile
        self.folder = tempfile.mkdtemp()
        self.spool = Spool.open(self.folder)
        self.to_receiver, self.to_encoder = _Wire(), _Wire()
        self.route = b"rx"                  # the receiver's connection (its routing id)
        self.sender = self._sender()
        self.delivered = []                 # what reached the sinks (persisted by the receiver)
        self.in_hand = []                   # handed to the daemon, not yet stored (its workers have them)
        self.position = None                # the receiver's durable position
        self.stored = 0
        self._start_receiver()

    def _sender(self):
        return ReliableSender(self.to_receiver, self.spool, names=self.names)

    def _start_receiver(self):
        self.receiver = ReliableReceiver(self.to_encoder, self.spool.epoch if self.position is not None else None,
                                         self.position, credit=self.CREDIT, name="rx")
        self.receiver.hello()

    @rule(count=st.integers(1, 5))
    def store(self, count):
        for _ in range(count):
            self.spool.append(body(self.stored))
            self.stored += 1
        self.spool.commit()

    @rule()
    def encoder_turn(self):
        for frames in self.to_encoder.queue:
            self.sender.handle([self.route] + frames, self.user_id)
        self.to_encoder.queue.clear()
        self.sender.pump()
        peer = self.sender.peers.get("rx")
        assert peer is None or peer.next_seq - peer.acked - 1 <= self.CREDIT

    @rule(take=st.integers(1, 6))
    def receiver_turn(self, take):
        batch, self.to_receiver.queue = self.to_receiver.queue[:take], self.to_receiver.queue[take:]
        for frames in batch:
            if frames[0] != self.route:
                continue                                         # another peer's
            action = self.receiver.handle(frames[1:])            # the ROUTER's identity frame off
            if action is not None and action[0] == "rec":
                self.in_hand.append(action[1])

    @rule()
    def receiver_stores(self):
        """The daemon's workers finish what it has: durable, then acknowledged."""
        if self.receiver.epoch is not None and self.receiver.delivered >= 0:
            self.delivered += self.in_hand
            self.in_hand = []
            self.position = self.receiver.delivered
            self.receiver.completed(self.receiver.epoch, self.position)
            self.receiver.ack()

    @precondition(lambda self: self.to_receiver.queue)
    @rule(index=st.integers(0, 100))
    def lose_in_transit(self, index):
        self.to_receiver.queue.pop(index % len(self.to_receiver.queue))

    @rule()
    def partition(self):
        """Everything in transit, both ways, is lost."""
        self.to_receiver.queue.clear()
        self.to_encoder.queue.clear()

    @rule()
    def receiver_silent_for_a_while(self):
        self.receiver.heard_s -= 10
        self.receiver.tick()

    @rule()
    def kill_receiver(self):
        self.to_receiver.queue.clear()
        self.to_encoder.queue.clear()
        self.in_hand = []                   # never stored: the encoder must send them again
        self._start_receiver()

    @rule()
    def kill_encoder(self):
        self.spool.close()
        self.to_receiver.queue.clear()
        self.spool = Spool.open(self.folder)
        self.sender = self._sender()

    @invariant()
    def exactly_once_in_order(self):
        assert self.delivered == [unpack_parts(body(n)) for n in range(len(self.delivered))]

    @invariant()
    def the_spool_believes_only_the_receiver(self):
        """No seq is skipped, and the receiver is never taken to have what it has not."""
        assert self.spool.next_seq == self.stored
        assert self.spool.acks.get("rx", -1) <= (-1 if self.position is None else self.position)

    def teardown(self):
        # Let the protocol settle: everything stored arrives.
        for _ in range(4 * self.stored + 8):
            self.receiver_silent_for_a_while()
            self.encoder_turn()
            self.receiver_turn(1000)
            self.receiver_stores()
        assert len(self.delivered) == self.stored
        self.spool.close()


TestDeliveryModel = DeliveryModel.TestCase
TestDeliveryModel.settings = settings(max_examples=60, stateful_step_count=40, deadline=None)


class HostileDeliveryModel(DeliveryModel):
    """The same, with CURVE on and a hostile peer that may say anything: any kind, any
    seq (up to 2^64 - 1), any epoch, credit and limit, claiming any name, with an
    allowed key of its own or none, or bytes that are no message at all.  The real
    receiver still gets every record exactly once, in order, within its credit."""

    names = staticmethod({"K_rx": "rx", "K_evil": "evil"}.get)
    user_id = "K_rx"

    def _start_receiver(self):
        self.route = os.urandom(5)          # a restarted receiver is a new connection
        super()._start_receiver()

    @rule(kind=st.sampled_from(["hello", "ack", "rec", "gap", "start"]), same_epoch=st.booleans(),
          seq=st.one_of(st.integers(0, 8), st.just(NO_SEQ), st.integers(0, NO_SEQ)),
          extra=st.integers(0, NO_SEQ), name=st.sampled_from([None, "rx", "evil"]),
          key=st.sampled_from([None, "K_evil", "K_unknown"]), route=st.sampled_from([b"evil", b"rx"]))
    def hostile_says(self, kind, same_epoch, seq, extra, name, key, route):
        frames = pack_delivery(kind, self.spool.epoch if same_epoch else 12345, seq, extra, name=name)
        self.sender.handle([route] + frames, key)

    @rule(frames=st.lists(st.binary(max_size=40), max_size=8), key=st.sampled_from([None, "K_evil"]))
    def hostile_garbage(self, frames, key):
        self.sender.handle([b"evil"] + frames, key)


TestHostileDeliveryModel = HostileDeliveryModel.TestCase
TestHostileDeliveryModel.settings = settings(max_examples=150, stateful_step_count=40, deadline=None)


# ------------------------------------------------------------------ the daemons, killed

def _reliable_pair(tmp_path, scanner_endpoint):
    encoder = DaemonProcess(["encoder", "--ingest", scanner_endpoint, "--ingest-mode", "pull", "--publish",
                       "tcp://127.0.0.1:*", "--delivery", "reliable", "--allow-unauthenticated", "--spool", str(tmp_path / "spool"),
                       "--workers", "1", "--max-inflight", "64"], tmp_path / "encoder.log")
    endpoint = encoder.wait_for("ready", 60)["publish"]
    return encoder, endpoint


def _receiver(tmp_path, endpoint, log="receiver.log"):
    receiver = DaemonProcess(["receiver", "--connect", endpoint, "--delivery", "reliable", "--name", "rx1",
                        "--out", str(tmp_path / "rx"), "--credit", "16"], tmp_path / log)
    receiver.wait_for("ready", 60)
    return receiver


def test_a_killed_receiver_loses_nothing_and_gets_nothing_twice(tmp_path):
    context = zmq.Context()
    scanner = context.socket(zmq.PUSH)
    scanner.setsockopt(zmq.LINGER, 0)
    scanner_endpoint = f"tcp://127.0.0.1:{scanner.bind_to_random_port('tcp://127.0.0.1')}"
    encoder, endpoint = _reliable_pair(tmp_path, scanner_endpoint)
    receiver = _receiver(tmp_path, endpoint)
    try:
        total = 90
        for seq in range(total):
            scanner.send_multipart(frame_parts(seq))
            time.sleep(1 / 30)
            if seq == 30:
                receiver.process.send_signal(signal.SIGKILL)       # no goodbye, mid-stream
                receiver.process.wait(timeout=30)
            if seq == 60:
                receiver = _receiver(tmp_path, endpoint, "receiver2.log")
        lines = wait_delivered(tmp_path / "rx", total)
        assert [line["spool_seq"] for line in lines] == list(range(total))
        assert [line["seq"] for line in lines] == list(range(total)) and all(line["ok"] for line in lines)
        summary = encoder.stop()
        assert summary["records_out"] == total and summary["spool"]["acks"] == {"rx1": total - 1}
        # The restarted receiver is resent what it had not logged, in order: no record
        # arrives out of order, and the log above holds each one once.
        assert receiver.stop()["delivery"]["out_of_order"] == 0
    finally:
        tear_down((encoder, receiver), [scanner], context)


def test_a_killed_encoder_resumes_from_its_spool(tmp_path):
    context = zmq.Context()
    scanner = context.socket(zmq.PUSH)
    scanner.setsockopt(zmq.LINGER, 0)
    port = scanner.bind_to_random_port("tcp://127.0.0.1")
    scanner_endpoint = f"tcp://127.0.0.1:{port}"
    encoder, endpoint = _reliable_pair(tmp_path, scanner_endpoint)
    receiver = None
    try:
        for seq in range(20):                       # stored, nobody receiving yet
            scanner.send_multipart(frame_parts(seq))
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            spooled = sum(f.stat().st_size for f in (tmp_path / "spool").glob("*.seg"))
            if spooled > 20 * 1500:
                break
            time.sleep(0.1)
        time.sleep(0.5)
        os.kill(encoder.process.pid, signal.SIGKILL)
        encoder.process.wait(timeout=30)
        encoder, endpoint2 = _reliable_pair(tmp_path, scanner_endpoint)
        receiver = _receiver(tmp_path, endpoint2)
        for seq in range(20, 30):
            scanner.send_multipart(frame_parts(seq))
        lines = wait_delivered(tmp_path / "rx", 30)
        spool_seqs = [line["spool_seq"] for line in lines]
        assert spool_seqs == sorted(set(spool_seqs))            # in order, nothing twice
        assert [line["seq"] for line in lines if line["ok"]] == list(range(30))
    finally:
        tear_down((encoder, receiver), [scanner], context)


def test_hello_from_a_receiver_without_state_starts_at_the_oldest_record(tmp_path):
    spool = filled_spool(tmp_path, 3)
    spool.commit()
    wire = _Wire()
    sender = ReliableSender(wire, spool)
    sender.handle([b"new"] + pack_delivery("hello", 0, NO_SEQ, 2))
    sender.pump()
    sent = [unpack_delivery(frames[1:]) for frames in wire.queue]
    assert [(m.kind, m.seq) for m in sent] == [("start", 0), ("rec", 0), ("rec", 1)]     # credit 2


@pytest.mark.parametrize("claimed", [2 ** 64 - 2, 10 ** 9])
def test_a_hello_claiming_seqs_no_spool_could_have_lost_is_refused_and_changes_nothing(tmp_path, claimed):
    """The red team's overflow (2^64 - 2 crashed the encoder, on every restart) and skip
    (10^9 ahead told every other receiver that 10^9 seqs were lost)."""
    spool = filled_spool(tmp_path, 3)
    spool.commit()
    counted = []
    sender = ReliableSender(_Wire(), spool, lambda kind, reason, message=None, **fields: counted.append(reason))
    sender.handle([b"ghost"] + pack_delivery("hello", spool.epoch, claimed, 2))
    assert counted == ["bad_seq"] and spool.next_seq == 3 and spool.acks == {}
    ghost = sender.peers["ghost"]                     # started where the spool opened, told so
    assert (ghost.acked, ghost.next_seq, ghost.below) == (-1, 0, True)
    sender.handle([b"ghost"] + pack_delivery("ack", spool.epoch, claimed, 2))
    assert counted == ["bad_seq", "bad_seq"] and ghost.acked == -1 and spool.acks == {}
    wire = _Wire()
    sender.socket = wire
    sender.handle([b"r1"] + pack_delivery("hello", spool.epoch, NO_SEQ, 8))
    sender.pump()
    assert [unpack_delivery(frames[1:]).kind for frames in wire.queue if frames[0] == b"r1"] == [
        "start", "rec", "rec", "rec"]                                                                    # no gap


def _exchange(sender, receiver, wire_to_encoder, wire_to_receiver, route=b"rx1"):
    """Carry messages both ways until both are quiet; the receiver's events, in order,
    with each record it delivered as ("rec", its header frame)."""
    events = []
    while wire_to_encoder.queue or wire_to_receiver.queue:
        for frames in wire_to_encoder.queue:
            sender.handle([route] + frames)
        wire_to_encoder.queue.clear()
        sender.pump()
        incoming, wire_to_receiver.queue = wire_to_receiver.queue, []
        for frames in incoming:
            action = receiver.handle(frames[1:])
            if action is None:
                continue
            kind, body = action
            events.append((kind, bytes(body[2])) if kind == "rec" else (kind, body))
            receiver.completed(receiver.epoch, receiver.delivered)
            receiver.ack()
    return events


def test_a_spool_restored_from_an_older_copy_is_reported_and_loses_no_new_record(tmp_path):
    """0.5: a spool restored from a backup (same epoch, older seqs) reissued seqs the
    receiver had, and it took 10 of 15 new records for duplicates: lost silently."""
    import shutil
    spool = filled_spool(tmp_path / "spool", 5)
    spool.commit()
    spool.close()
    shutil.copytree(tmp_path / "spool", tmp_path / "backup")             # the backup, at seq 4
    spool = Spool.open(tmp_path / "spool")
    for n in range(5, 15):
        spool.append(body(n))
    spool.commit()
    to_encoder, to_receiver = _Wire(), _Wire()
    sender = ReliableSender(to_receiver, spool, lambda *args, **fields: None)
    receiver = ReliableReceiver(to_encoder, credit=64, name="rx1")
    receiver.hello()
    events = _exchange(sender, receiver, to_encoder, to_receiver)
    assert events == [("rec", b"h%d" % n) for n in range(15)]
    assert receiver.done == 14
    spool.close()
    shutil.rmtree(tmp_path / "spool")
    shutil.copytree(tmp_path / "backup", tmp_path / "spool")            # restored: the last ten are gone
    spool = Spool.open(tmp_path / "spool")
    assert spool.next_seq == 5
    new_records = [spool.append(body(100 + n)) for n in range(15)]
    spool.commit()
    counted = []
    sender = ReliableSender(to_receiver, spool, lambda kind, reason, message=None, **fields: counted.append(reason))
    receiver.hello()                                                     # as after an encoder restart
    events = _exchange(sender, receiver, to_encoder, to_receiver)
    assert counted == ["bad_seq"]
    assert events[0] == ("rollback", (5, 14))
    # Every new record, none taken for a duplicate of what the lost copy held at its seq.
    assert events[1:] == [("rec", b"h%d" % (100 + n)) for n in range(15)] and new_records == list(range(5, 20))
    assert receiver.counts["duplicates"] == 0 and receiver.done == 19 and spool.acks == {"rx1": 19}


def test_the_spool_metrics_say_what_is_stored_and_how_far_behind_each_receiver_is(tmp_path):
    from types import SimpleNamespace

    from prometheus_client import CollectorRegistry, generate_latest
    from prometheus_client.parser import text_string_to_metric_families

    from surfpatch.daemon.metrics import SpoolCollector
    spool = Spool.open(tmp_path / "spool")
    for seq in range(10):
        spool.append(b"record %d" % seq)
    spool.commit()
    spool.acknowledge("rx-a", 4)
    spool.acknowledge("rx-b", 9)
    registry = CollectorRegistry()
    registry.register(SpoolCollector(spool, SimpleNamespace(resent=3), clock=lambda: spool.segments[0].written_s + 2.5))
    samples = {(s.name, tuple(s.labels.items())): s.value
               for family in text_string_to_metric_families(generate_latest(registry).decode()) for s in family.samples}
    spool.close()
    assert samples[("surfpatch_encoder_spool_entries", ())] == 10
    assert samples[("surfpatch_encoder_spool_bytes", ())] > 10 * len(b"record 0")
    assert samples[("surfpatch_encoder_receiver_lag_records", (("receiver", "rx-a"),))] == 5
    assert samples[("surfpatch_encoder_receiver_lag_records", (("receiver", "rx-b"),))] == 0
    assert samples[("surfpatch_encoder_spool_unacked_age_seconds", ())] == 2.5
    assert samples[("surfpatch_encoder_resent_total", ())] == 3
    assert samples[("surfpatch_encoder_spool_evicted_total", ())] == 0


def test_a_spool_with_no_descriptor_left_stores_rolls_over_sends_and_trims(tmp_path):
    """0.5's encoder exited when an idle TCP flood took every descriptor (its spool opened
    a file for every record it sent); 0.6 counted spool_failed and sent nothing until the
    flood ended.  The spool now holds what that work needs ahead of need."""
    import resource
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    entry_bytes = 28 + len(body(0))                  # magic, size, crc32c, epoch, seq, body
    spool = Spool.open(tmp_path / "spool", max_bytes=8 * 3 * entry_bytes)         # a segment of 3 entries
    spool.append(body(0))                            # the first segment (the encoder's first frame)
    taken = []
    resource.setrlimit(resource.RLIMIT_NOFILE, (len(os.listdir("/proc/self/fd")) + 8, hard))
    try:
        while True:                                  # every descriptor the process may have, taken
            try:
                taken.append(os.open(os.devnull, os.O_RDONLY))
            except OSError:
                break
        seqs = [spool.append(body(n)) for n in range(1, 9)]             # rollovers at seqs 3 and 6
        assert spool.commit() == 3 and seqs == list(range(1, 9)) and len(spool.segments) == 3
        assert [spool.read(seq) for seq in range(6, 9)] == [body(n) for n in range(6, 9)]
        with pytest.raises(SpoolError, match="Too many open files: record 1 not read now"):
            spool.read(1)                                                # an old segment: a reader is one more
        spool.acknowledge("rx1", 5)
        assert spool.trim() == 2                                         # the folder fsynced: no descriptor
        os.close(taken.pop())
        assert spool.read(7) == body(7)
    finally:
        for fd in taken:
            os.close(fd)
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
    spool.close()
    again = Spool.open(tmp_path / "spool")
    assert again.next_stored(0) == 6 and [again.read(seq) for seq in (6, 7, 8)] == [body(n) for n in (6, 7, 8)]



def test_a_hello_with_nowhere_to_go_is_counted_not_waited_for():
    """A DEALER whose connection is refused (an unknown CURVE key) has no pipe: a
    blocking hello hung the receiver before READY, under load."""
    from surfpatch.daemon.delivery import ReliableReceiver
    context = zmq.Context()
    dealer = context.socket(zmq.DEALER)
    dealer.setsockopt(zmq.IMMEDIATE, 1)                # no pipe until a connection is made: as when it is refused
    dealer.setsockopt(zmq.LINGER, 0)
    dealer.connect(f"tcp://127.0.0.1:{free_port()}")
    try:
        link = ReliableReceiver(dealer, name="rx1")
        started = time.monotonic()
        link.hello()
        link.ack()
        assert time.monotonic() - started < 1.0 and link.counts["unsent"] == 2 and link.counts["hellos"] == 1
    finally:
        dealer.close()
        context.destroy(linger=0)
