"""Hostile peers and poison records (issue 19): each attack of the red team's run, over
real sockets, against running daemons.  No one message may stop, blind or mislead a
daemon: it is counted, logged, and the stream goes on."""

import errno
import json
import shutil
import socket
import time
import tracemalloc

import numpy as np
import pytest
import zmq

from support import delivered, frame_parts, free_port, synthetic_frame, tear_down, wait_delivered, wait_metric
from surfpatch.codec import Grid, output_rows, profile_codec
from surfpatch.daemon.checkpoint import Checkpoint, Quarantine
from surfpatch.daemon.encoding import encode_frame
from surfpatch.daemon.process import DaemonProcess
from surfpatch.daemon.receiver import reconstruct
from surfpatch.daemon.wire import NO_SEQ, WireError, pack_delivery, pack_frame, unpack, unpack_parts

COMPACT = profile_codec("compact", max_error_mm=1.0).get_config()


def _scanner(context, kind):
    sock = context.socket(kind)
    sock.setsockopt(zmq.LINGER, 0)
    return sock, f"tcp://127.0.0.1:{sock.bind_to_random_port('tcp://127.0.0.1')}"


def _wait_subscribed(scanner, timeout_s=20):
    """Until the XPUB scanner sees a subscription (an unsubscription may come first)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if scanner.poll(100) and scanner.recv()[:1] == b"\x01":
            return
    raise AssertionError("the encoder never subscribed")


@pytest.mark.parametrize("mode", ["sub", "pull"])
def test_an_oversized_frame_drops_the_link_which_is_counted_and_connected_again(tmp_path, mode):
    """libzmq ends a link on a frame over MAXMSGSIZE and never reconnects it: 25 good
    frames after one oversized frame were lost, with nothing counted; with PULL the
    scanner's PUSH blocked for ever."""
    context = zmq.Context()
    scanner, endpoint = _scanner(context, zmq.XPUB if mode == "sub" else zmq.PUSH)
    port = free_port()
    encoder = DaemonProcess(["encoder", "--ingest", endpoint, "--ingest-mode", mode, "--publish", "tcp://127.0.0.1:*",
                             "--max-message-mb", "1", "--max-inflight", "1000", "--metrics-port", str(port)],
                            tmp_path / "encoder.log")
    try:
        encoder.wait_for("ready", 60)
        if mode == "sub":
            _wait_subscribed(scanner)
        scanner.send_multipart(frame_parts(0))
        oversized = np.full((1024, 1024), 1000, np.uint16)                   # 2 MiB against 1 MiB
        scanner.send_multipart(pack_frame(oversized, sensor="cam0", seq=1, capture_ns=1))
        if mode == "sub":
            _wait_subscribed(scanner)                                        # it came back
        else:
            time.sleep(2)
        for seq in range(2, 27):
            scanner.send_multipart(frame_parts(seq), flags=zmq.NOBLOCK if mode == "sub" else 0)
        wait_metric(port, 'surfpatch_encoder_records_published_total{sensor="cam0"}', 26)
        summary = encoder.stop()
        assert summary["errors"] == {"link_dropped": 1}
        assert summary["frames_in"] == 26 and summary["records_out"] == 26       # the 25 after it, and the first
        assert "dropped the link" in (tmp_path / "encoder.log").read_text()
    finally:
        tear_down([encoder], [scanner], context)


def _noise_frame(seq, shape=(1024, 1024)):
    """A frame no codec shrinks much: a 1024 x 1024 one is a 2.4 MB compact record."""
    noise = np.random.default_rng(seq).integers(1, 60000, shape).astype(np.uint16)
    return pack_frame(noise, sensor="cam0", seq=seq, capture_ns=time.time_ns())


def _reliable_encoder(tmp_path, scanner_endpoint, *extra, port="*"):
    encoder = DaemonProcess(["encoder", "--ingest", scanner_endpoint, "--ingest-mode", "pull", "--publish",
                             f"tcp://127.0.0.1:{port}", "--delivery", "reliable", "--allow-unauthenticated",
                             "--spool", str(tmp_path / "spool"), "--workers", "1", *extra], tmp_path / "encoder.log")
    return encoder, encoder.wait_for("ready", 60)["publish"]


