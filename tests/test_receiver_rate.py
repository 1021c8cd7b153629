"""The receiver at the camera's rate: its worker pool, overload by policy (live drops
the oldest, counted; reliable drops nothing), no abort inside libzmq when it falls
behind, and a demo that stops when a daemon dies.  Real sockets; counts, not times."""

import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zmq

from support import REPO, delivered, wait_delivered
from surfpatch.codec import CompactCodec
from surfpatch.daemon.encoding import encode_frame
from surfpatch.daemon.pipeline import Pipeline
from surfpatch.daemon.process import DaemonProcess
from surfpatch.daemon.wire import pack_frame, pack_record, unpack

CONFIG = CompactCodec(1.0).get_config()
CAMERA = dict(fx=300.0, fy=300.0, cx=159.5, cy=119.5, width=320, height=240)
VGA = dict(fx=525.0, fy=525.0, cx=319.5, cy=239.5, width=640, height=480)


# ------------------------------------------------------------------ the pool alone

def test_results_come_back_in_submission_order_whatever_finishes_first():
    pipeline = Pipeline(3)
    try:
        for index in range(12):
            # Later ones finish first: the slowest is submitted first.
            pipeline.submit(index, lambda ready, i=index: (time.sleep((12 - i) * 0.005), i)[1])
        out, deadline = [], time.monotonic() + 30
        while len(out) < 12 and time.monotonic() < deadline:
            out += [(item, result) for item, result, error in pipeline.released()]
            time.sleep(0.01)
        assert out == [(index, index) for index in range(12)]
    finally:
        pipeline.close()


def test_a_stream_runs_its_ordered_part_one_record_at_a_time_in_order():
    """Records of one stream decode one after the other (the decoder keeps the previous
    frame); what follows ``ready()`` may overlap, and other streams never wait."""
    pipeline = Pipeline(4)
    log, lock = [], threading.Lock()
    busy = {"a": 0}

    def work(key, index):
        def run(ready):
            with lock:
                busy[key] = busy.get(key, 0) + 1
                assert busy[key] == 1, "two records of one stream decoding at once"
                log.append((key, index))
            time.sleep(0.003)
            with lock:
                busy[key] -= 1
            ready()
            time.sleep(0.01)                     # "densify": overlaps the next decode
            return index
        return run
    try:
        for index in range(20):
            pipeline.submit(("a", index), work("a", index), stream="a")
            pipeline.submit(("b", index), work("b", index), stream="b")
        released, deadline = [], time.monotonic() + 30
        while len(released) < 40 and time.monotonic() < deadline:
            released += [(item, error) for item, _, error in pipeline.released()]
            time.sleep(0.01)
        assert [error for _, error in released] == [None] * 40
        assert [index for key, index in log if key == "a"] == list(range(20))
        assert [index for key, index in log if key == "b"] == list(range(20))
    finally:
        pipeline.close()


def test_a_failing_task_is_that_tasks_and_releases_its_stream():
    pipeline = Pipeline(2)
    try:
        pipeline.submit("bad", lambda ready: 1 / 0, stream="s")
        pipeline.submit("good", lambda ready: (ready(), "fine")[1], stream="s")
        out, deadline = [], time.monotonic() + 10
        while len(out) < 2 and time.monotonic() < deadline:
            out += list(pipeline.released())
            time.sleep(0.01)
        assert out[0][0] == "bad" and isinstance(out[0][2], ZeroDivisionError)
        assert out[1] == ("good", "fine", None)
    finally:
        pipeline.close()


def test_close_does_not_wait_for_a_stuck_worker():
    pipeline = Pipeline(1)
    stuck = threading.Event()
    pipeline.submit("stuck", lambda ready: stuck.wait(30))
    time.sleep(0.05)
    started = time.monotonic()
    pipeline.close(wait_s=0.5)
    assert time.monotonic() - started < 2
    stuck.set()


# ------------------------------------------------------------------ a real receiver

def _records(count=4, shape=(480, 640), camera=VGA):
    """Distinct compact records with a camera, as the encoder publishes them."""
    rows, cols = np.mgrid[0:shape[0], 0:shape[1]]
    out = []
    for seq in range(count):
        depth = np.rint(1500 + 200 * np.sin(cols / 30 + seq) + rows).astype(np.uint16)
        depth[50:90, 100:140] = 0
        parts, _ = encode_frame(pack_frame(depth, sensor="cam0", seq=seq, capture_ns=1, camera=camera), CONFIG)
        message = unpack(parts)
        out.append((bytes(message.payload), message.header["shape"], {"camera": message.header["camera"]}))
    return out


def _send(sock, records, seq):
    payload, shape, extra = records[seq % len(records)]
    sock.send_multipart(pack_record(payload, sensor="cam0", seq=seq, capture_ns=time.time_ns(), shape=shape,
                                    codec=CONFIG, **extra))


@pytest.fixture
def publisher():
    context = zmq.Context()
    sock = context.socket(zmq.XPUB)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.SNDHWM, 100000)
    sock.bind("tcp://127.0.0.1:*")
    yield sock, sock.getsockopt(zmq.LAST_ENDPOINT).decode()
    sock.close(linger=0)
    context.destroy(linger=0)


def _live_receiver(tmp_path, endpoint, *args):
    receiver = DaemonProcess(["receiver", "--connect", endpoint, "--out", str(tmp_path / "rx"), *args],
                             tmp_path / "receiver.log")
    receiver.wait_for("ready", 120)
    return receiver


def test_a_receiver_that_cannot_keep_up_stays_up_counts_its_drops_and_takes_new_frames(tmp_path, publisher):
    """--densify 24 makes a 640 x 480 record 7.7 M samples, about 0.1 s of work, and
    records come every 5 ms for 8 s: far behind, for longer than ZeroMQ's 5 s heartbeat
    timeout.  0.5 read 50 messages, then worked on them for over 5 s with ZeroMQ's
    queue full; the link timed out and libzmq aborted (``_input_stopped``, libzmq issue
    3937).  Now every record is reconstructed, or dropped as ``behind`` (the oldest
    waiting), or a gap ZeroMQ made; and the records sent after the flood come out."""
    sock, endpoint = publisher
    receiver = _live_receiver(tmp_path, endpoint, "--densify", "24", "--queue", "8", "--workers", "2")
    try:
        assert sock.poll(30_000)
        sock.recv()                                            # subscribed
        records, sent = _records(), 0
        started = time.monotonic()
        while time.monotonic() - started < 8:
            _send(sock, records, sent)
            sent += 1
            time.sleep(0.005)
        flood = sent
        for _ in range(5):                                     # after the flood: new frames, slowly
            time.sleep(0.5)
            _send(sock, records, sent)
            sent += 1
        lines = wait_delivered(tmp_path / "rx", 1)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            lines = delivered(tmp_path / "rx")
            if any(line.get("ok") and line["seq"] == sent - 1 for line in lines):
                break
            time.sleep(0.1)
        assert receiver.process.poll() is None, "the receiver died"
        summary = receiver.stop()
    finally:
        receiver.kill()
    assert receiver.process.returncode == 0
    behind = summary["drops"].get("behind", 0)
    assert summary["records"] + behind + summary["sequence_gaps"] == sent
    assert sum(summary["errors"].values()) == 0
    assert behind > 0                                          # it did fall behind, and said so
    ok = {line["seq"] for line in lines if line.get("ok")}
    assert set(range(flood, sent)) <= ok                       # the new frames came out
    dropped = [line for line in lines if not line["ok"]]
    assert len(dropped) == behind and all(line["error"].startswith("behind:") for line in dropped)
    # In arrival order: the sequence numbers in the log only ever grow.
    seqs = [line["seq"] for line in lines]
    assert seqs == sorted(seqs)


def test_reliable_delivery_drops_nothing_when_the_receiver_is_slow(tmp_path):
    """The receiver's credit holds the encoder back: every record once, in order."""
    context = zmq.Context()
    scanner = context.socket(zmq.PUSH)
    scanner.setsockopt(zmq.LINGER, 0)
    scanner.bind("tcp://127.0.0.1:*")
    encoder = receiver = None
    try:
        encoder = DaemonProcess(["encoder", "--ingest", scanner.getsockopt(zmq.LAST_ENDPOINT).decode(),
                                 "--ingest-mode", "pull", "--publish", "tcp://127.0.0.1:*", "--delivery", "reliable",
                                 "--allow-unauthenticated", "--spool", str(tmp_path / "spool"), "--max-error", "1"],
                                tmp_path / "encoder.log")
        endpoint = encoder.wait_for("ready", 120)["publish"]
        receiver = DaemonProcess(["receiver", "--connect", endpoint, "--delivery", "reliable", "--name", "rx",
                                  "--out", str(tmp_path / "rx"), "--densify", "24", "--credit", "4",
                                  "--workers", "2"], tmp_path / "receiver.log")
        receiver.wait_for("ready", 120)
        rows, cols = np.mgrid[0:240, 0:320]
        for seq in range(60):
            depth = np.rint(1500 + 100 * np.sin(cols / 20 + seq) + rows).astype(np.uint16)
            scanner.send_multipart(pack_frame(depth, sensor="cam0", seq=seq, capture_ns=time.time_ns(),
                                              camera=CAMERA))
        lines = wait_delivered(tmp_path / "rx", 60, timeout_s=120)
        summary = receiver.stop()
        encoder.stop()
    finally:
        for daemon in (encoder, receiver):
            if daemon is not None:
                daemon.kill()
        scanner.close(linger=0)
        context.destroy(linger=0)
    assert [line["seq"] for line in lines] == list(range(60)) and all(line["ok"] for line in lines)
    assert [line["spool_seq"] for line in lines] == list(range(60))
    assert summary["records"] == 60 and summary.get("drops", {}) == {} and summary["sequence_gaps"] == 0


# ------------------------------------------------------------------ the demo

def _children(pid):
    kids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                with open(f"/proc/{entry}/cmdline", "rb") as f:
                    command = f.read().split(b"\0")
            except OSError:
                continue
            if int(fields[1]) == pid:
                kids.append((int(entry), command))
    return kids


def test_the_demo_stops_when_its_receiver_dies_and_names_it(tmp_path):
    """0.5's demo waited for ever when a daemon died (an unclosed socket held
    ``context.term()``).  Now it stops within seconds, exits non-zero, and its one
    line names the daemon and quotes its last log line."""
    demo = subprocess.Popen([sys.executable, "-m", "surfpatch", "demo", "--frames", "400", "--fps", "10", "--size",
                             "160x120", "--out", str(tmp_path / "demo")], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline, receiver = time.monotonic() + 120, None
        while receiver is None and time.monotonic() < deadline and demo.poll() is None:
            log = tmp_path / "demo" / "frames.jsonl"
            if log.exists() and log.stat().st_size:          # streaming has begun
                receiver = next((pid for pid, command in _children(demo.pid) if b"receiver" in command), None)
            time.sleep(0.1)
        assert receiver is not None, "the demo never streamed"
        os.kill(receiver, signal.SIGKILL)
        killed = time.monotonic()
        _, err = demo.communicate(timeout=30)
        assert time.monotonic() - killed < 10
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.communicate()
    assert demo.returncode == 1
    lines = err.strip().splitlines()
    assert lines[-1].startswith("surfpatch: demo failed: the receiver exited with status -9 while the demo ran; "
                                "its last log line: "), lines[-1]