def _reliable_receiver(tmp_path, endpoint, *extra, log="receiver.log"):
    receiver = DaemonProcess(["receiver", "--connect", endpoint, "--delivery", "reliable", "--name", "rx1",
                              "--out", str(tmp_path / "rx"), "--credit", "16", *extra], tmp_path / log)
    receiver.wait_for("ready", 60)
    return receiver


def test_a_record_no_sink_can_store_is_quarantined_and_the_reliable_stream_moves_on(tmp_path):
    """A PNG holds 1..65535 mm: the red team's receiver exited 2 on a record of negative
    depths, and its restart was resent the same record: a crash loop."""
    context = zmq.Context()
    scanner, scanner_endpoint = _scanner(context, zmq.PUSH)
    encoder, endpoint = _reliable_encoder(tmp_path, scanner_endpoint)
    receiver = _reliable_receiver(tmp_path, endpoint, "--save", "png")
    try:
        negative = synthetic_frame(0).astype(np.float32) - 1500.0          # -800 .. -100 mm
        scanner.send_multipart(pack_frame(negative, sensor="cam0", seq=0, capture_ns=time.time_ns()))
        for seq in range(1, 10):
            scanner.send_multipart(frame_parts(seq))
        lines = wait_delivered(tmp_path / "rx", 10)
        assert [line["seq"] for line in lines] == list(range(10))
        first = receiver.stop()
        assert first["errors"] == {"save_failed": 1} and first["quarantined"] == 1
        kept = sorted((tmp_path / "rx" / "quarantine").iterdir())
        assert [p.suffix for p in kept] == [".json", ".msg"]
        why = json.loads(kept[0].read_text())
        assert why["reason"] == "save_failed" and why["seq"] == 0 and "--save png" in why["error"]
        assert unpack(unpack_parts(kept[1].read_bytes())).seq == 0         # the record itself, to look at
        receiver = _reliable_receiver(tmp_path, endpoint, "--save", "png", log="receiver2.log")
        time.sleep(2)
        assert len(delivered(tmp_path / "rx")) == 10                       # acknowledged: not sent again
        assert receiver.stop()["records"] == 0
    finally:
        tear_down((encoder, receiver), [scanner], context)


def test_a_record_over_a_receivers_limit_is_a_gap_for_it_and_the_stream_goes_on(tmp_path):
    """A record over the receiver's --max-message-mb made libzmq drop the DEALER's link,
    and nothing more was delivered.  The hello says the limit; the encoder sends a gap."""
    context = zmq.Context()
    scanner, scanner_endpoint = _scanner(context, zmq.PUSH)
    encoder, endpoint = _reliable_encoder(tmp_path, scanner_endpoint)
    receiver = _reliable_receiver(tmp_path, endpoint, "--max-message-mb", "1")
    try:
        for seq in range(6):
            scanner.send_multipart(_noise_frame(seq) if seq == 2 else frame_parts(seq))
        lines = wait_delivered(tmp_path / "rx", 6)
        assert [line["spool_seq"] for line in lines] == list(range(6))
        assert [line["ok"] for line in lines] == [True, True, False, True, True, True]
        assert "over this receiver's --max-message-mb" in lines[2]["error"]
        assert receiver.stop()["errors"] == {}
        assert encoder.stop()["drops"] == {"too_large": 1}
    finally:
        tear_down((encoder, receiver), [scanner], context)


def test_a_record_over_max_record_mb_is_refused_by_the_encoder_and_no_receiver_is_cut_off(tmp_path):
    """A 37.6 MiB record of a noise frame went out to receivers that take 32 MiB: every
    live receiver's link was cut, with 0 errors anywhere."""
    context = zmq.Context()
    scanner, scanner_endpoint = _scanner(context, zmq.XPUB)
    encoder = DaemonProcess(["encoder", "--ingest", scanner_endpoint, "--publish", "tcp://127.0.0.1:*",
                             "--max-record-mb", "1", "--wait-subscribers", "1"], tmp_path / "encoder.log")
    receiver = None
    try:
        endpoint = encoder.wait_for("ready", 60)["publish"]
        receiver = DaemonProcess(["receiver", "--connect", endpoint, "--out", str(tmp_path / "rx"),
                                  "--max-message-mb", "1"], tmp_path / "receiver.log")
        receiver.wait_for("ready", 60)
        encoder.wait_for("ingesting", 30)
        _wait_subscribed(scanner)
        for seq in range(6):
            scanner.send_multipart(_noise_frame(seq) if seq == 2 else frame_parts(seq))
        lines = wait_delivered(tmp_path / "rx", 5)
        assert [line["seq"] for line in lines] == [0, 1, 3, 4, 5]
        assert encoder.stop()["errors"] == {"record_too_large": 1}
        assert receiver.stop()["errors"] == {}
    finally:
        tear_down((encoder, receiver), [scanner], context)


def _hostile(context, endpoint):
    peer = context.socket(zmq.DEALER)
    peer.setsockopt(zmq.LINGER, 0)
    peer.connect(endpoint)
    return peer


def test_ghosts_skippers_and_hijackers_change_nothing_for_a_real_receiver(tmp_path):
    """pin: a ghost acked one seq and left, and the spool was never trimmed again; skip:
    a hello 10^9 ahead told rx1 that 10^9 seqs were lost; overflow: 2^64 - 2 crashed the
    encoder; hijack: a peer claiming rx1 took its stream and acked what rx1 never got."""
    context = zmq.Context()
    scanner, scanner_endpoint = _scanner(context, zmq.PUSH)
    encoder, endpoint = _reliable_encoder(tmp_path, scanner_endpoint, "--receiver-ttl-s", "2",
                                          "--spool-max-mb", "8")
    receiver = _reliable_receiver(tmp_path, endpoint)
    peers = []
    try:
        for seq in range(10):
            scanner.send_multipart(frame_parts(seq))
        wait_delivered(tmp_path / "rx", 10)
        epoch = int((tmp_path / "spool" / "epoch").read_text(), 16)
        ghost = _hostile(context, endpoint)
        ghost.send_multipart(pack_delivery("hello", 0, NO_SEQ, 1, name="ghost"))
        ghost.send_multipart(pack_delivery("ack", epoch, 0, 1))
        for claimed in (10 ** 9, 2 ** 64 - 2):
            skipper = _hostile(context, endpoint)
            skipper.send_multipart(pack_delivery("hello", epoch, claimed, 1, name="skipper"))
            peers.append(skipper)
        hijacker = _hostile(context, endpoint)
        hijacker.send_multipart(pack_delivery("hello", epoch, 9, 64, name="rx1"))
        hijacker.send_multipart(pack_delivery("ack", epoch, 9, 64))
        peers += [ghost, hijacker]
        time.sleep(1)
        ghost.close()
        for seq in range(10, 40):
            scanner.send_multipart(frame_parts(seq))
            time.sleep(0.1)
        lines = wait_delivered(tmp_path / "rx", 40)
        assert [line["spool_seq"] for line in lines] == list(range(40)) and all(line["ok"] for line in lines)
        assert hijacker.poll(0) == 0                                   # it was sent nothing of rx1's
        summary = encoder.stop()
        # The first skipper is refused its seq and started where the spool opened; the
        # second, claiming the same name within live_s, is refused as that name's.
        assert summary["errors"] == {"bad_seq": 1, "identity_in_use": 2, "bad_identity": 1}
        assert set(summary["spool"]["acks"]) == {"rx1"}                 # the ghost expired
        assert summary["spool"]["acks"]["rx1"] == 39
        assert receiver.stop()["delivery"]["gap_seqs"] == 0
    finally:
        tear_down((encoder, receiver), peers + [scanner], context)



def test_a_lost_spool_is_reported_to_the_receiver_as_an_epoch_change(tmp_path):
    """After the spool was lost, the new spool's epoch was adopted without a word, and
    176 records rx1 never received were abandoned."""
    context = zmq.Context()
    scanner, scanner_endpoint = _scanner(context, zmq.PUSH)
    port = free_port()
    encoder, endpoint = _reliable_encoder(tmp_path, scanner_endpoint, port=port)
    receiver = _reliable_receiver(tmp_path, endpoint)
    try:
        for seq in range(5):
            scanner.send_multipart(frame_parts(seq))
        wait_delivered(tmp_path / "rx", 5)
        encoder.stop()
        shutil.rmtree(tmp_path / "spool")
        encoder, _ = _reliable_encoder(tmp_path, scanner_endpoint, port=port)
        for seq in range(5, 8):
            scanner.send_multipart(frame_parts(seq))
        lines = wait_delivered(tmp_path / "rx", 9)
        assert lines[5]["ok"] is False and lines[5]["error"].startswith("epoch: the encoder's spool")
        assert "records after seq 4 not delivered are lost" in lines[5]["error"]
        assert [line["seq"] for line in lines[6:]] == [5, 6, 7]
        assert "has a new spool" in (tmp_path / "receiver.log").read_text()
        assert receiver.stop()["delivery"]["epoch_changes"] == 1
    finally:
        tear_down((encoder, receiver), [scanner], context)


# ------------------------------------------------------------------ in process

def test_the_checkpoint_is_read_in_constant_time_and_cuts_what_was_never_acknowledged(tmp_path):
    """A receiver read its whole frames.jsonl at every start: a day at 30 fps took 31 s
    and 1.44 GB.  The checkpoint is what it reads; the log is only cut back."""
    log = tmp_path / "frames.jsonl"
    acknowledged = b'{"seq": 1}\n' * 3
    log.write_bytes(acknowledged + b'{"seq": 4}\n{"seq": 5, "tor')    # after the checkpoint, and torn
    (tmp_path / "position.json").write_text(json.dumps(
        {"version": 1, "log_bytes": len(acknowledged), "positions": {"tcp://e:1": [7, 41]}}))
    checkpoint = Checkpoint.open(tmp_path)
    assert checkpoint.positions == {"tcp://e:1": (7, 41)} and log.read_bytes() == acknowledged
    with open(log, "a") as f:
        f.write('{"seq": 6}\n')
        f.flush()
        checkpoint.save({"tcp://e:1": (7, 42)}, f)
    assert Checkpoint.open(tmp_path).positions == {"tcp://e:1": (7, 42)}
    assert Checkpoint.open(tmp_path).log_bytes == log.stat().st_size


def test_a_live_receiver_keeps_its_log_whatever_an_old_checkpoint_says(tmp_path):
    (tmp_path / "frames.jsonl").write_text('{"seq": 1}\n{"seq": 2}\n{"tor')
    (tmp_path / "position.json").write_text(json.dumps({"version": 1, "log_bytes": 0, "positions": {}}))
    assert Checkpoint.open(tmp_path, reliable=False).positions == {}
    assert (tmp_path / "frames.jsonl").read_text() == '{"seq": 1}\n{"seq": 2}\n'


def test_a_log_from_before_the_checkpoint_gives_the_position_once(tmp_path):
    lines = [{"endpoint": "tcp://e:1", "epoch": 7, "spool_seq": n, "ok": True} for n in range(5)]
    (tmp_path / "frames.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines) + '{"torn')
    assert Checkpoint.open(tmp_path).positions == {"tcp://e:1": (7, 4)}
    assert (tmp_path / "frames.jsonl").read_text().endswith("}\n")


@pytest.mark.parametrize("text", ["{nope", '{"version": 1, "log_bytes": 0, "positions": {"tcp://e:1": [7, Infinity]}}',
                                  '{"version": 1, "log_bytes": 1e400, "positions": {}}',
                                  '{"version": 1, "log_bytes": 0, "positions": {"tcp://e:1": [7, 18446744073709551616]}}',
                                  '{"version": 1, "log_bytes": 0, "positions": {"tcp://e:1": [-1, 3]}}', "[]"])
def test_a_damaged_checkpoint_is_moved_aside_reported_and_the_log_gives_the_position(tmp_path, text):
    """0.5: one line and exit 2 (a crash loop under systemd), or an internal error for
    numbers no position can be."""
    lines = [{"endpoint": "tcp://e:1", "epoch": 7, "spool_seq": n, "ok": True} for n in range(3)]
    (tmp_path / "frames.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))
    (tmp_path / "position.json").write_text(text)
    reported = []
    checkpoint = Checkpoint.open(tmp_path, report=reported.append)
    assert checkpoint.positions == {"tcp://e:1": (7, 2)}
    assert len(reported) == 1 and "position.json: not a surfpatch checkpoint" in reported[0]
    assert (tmp_path / "position.json.bad").read_text() == text and not (tmp_path / "position.json").exists()


def test_the_quarantine_keeps_the_newest_within_its_bound(tmp_path):
    probe = Quarantine(tmp_path / "probe", 1 << 30)
    probe.keep([b"record.cam0", b"x", b"h", b"p" * 1000], "bad_record", "why", 1, "cam0", 0)
    bound = 2 * probe.bytes + probe.bytes // 2          # two records' files, in their blocks
    quarantine = Quarantine(tmp_path / "q", bound)
    for seq in range(5):
        quarantine.keep([b"record.cam0", b"x", b"h", b"p" * 1000], "bad_record", "why", 10 + seq, "cam0", seq)
    kept = sorted(p.name for p in (tmp_path / "q").glob("*.msg"))
    assert kept == [f"{10 + seq:020d}_cam0_{seq}_bad_record.msg" for seq in (3, 4)] and quarantine.evicted == 3
    assert Quarantine(tmp_path / "q", bound).bytes == quarantine.bytes


def test_a_record_over_the_sample_budget_costs_nothing_to_refuse(tmp_path):
    """A legitimate 228-byte record of a flat 4096 x 4096 wall, at the example's
    --densify 3, took a receiver past 6 GB in 50 s."""
    wall = np.full((4096, 4096), 1000, np.uint16)
    record, _ = encode_frame(pack_frame(wall, sensor="cam0", seq=0, capture_ns=1), COMPACT)
    assert len(record[3]) < 400
    tracemalloc.start()
    started = time.perf_counter()
    with pytest.raises(WireError, match="over_budget|--max-samples") as refused:
        reconstruct(record, densify_m=3, max_samples=1 << 24)
    elapsed_s = time.perf_counter() - started
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert refused.value.reason == "over_budget" and elapsed_s < 0.5 and peak < 1 << 20


@pytest.mark.parametrize("method", ["laplace", "cubic"])
def test_a_record_within_the_budget_costs_at_most_what_the_readme_says(method):
    """The README's bound: decode and densify of a record within --max-samples N peak at
    40 bytes a sample (the float64 output, its mask, and one strip's work)."""
    rows, cols, m = 512, 2048, 3                     # 2045 x 2048 = 4.2 M output samples
    z = (1000 + 50 * np.sin(np.arange(cols) / 40.0)[None, :] + np.arange(rows)[:, None]).astype(np.uint16)
    record, _ = encode_frame(pack_frame(z, sensor="cam0", seq=0, capture_ns=1), COMPACT)
    budget = output_rows(rows, m) * cols
    tracemalloc.start()
    _, grid = reconstruct(record, densify_m=m, method=method, max_samples=budget)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert grid.shape == (output_rows(rows, m), cols)
    assert peak <= 40 * budget, f"{peak / budget:.1f} bytes a sample"


def test_metrics_answer_on_one_thread_while_hundreds_of_clients_sit_idle():
    """prometheus_client's server started a thread per connection (the units allow 256
    tasks), and about 1,000 idle connections took /metrics down."""
    import threading
    import urllib.request

    from prometheus_client import CollectorRegistry, Counter
    from prometheus_client.parser import text_string_to_metric_families

    from surfpatch.daemon.metrics import MetricsServer
    registry = CollectorRegistry()
    Counter("surfpatch_test_things", "things", registry=registry).inc(3)
    threads_before = threading.active_count()
    server = MetricsServer(registry, "127.0.0.1", 0, timeout_s=30, max_connections=64)
    idle = []
    try:
        for _ in range(300):
            idle.append(socket.create_connection(("127.0.0.1", server.port)))
            idle[-1].sendall(b"GET /metrics HTTP/1.1\r\n")               # and never the end of it
        started = time.monotonic()
        text = urllib.request.urlopen(f"http://127.0.0.1:{server.port}/metrics", timeout=5).read().decode()
        assert time.monotonic() - started < 2
        values = {s.name: s.value for f in text_string_to_metric_families(text) for s in f.samples}
        assert values["surfpatch_test_things_total"] == 3
        assert threading.active_count() == threads_before + 1 and len(server.clients) <= 64
        for path, status in (("/nothing", 404),):
            with pytest.raises(urllib.error.HTTPError) as answer:
                urllib.request.urlopen(f"http://127.0.0.1:{server.port}{path}", timeout=5)
            assert answer.value.code == status
    finally:
        for sock in idle:
            sock.close()
        server.shutdown()


def test_no_change_to_a_compact_header_decodes_silently():
    """The red team's 5,028 mutants that moved or rotated a patch in silence: every
    word of the header line (origin and pose included) is under its CRC, and a word
    after crc32= is refused."""
    from support import golden_grid
    from surfpatch.codec import RecordError
    codec = profile_codec("compact", max_error_mm=0.05)
    pose = np.eye(4)
    pose[:3, 3] = (10.0, -20.0, 300.0)
    text = codec.encode(Grid(golden_grid(), 1.0, 1.0, origin_mm=(1.5, -2.0), pose=pose))
    header, rest = text.split("\n", 1)
    assert "origin=" in header and "pose=" in header
    decode = codec.decode
    decode(text)
    rng = np.random.default_rng(0)
    alphabet = "0123456789abcdef.,=-+xe ABZ"
    mutants = silent = 0
    for position in range(len(header)):
        for ch in rng.choice(list(alphabet), 3, replace=False):
            mutant = header[:position] + ch + header[position + 1:]
            if mutant == header:
                continue
            mutants += 1
            try:
                decode(mutant + "\n" + rest)
                silent += 1
            except RecordError:
                pass
    appended = header + " origin=9,9"
    with pytest.raises(RecordError):
        decode(appended + "\n" + rest)
    assert mutants > 300 and silent == 0


class _FailingFile:
    """A spool segment file whose writes (or fsyncs) fail like a full disk."""

    def __init__(self, inner, fail_write):
        self.inner, self.fail_write = inner, fail_write
        self.name = inner.name

    def write(self, data):
        if self.fail_write:
            self.inner.write(data[:7])                    # part of an entry, then the error
            raise OSError(errno.ENOSPC, "No space left on device")
        return self.inner.write(data)

    def flush(self):
        self.inner.flush()

    def fileno(self):
        if not self.fail_write:
            raise OSError(errno.EIO, "Input/output error")
        return self.inner.fileno()

    def close(self):
        self.inner.close()


def test_spool_errors_while_running_name_the_path_and_lose_only_what_they_say(tmp_path):
    """"I/O: Operation not permitted" named no path, and a write error ended the encoder."""
    from surfpatch.daemon.spool import Spool, SpoolError
    spool = Spool.open(tmp_path / "spool")
    spool.append(b"zero")
    spool.commit()
    spool._file = _FailingFile(spool._file, fail_write=True)
    with pytest.raises(SpoolError, match=r"spool .*\.seg: No space left on device: record not stored"):
        spool.append(b"lost")
    assert spool.next_seq == 1                                  # its seq was not used
    spool.append(b"one")
    spool._file = _FailingFile(spool._file, fail_write=False)   # written, then the fsync fails
    with pytest.raises(SpoolError, match=r"Input/output error: 1 records not stored \(sent as a gap\)"):
        spool.commit()
    spool.append(b"two")
    spool.commit()
    assert [spool.read(seq) for seq in range(3)] == [b"zero", None, b"two"]
    spool.close()
    reopened = Spool.open(tmp_path / "spool")
    assert reopened.read(0) == b"zero" and reopened.read(2) == b"two" and reopened.next_seq == 3


def test_idle_connections_that_never_greet_are_closed_after_five_seconds(tmp_path):
    """About 1,000 idle TCP connections exhausted the descriptors (the units now allow
    65536); libzmq held each for 30 s.  The daemons close them after 5 s."""
    context = zmq.Context()
    scanner, scanner_endpoint = _scanner(context, zmq.XPUB)
    encoder = DaemonProcess(["encoder", "--ingest", scanner_endpoint, "--publish", "tcp://127.0.0.1:*"],
                            tmp_path / "encoder.log")
    idle = []
    try:
        host, port = encoder.wait_for("ready", 60)["publish"].rsplit("/", 1)[1].split(":")
        idle = [socket.create_connection((host, int(port))) for _ in range(200)]
        time.sleep(7)
        assert sum(1 for sock in idle if _closed_by_peer(sock)) == 200
        assert encoder.stop()["records_out"] == 0 and encoder.process.returncode == 0
    finally:
        for sock in idle:
            sock.close()
        tear_down([encoder], [scanner], context)


def _closed_by_peer(sock):
    """Whether the server closed ``sock`` (after its greeting, which is read away)."""
    sock.settimeout(0.5)
    try:
        while True:
            if not sock.recv(65536):
                return True
    except ConnectionResetError:
        return True
    except socket.timeout:
        return False


def test_records_in_flight_are_bounded_in_total_and_expired_receivers_are_released(tmp_path):
    """Each new receiver name queued up to 1024 records in the encoder: twenty names took
    it from 73 to 229 MB, never released."""
    from surfpatch.daemon.delivery import ReliableSender
    from surfpatch.daemon.spool import Spool
    from surfpatch.daemon.wire import pack_parts, unpack_delivery
    spool = Spool.open(tmp_path / "spool")
    for n in range(3000):
        spool.append(pack_parts([b"record.cam0", b"surfpatch/1", b"h", b"p%d" % n]))
    spool.commit()
    now = [0.0]
    sent = []

    class Wire:
        def send_multipart(self, frames, flags=0, copy=True):
            sent.append(unpack_delivery([bytes(f) for f in frames[1:]]).kind)

    sender = ReliableSender(Wire(), spool, max_unacked=1000, ttl_s=60, declared=["keeper"], clock=lambda: now[0])
    for index in range(20):
        sender.handle([b"route%d" % index] + pack_delivery("hello", 0, NO_SEQ, 1024, name=f"name{index}"))
    while sender.pump():
        pass
    assert sent.count("rec") == 20 * (1000 // 20)                  # an equal share of 1000, not 20 x 1024
    now[0] = 61.0
    assert sorted(sender.expire()) == sorted(f"name{index}" for index in range(20))
    assert sender.peers == {} and set(spool.acks) == {"keeper"}     # the declared one is kept for


def test_a_receiver_restarted_at_once_is_not_taken_for_a_hijacker(tmp_path):
    """Without CURVE a second connection claiming a live receiver is refused; a
    receiver that was killed and started again at once is no second connection: its
    old one has closed, which the ROUTER (ROUTER_MANDATORY) tells the encoder."""
    context = zmq.Context()
    scanner, scanner_endpoint = _scanner(context, zmq.PUSH)
    encoder, endpoint = _reliable_encoder(tmp_path, scanner_endpoint)
    receiver = _reliable_receiver(tmp_path, endpoint)
    try:
        for seq in range(5):
            scanner.send_multipart(frame_parts(seq))
        wait_delivered(tmp_path / "rx", 5)
        receiver.process.kill()
        receiver.process.wait(timeout=30)
        receiver = _reliable_receiver(tmp_path, endpoint, log="receiver2.log")
        for seq in range(5, 10):
            scanner.send_multipart(frame_parts(seq))
        lines = wait_delivered(tmp_path / "rx", 10)
        assert [line["spool_seq"] for line in lines] == list(range(10))
        # No identity_in_use.  Whether the encoder first saw the old connection close (a
        # send refused) or the new hello is a matter of timing: either admits it.
        assert encoder.stop()["errors"] == {}
    finally:
        tear_down((encoder, receiver), [scanner], context)


def test_the_largest_frame_the_ingest_takes_makes_a_record_every_default_receiver_takes():
    """The defaults agree end to end: a frame at the encoder's --max-samples, of noise,
    lossless (the worst case for size), is a compact record under the encoder's
    --max-record-mb and the receiver's --max-message-mb."""
    from surfpatch.daemon import config as cfg
    encoder = cfg.resolve(cfg.ENCODER_SETTINGS, {}, environ={})
    receiver = cfg.resolve(cfg.RECEIVER_SETTINGS, {}, environ={})
    rows = 4096
    cols = encoder["max-samples"] // rows
    noise = np.random.default_rng(0).integers(1, 65536, (rows, cols)).astype(np.uint16)
    frame = pack_frame(noise, sensor="cam0", seq=0, capture_ns=1)
    assert len(frame[3]) <= encoder["max-message-mb"] << 20
    record, _ = encode_frame(frame, profile_codec("compact", max_error_mm=0.0).get_config())
    limit = min(encoder["max-record-mb"], receiver["max-message-mb"]) << 20
    assert len(record[3]) <= 21 << 20 <= limit                          # the README's 21 MiB
