"""Encoder and receiver daemons: pure steps, real sockets, bad input, lifecycle, config."""

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest
import zmq

from support import free_port, frame_parts, in_process_receiver, synthetic_frame, tear_down, wait_delivered, wait_for_log
from surfpatch.codec import Grid, PaperCodec, SurfpatchError
from surfpatch.daemon import config as cfg
from surfpatch.daemon.process import DaemonProcess
from surfpatch.daemon.encoder import codec_choice
from surfpatch.daemon.encoding import encode_frame
from surfpatch.daemon.lifecycle import sd_notify
from surfpatch.daemon.receiver import reconstruct
from surfpatch.daemon.wire import SIGNATURE, pack_frame


def offline(z, transform="dct", q=50):
    grid = Grid(np.where(z == 0, np.nan, z.astype(float)), 1.5, 1.5)
    codec = PaperCodec(transform, q)
    return codec.decode(codec.encode(grid))


CONFIG = {"id": "surfpatch.paper.v1", "transform": "dct", "q": 50, "precision": 4}


def test_pure_steps_match_the_offline_codec():
    record_parts, figures = encode_frame(frame_parts(3), CONFIG)
    assert record_parts[0] == b"record.cam0" and record_parts[1] == SIGNATURE
    header = msgpack.unpackb(record_parts[2])
    assert header["seq"] == 3 and header["codec"] == CONFIG and header["shape"] == [48, 64]
    assert figures["record_bytes"] == len(record_parts[3])
    message, grid = reconstruct(record_parts)
    np.testing.assert_array_equal(grid.z_mm, offline(synthetic_frame(3)).z_mm)
    _, dense = reconstruct(record_parts, densify_m=2)
    assert dense.shape == (47 * 3 + 1, 64)


def test_codec_config_fills_in_the_precision():
    settings = cfg.resolve(cfg.ENCODER_SETTINGS, {"profile": "paper", "transform": "dft", "q": 30}, environ={})
    assert codec_choice(settings)[0] == {"id": "surfpatch.paper.v1", "transform": "dft", "q": 30, "precision": 5}


# ------------------------------------------------------------------ real sockets

@contextlib.contextmanager
def running_pipeline(tmp_path, *codec_args):
    """A scanner PUB socket, a running encoder (with ``codec_args``) and receiver, all
    on tcp://127.0.0.1."""
    context = zmq.Context()
    scanner = context.socket(zmq.XPUB)
    scanner.setsockopt(zmq.LINGER, 0)
    scanner.bind("tcp://127.0.0.1:*")
    scanner_endpoint = scanner.getsockopt(zmq.LAST_ENDPOINT).decode()
    encoder = DaemonProcess(["encoder", "--ingest", scanner_endpoint, "--publish", "tcp://127.0.0.1:*", *codec_args,
                       "--workers", "2", "--wait-subscribers", "1", "--max-inflight", "1000"],
                      tmp_path / "encoder.log")
    receiver = None
    try:
        encoder_endpoint = encoder.wait_for("ready", 60)["publish"]
        receiver = DaemonProcess(["receiver", "--connect", encoder_endpoint, "--out", str(tmp_path / "rx"),
                            "--save", "npy"], tmp_path / "receiver.log")
        receiver.wait_for("ready", 60)
        encoder.wait_for("ingesting", 30)
        assert scanner.poll(10_000)                  # the encoder's subscription
        scanner.recv()
        yield scanner, encoder, receiver, tmp_path / "rx"
    finally:
        tear_down((encoder, receiver), [scanner], context)


@pytest.fixture
def pipeline(tmp_path):
    with running_pipeline(tmp_path, "--profile", "paper", "--q", "50") as parts:
        yield parts


def test_frames_flow_through_encoder_and_receiver_in_order(pipeline):
    scanner, encoder, receiver, out = pipeline
    for seq in range(20):
        scanner.send_multipart(frame_parts(seq))
    lines = wait_delivered(out, 20)
    assert [line["seq"] for line in lines] == list(range(20)) and all(line["ok"] for line in lines)
    assert all(line["shape"] == [48, 64] and line["latency_ms"] > 0 for line in lines)
    for seq in (0, 7, 19):
        np.testing.assert_array_equal(np.load(out / f"cam0_{seq:08d}.npy"), offline(synthetic_frame(seq)).z_mm)
    summary = encoder.stop()
    assert encoder.process.returncode == 0
    assert summary["frames_in"] == 20 and summary["records_out"] == 20 and not summary["errors"]
    assert receiver.stop()["records"] == 20 and receiver.process.returncode == 0


def _rss_kib(pid):
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1])


def _bad_messages():
    good = frame_parts(0)
    header = msgpack.unpackb(good[2])

    def with_header(**changes):
        return [good[0], good[1], msgpack.packb({**header, **changes}), good[3]]

    return [
        ("bad_parts", [os.urandom(64)]),
        ("bad_parts", good[:3]),
        ("bad_signature", [good[0], b"not-ours", good[2], good[3]]),
        ("bad_version", [good[0], b"surfpatch/9", good[2], good[3]]),
        ("bad_dtype", with_header(dtype="<i8")),
        ("size_mismatch", [good[0], good[1], good[2], good[3][:-10]]),
        ("bad_header", [good[0], good[1], b"\x81\xa1a\xdd\x7f\xff\xff\xff", good[3]]),   # msgpack bomb
        ("oversize", with_header(shape=[1 << 20, 1 << 20])),
        ("bad_topic", [b"scan.cam0"] + good[1:]),
        ("bad_header", [b"record.cam0"] + good[1:]),              # a frame posing as a record
        ("nan_flood", pack_frame(np.zeros((48, 64), np.uint16), sensor="cam0", seq=0, capture_ns=1)),
        ("too_many_parts", good + [b"x" * 1024] * 196),               # 200 frames: dropped as they are read
    ]


def test_malformed_frames_are_counted_and_good_frames_all_arrive(pipeline):
    scanner, encoder, receiver, out = pipeline
    bad = _bad_messages()
    expected = {}
    seq = 0
    for reason, parts in bad:
        scanner.send_multipart(parts)
        scanner.send_multipart(frame_parts(seq))
        expected[reason] = expected.get(reason, 0) + 1
        seq += 1
    lines = wait_delivered(out, seq)
    assert [line["seq"] for line in lines] == list(range(seq))
    # Memory stays flat under a flood of large hostile frames (1 MiB each, wrong size).
    time.sleep(0.5)
    before = _rss_kib(encoder.process.pid)
    junk = frame_parts(0)[:3] + [os.urandom(1 << 20)]
    for _ in range(300):
        scanner.send_multipart(junk)
    scanner.send_multipart(frame_parts(seq))
    wait_delivered(out, seq + 1)
    assert _rss_kib(encoder.process.pid) - before < 40_000        # KiB: 300 MiB went through
    expected["size_mismatch"] += 300
    summary = encoder.stop()
    assert encoder.process.returncode == 0
    assert summary["errors"] == expected
    assert summary["records_out"] == seq + 1 and summary["frames_in"] == seq + 1 + len(bad) + 300


def test_sigterm_drains_and_tells_systemd(tmp_path):
    notify_path = tmp_path / "notify.sock"
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    listener.bind(str(notify_path))
    listener.settimeout(30)
    context = zmq.Context()
    scanner = context.socket(zmq.XPUB)
    scanner.setsockopt(zmq.LINGER, 0)
    scanner.bind("tcp://127.0.0.1:*")
    os.environ["NOTIFY_SOCKET"] = str(notify_path)
    try:
        encoder = DaemonProcess(["encoder", "--ingest", scanner.getsockopt(zmq.LAST_ENDPOINT).decode(),
                           "--publish", "tcp://127.0.0.1:*", "--workers", "1", "--max-inflight", "100"],
                          tmp_path / "encoder.log")
    finally:
        del os.environ["NOTIFY_SOCKET"]
    try:
        assert listener.recv(4096) == b"READY=1"
        encoder.wait_for("ready", 30)
        assert scanner.poll(10_000)
        scanner.recv()
        for seq in range(10):
            scanner.send_multipart(frame_parts(seq))
        time.sleep(0.3)                                   # most of the frames reach the encoder
        started = time.monotonic()
        summary = encoder.stop(timeout_s=10)
        assert time.monotonic() - started < 5
        assert encoder.process.returncode == 0
        messages = []
        listener.settimeout(1)
        try:
            while True:
                messages.append(listener.recv(4096))
        except socket.timeout:
            pass
        assert b"STOPPING=1" in messages
        # Drained: what reached the encoder was encoded, none lost in the workers (how
        # many reached it before the SIGTERM depends on the machine's load).
        assert 1 <= summary["records_out"] == summary["frames_in"] <= 10
        assert "shutdown" not in summary["drops"]
    finally:
        encoder.kill()
        listener.close()
        scanner.close()
        context.destroy(linger=0)


@contextlib.contextmanager
def encoder_with_records(tmp_path, *args):
    """A scanner XPUB, an encoder process fed by it, and a SUB on its records; the
    encoder's subscription to the scanner already received."""
    context = zmq.Context()
    scanner = context.socket(zmq.XPUB)
    scanner.setsockopt(zmq.LINGER, 0)
    scanner.bind("tcp://127.0.0.1:*")
    encoder = DaemonProcess(["encoder", "--ingest", scanner.getsockopt(zmq.LAST_ENDPOINT).decode(), "--publish",
                       "tcp://127.0.0.1:*", "--wait-subscribers", "1", "--profile", "paper", *args],
                      tmp_path / "encoder.log")
    records = context.socket(zmq.SUB)
    records.setsockopt(zmq.LINGER, 0)
    records.setsockopt(zmq.SUBSCRIBE, b"record.")
    try:
        records.connect(encoder.wait_for("ready", 60)["publish"])
        encoder.wait_for("ingesting", 30)
        assert scanner.poll(10_000)
        scanner.recv()
        yield scanner, encoder, records
    finally:
        encoder.kill()
        records.close()
        scanner.close()
        context.destroy(linger=0)


def next_header(records):
    assert records.poll(20_000)
    return msgpack.unpackb(records.recv_multipart()[2])


def test_sighup_reloads_codec_settings(tmp_path):
    config_file = tmp_path / "encoder.toml"
    config_file.write_text('profile = "paper"\ntransform = "dct"\nq = 20\n')
    with encoder_with_records(tmp_path, "--config", str(config_file), "--workers", "1") as (scanner, encoder, records):
        scanner.send_multipart(frame_parts(0))
        assert next_header(records)["codec"]["q"] == 20
        config_file.write_text('profile = "paper"\ntransform = "dwt"\nq = 70\n')
        encoder.process.send_signal(signal.SIGHUP)
        wait_for_log(encoder.log.name, "reloaded codec settings")
        scanner.send_multipart(frame_parts(1))
        codec = next_header(records)["codec"]
        assert (codec["transform"], codec["q"]) == ("dwt", 70)
        encoder.stop()


def test_a_reload_tells_systemd_it_began_and_ended_and_a_refused_one_says_why(tmp_path):
    """RELOADING=1 with MONOTONIC_USEC, then READY=1 (what `systemctl reload` waits
    for); a refused reload still ends with READY=1, after a STATUS naming the problem."""
    notify_path = tmp_path / "notify.sock"
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    listener.bind(str(notify_path))
    listener.settimeout(30)
    config_file = tmp_path / "encoder.toml"
    config_file.write_text('profile = "paper"\nq = 20\n')
    os.environ["NOTIFY_SOCKET"] = str(notify_path)
    try:
        encoder = DaemonProcess(["encoder", "--ingest", "tcp://127.0.0.1:1", "--publish", "tcp://127.0.0.1:*",
                                 "--config", str(config_file), "--workers", "1"], tmp_path / "encoder.log")
    finally:
        del os.environ["NOTIFY_SOCKET"]
    try:
        assert listener.recv(4096) == b"READY=1"
        encoder.wait_for("ready", 30)

        def next_message():
            while True:                                  # past the periodic STATUS and WATCHDOG lines
                message = listener.recv(4096).decode()
                if "reload" in message or not message.startswith(("STATUS=", "WATCHDOG=")):
                    return message

        def reload_messages():
            before_us = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
            encoder.process.send_signal(signal.SIGHUP)
            first, second = next_message(), next_message()
            reloading, monotonic = first.split("\n")
            assert reloading == "RELOADING=1" and int(monotonic.split("=")[1]) >= before_us
            return second

        config_file.write_text('profile = "paper"\nq = 70\n')
        assert reload_messages() == "READY=1"
        config_file.write_text('profile = "paper"\nq = 700\n')       # out of range: refused
        status, ready = reload_messages().split("\n")
        assert status.startswith("STATUS=reload refused, running settings kept: q") and ready == "READY=1"
        config_file.write_text('profile = "paper"\nq = 70\neffort = "max"\n')    # ignored by the paper profile
        status, ready = reload_messages().split("\n")
        assert status == (f"STATUS=reload refused, running settings kept: effort (from {config_file}) needs "
                          f"--profile compact: the paper profile keeps its Q rule")[:len(status)]
        assert ready == "READY=1"
        encoder.stop()
        assert encoder.process.returncode == 0
    finally:
        encoder.kill()
        listener.close()


def test_under_journald_each_log_line_carries_its_priority(tmp_path):
    import logging

    from surfpatch.daemon.lifecycle import setup_logging, stderr_is_journal
    with open(tmp_path / "journal", "w") as stream:
        status = os.fstat(stream.fileno())
        journal = {"JOURNAL_STREAM": f"{status.st_dev}:{status.st_ino}"}
        assert stderr_is_journal(journal, stream) and not stderr_is_journal({}, stream)
        assert not stderr_is_journal({"JOURNAL_STREAM": "1:2"}, stream)        # stderr redirected elsewhere
    import sys
    original = sys.stderr
    with open(tmp_path / "journal", "w") as stream:
        sys.stderr = stream
        os.environ["JOURNAL_STREAM"] = journal["JOURNAL_STREAM"]
        try:
            log = setup_logging("surfpatch-journal-test")
            log.warning("spool filling up")
            log.error("receiver gone")
            log.info("ready")
        finally:
            sys.stderr = original
            del os.environ["JOURNAL_STREAM"]
            logging.getLogger("surfpatch-journal-test").handlers[:] = []
    lines = (tmp_path / "journal").read_text().splitlines()
    assert [line[:3] for line in lines] == ["<4>", "<3>", "<6>"] and lines[0].endswith("spool filling up")


# ------------------------------------------------------------- receiver alone

def _receiver(tmp_path, **changes):
    return in_process_receiver(tmp_path, **changes)


def test_receiver_counts_gaps_and_bad_records(tmp_path):
    receiver = _receiver(tmp_path)
    for seq in (0, 1, 4, 5, 9):
        parts, _ = encode_frame(frame_parts(seq), CONFIG)
        receiver.handle(parts)
    good, _ = encode_frame(frame_parts(10), CONFIG)
    receiver.handle(good[:3] + [good[3][:-40]])                   # cut short in transit: its CRC says so
    receiver.handle(_with_payload(good, good[3][:-40]))           # cut short by its sender
    receiver.handle(_with_payload(good, b"\xff" * 20))            # not ASCII
    receiver.handle([b"garbage"])
    receiver.jsonl.close()
    assert receiver.counts["records"] == 5 and receiver.counts["sequence_gaps"] == 2 + 3
    assert receiver.counts["error:bad_checksum"] == 1
    assert receiver.counts["error:bad_record"] == 2 and receiver.counts["error:bad_parts"] == 1
    lines = [json.loads(line) for line in (tmp_path / "frames.jsonl").read_text().splitlines()]
    assert [line["gap_before"] for line in lines if line["ok"]] == [0, 0, 2, 0, 3]
    assert sum(not line["ok"] for line in lines) == 4


def _with_payload(parts, payload):
    """A message with another payload, its header's CRC32C made to match."""
    import google_crc32c
    header = msgpack.unpackb(parts[2])
    header["payload_crc32c"] = google_crc32c.value(payload)
    return [parts[0], parts[1], msgpack.packb(header), payload]


def test_a_record_declaring_more_than_its_header_is_refused_before_it_is_decoded(tmp_path):
    """The red team's 16-33 KB paper records of 4096-8192 square grids took a receiver
    to 1.9 GB while the wire header said 1 x 1."""
    from surfpatch.daemon.wire import pack_record
    bomb = "1.0 1.0 8192 8192 20\n" + "0 0\n" * 8192
    receiver = _receiver(tmp_path)
    receiver.handle(pack_record(bomb, sensor="cam0", seq=0, capture_ns=1, shape=(1, 1), codec=CONFIG))
    receiver.jsonl.close()
    assert receiver.counts["error:bad_record"] == 1 and receiver.counts["records"] == 0
    assert "declares 8192 x 8192, its header 1 x 1" in (tmp_path / "frames.jsonl").read_text()


def test_a_record_its_save_type_cannot_hold_is_counted_and_the_stream_goes_on(tmp_path):
    """A PNG holds 1..65535 mm; a float frame with negative depths is a valid record.
    The red team's receiver exited 2 on it, and a reliable one then crash-looped."""
    receiver = _receiver(tmp_path, save=["png", "npy"])
    negative = synthetic_frame(0).astype(np.float32) - 1500.0            # depths from -800 to -100 mm
    for seq, depth in enumerate((negative, synthetic_frame(1))):
        parts, _ = encode_frame(pack_frame(depth, sensor="cam0", seq=seq, capture_ns=1), CONFIG)
        receiver.handle(parts)
    receiver.jsonl.close()
    assert receiver.counts["records"] == 2 and receiver.counts["error:save_failed"] == 1
    assert (tmp_path / "cam0_00000000.npy").is_file() and (tmp_path / "cam0_00000001.png").is_file()
    assert not (tmp_path / "cam0_00000000.png").exists()


def test_a_second_stream_into_the_same_folder_writes_beside_the_first_never_over_it(tmp_path):
    """0.6: a second replay (its seqs from 0 again) overwrote the first one's files."""
    receiver = _receiver(tmp_path, save=["npy"])
    for replay in range(3):
        for seq in range(2):
            parts, _ = encode_frame(pack_frame(synthetic_frame(replay), sensor="cam0", seq=seq, capture_ns=1), CONFIG)
            receiver.handle(parts)
    receiver.jsonl.close()
    assert sorted(p.name for p in tmp_path.glob("cam0_*.npy")) == [
        "cam0_00000000.1.npy", "cam0_00000000.2.npy", "cam0_00000000.npy",
        "cam0_00000001.1.npy", "cam0_00000001.2.npy", "cam0_00000001.npy"]
    first, third = np.load(tmp_path / "cam0_00000000.npy"), np.load(tmp_path / "cam0_00000000.2.npy")
    assert not np.array_equal(np.nan_to_num(first), np.nan_to_num(third))      # each replay's own frames


@pytest.mark.processes
def test_a_second_receiver_on_one_out_is_refused_in_one_line(tmp_path):
    """0.6 ran both, interleaving one frames.jsonl."""
    first = DaemonProcess(["receiver", "--connect", "tcp://127.0.0.1:1", "--out", str(tmp_path / "rx")],
                          tmp_path / "first.log")
    try:
        first.wait_for("ready", 60)
        second = subprocess.run([sys.executable, "-m", "surfpatch", "receiver", "--connect", "tcp://127.0.0.1:1",
                                 "--out", str(tmp_path / "rx")], capture_output=True, text=True, timeout=120)
        lines = second.stderr.strip().splitlines()
        assert second.returncode == 2 and len(lines) == 1, second.stderr
        assert f"--out {tmp_path / 'rx'} is in use by another receiver (pid {first.process.pid})" in lines[0]
    finally:
        first.stop()
    # The kernel dropped the lock with the first receiver: a third starts.
    third = DaemonProcess(["receiver", "--connect", "tcp://127.0.0.1:1", "--out", str(tmp_path / "rx")],
                          tmp_path / "third.log")
    try:
        third.wait_for("ready", 60)
    finally:
        third.stop()


def test_receiver_metrics_time_decode_and_densify_and_bound_the_sensor_label(tmp_path):
    from prometheus_client import generate_latest
    from prometheus_client.parser import text_string_to_metric_families
    receiver = _receiver(tmp_path, densify=1)
    for index in range(40):                                     # more sensors than the label keeps
        parts, _ = encode_frame(frame_parts(0, sensor=f"cam{index}"), CONFIG)
        receiver.handle(parts)
    receiver.jsonl.close()
    samples = {(sample.name, tuple(sorted(sample.labels.items()))): sample.value
               for family in text_string_to_metric_families(generate_latest(receiver.registry).decode())
               for sample in family.samples}
    records = {labels: value for (name, labels), value in samples.items()
               if name == "surfpatch_receiver_records_reconstructed_total"}
    assert len(records) == 33 and records[(("sensor", "other"),)] == 8 and sum(records.values()) == 40
    assert samples[("surfpatch_receiver_decode_seconds_count", ())] == 40
    assert samples[("surfpatch_receiver_densify_seconds_count", ())] == 40
    assert samples[("surfpatch_receiver_errors_total", (("reason", "bad_record"),))] == 0


# ----------------------------------------------------------------------- config

def test_config_precedence(tmp_path):
    toml = tmp_path / "c.toml"
    toml.write_text('q = 30\ntransform = "dwt"\nworkers = 3\ningest = ["tcp://file:1"]\n')
    table = cfg.ENCODER_SETTINGS
    assert cfg.resolve(table, {}, environ={})["q"] == 20                                   # default
    layered = cfg.resolve(table, {"config": str(toml)}, environ={"SURFPATCH_Q": "40"})
    assert (layered["q"], layered["transform"], layered["workers"]) == (40, "dwt", 3)     # env > file > default
    top = cfg.resolve(table, {"config": str(toml), "q": 10, "ingest": ["tcp://a:1,tcp://b:2"]},
                      environ={"SURFPATCH_Q": "40", "SURFPATCH_INGEST": "tcp://env:1"})
    assert top["q"] == 10 and top["ingest"] == ["tcp://a:1", "tcp://b:2"]                 # CLI > env
    assert cfg.resolve(table, {}, environ={"SURFPATCH_CONFIG": str(toml)})["workers"] == 3


@pytest.mark.parametrize("toml, env, fragment", [
    ("qq = 3\n", {}, "unknown setting 'qq'"),
    ("q = 300\n", {}, "q (from"),
    ('transform = "fft"\n', {}, "must be one of dft, dct, dwt"),
    ("q = [\n", {}, "not valid TOML"),
    ("", {"SURFPATCH_WORKERS": "many"}, "workers (from SURFPATCH_WORKERS)"),
    ("", {"SURFPATCH_INGEST": "localhost:5555"}, "not a ZeroMQ endpoint"),
])
def test_bad_config_names_the_setting_and_the_layer(tmp_path, toml, env, fragment):
    (tmp_path / "c.toml").write_text(toml)
    with pytest.raises(cfg.ConfigError, match=None) as info:
        cfg.resolve(cfg.ENCODER_SETTINGS, {"config": str(tmp_path / "c.toml")}, environ=env)
    assert fragment in str(info.value)


def test_print_and_check_config_cli(tmp_path):
    import subprocess
    import sys
    env = {**os.environ, "SURFPATCH_Q": "33"}
    out = subprocess.run([sys.executable, "-m", "surfpatch", "encoder", "--print-config", "--transform", "dwt"],
                         capture_output=True, text=True, env=env, check=True).stdout
    assert 'transform = "dwt"' in out and "q = 33" in out
    bad = subprocess.run([sys.executable, "-m", "surfpatch", "receiver", "--check-config", "--densify", "x"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "densify (from --densify)" in bad.stderr and "Traceback" not in bad.stderr


@pytest.mark.parametrize("daemon, options", [
    ("encoder", ["--ingest", "tcp://127.0.0.1:1", "--publish", "tcp://127.0.0.1:*", "--workers", "2"]),
    ("receiver", ["--connect", "tcp://127.0.0.1:1"]),
])
def test_a_taken_metrics_port_is_one_line_and_no_thread_traceback(daemon, options):
    """0.6's encoder started its workers first; the failed start closed their context
    under them and each printed a ZMQError traceback before the clean line."""
    import socket
    import subprocess
    import sys
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        run = subprocess.run([sys.executable, "-m", "surfpatch", daemon, *options, "--metrics-port", str(port)],
                             capture_output=True, text=True, timeout=120)
    assert run.returncode == 2
    assert run.stderr.splitlines() == [f"surfpatch: error: {daemon}: --metrics-port {port}: Address already in use "
                                       f"(while attempting to bind on address ('127.0.0.1', {port}))"]


def test_sd_notify_is_a_no_op_outside_systemd(monkeypatch, tmp_path):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert sd_notify("READY=1") is False
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "nobody-listens"))
    assert sd_notify("READY=1") is False          # never raises


def test_an_encoder_is_one_process_that_loads_no_mesh_or_plot_library(tmp_path):
    """Worker threads by default (no child process encodes), and after a compact frame
    the process has mapped neither open3d nor matplotlib: they are a second or more of
    start-up and hundreds of MB for nothing."""
    with encoder_with_records(tmp_path, "--profile", "compact", "--workers", "2") as (scanner, encoder, records):
        scanner.send_multipart(frame_parts(0))
        assert next_header(records)["seq"] == 0
        pid = encoder.process.pid
        children = open(f"/proc/{pid}/task/{pid}/children").read().split()
        assert not [child for child in children if b"spawn_main" in open(f"/proc/{child}/cmdline", "rb").read()]
        mapped = open(f"/proc/{pid}/maps").read()
        assert "open3d" not in mapped and "matplotlib" not in mapped and "numba" in mapped   # (the kernels' library)
        summary = encoder.stop()
    assert summary["records_out"] == 1


def test_a_dead_worker_process_is_replaced_and_its_frame_counted(tmp_path):
    with encoder_with_records(tmp_path, "--worker-kind", "processes", "--workers", "2", "--max-inflight", "100", "--task-timeout-s", "2") as (
            scanner, encoder, records):
        children = open(f"/proc/{encoder.process.pid}/task/{encoder.process.pid}/children").read().split()
        workers = [pid for pid in children if b"spawn_main" in open(f"/proc/{pid}/cmdline", "rb").read()]
        assert len(workers) == 2                      # (the other child is multiprocessing's resource tracker)
        os.kill(int(workers[0]), signal.SIGKILL)
        for seq in range(8):
            scanner.send_multipart(frame_parts(seq))
        seqs = []
        while len(seqs) < 8 and records.poll(5_000):            # the task timeout is 2 s
            seqs.append(msgpack.unpackb(records.recv_multipart()[2])["seq"])
        # The pool works again: later frames all come out, from the live and the restarted worker.
        for seq in range(8, 12):
            scanner.send_multipart(frame_parts(seq))
        later = [next_header(records)["seq"] for _ in range(4)]
        summary = encoder.stop()
        assert summary["errors"].get("worker_died") == 1
        assert later == [8, 9, 10, 11]
        # Frames already queued to the dead worker are counted as encode_timeout; the
        # others came out, in order.
        assert seqs == sorted(seqs) and len(seqs) + summary["errors"].get("encode_timeout", 0) == 8



def test_metrics_endpoint_counts_frames_errors_and_latency(tmp_path):
    import urllib.request
    port = free_port()
    with encoder_with_records(tmp_path, "--workers", "1", "--metrics-port", str(port)) as (scanner, encoder, records):
        for seq in range(3):
            scanner.send_multipart(frame_parts(seq))
        scanner.send_multipart([b"junk"])
        for _ in range(3):
            next_header(records)
        deadline = time.monotonic() + 10
        while True:
            text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
            # The counters move after the sends the test saw: wait for both (under load the
            # third record's count came a scrape late).
            settled = ('surfpatch_encoder_errors_total{reason="bad_parts"} 1.0' in text
                       and 'surfpatch_encoder_records_published_total{sensor="cam0"} 3.0' in text)
            if settled or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        # Prometheus asks for OpenMetrics, and gets it (0.6 ignored Accept).
        request = urllib.request.Request(f"http://127.0.0.1:{port}/metrics", headers={
            "Accept": "application/openmetrics-text;version=1.0.0,text/plain;version=0.0.4;q=0.5"})
        with urllib.request.urlopen(request, timeout=5) as answer:
            open_metrics, content_type = answer.read().decode(), answer.headers["Content-Type"]
        encoder.stop()
    from prometheus_client.openmetrics.parser import text_string_to_metric_families as open_metrics_families
    assert content_type.startswith("application/openmetrics-text") and open_metrics.endswith("# EOF\n")
    received = {family.name: family for family in open_metrics_families(open_metrics)}["surfpatch_encoder_frames_received"]
    assert received.type == "counter" and [sample.value for sample in received.samples
                                           if sample.name.endswith("_total")] == [4]
    from prometheus_client.parser import text_string_to_metric_families

    from surfpatch import __version__
    from surfpatch.daemon.encoder import DROP_REASONS, ERROR_REASONS
    families = {family.name: family for family in text_string_to_metric_families(text)}
    samples = {(sample.name, tuple(sorted(sample.labels.items()))): sample.value
               for family in families.values() for sample in family.samples}
    assert samples[("surfpatch_encoder_frames_received_total", ())] == 4
    assert samples[("surfpatch_encoder_records_published_total", (("sensor", "cam0"),))] == 3
    assert samples[("surfpatch_encoder_errors_total", (("reason", "bad_parts"),))] == 1
    # Every known reason is there from the start, at 0 until it happens.
    assert {labels[0][1] for name, labels in samples if name == "surfpatch_encoder_drops_total"} == set(DROP_REASONS)
    assert {labels[0][1] for name, labels in samples if name == "surfpatch_encoder_errors_total"} == set(ERROR_REASONS)
    assert samples[("surfpatch_encoder_drops_total", (("reason", "behind"),))] == 0
    assert samples[("surfpatch_encoder_encode_seconds_count", ())] == 3
    assert samples[("surfpatch_encoder_record_size_bytes_count", ())] == 3
    assert families["surfpatch_encoder_received_bytes"].type == "counter"          # the unit before _total
    assert samples[("surfpatch_build_info", (("codec_id", "surfpatch.paper.v1"), ("daemon", "encoder"),
                                             ("version", __version__)))] == 1
    assert samples[("process_resident_memory_bytes", ())] > 0 and "python_info" in families
    assert not any(name.endswith("_created") for name, _ in samples)
    assert samples[("surfpatch_encoder_sequence_gaps_total", ())] == 0


def test_network_sockets_have_heartbeats_and_bounded_linger():
    from surfpatch.daemon.lifecycle import network_socket
    context = zmq.Context()
    try:
        sock = network_socket(context, zmq.SUB, linger_ms=250)
        assert sock.getsockopt(zmq.LINGER) == 250
        assert sock.getsockopt(zmq.HEARTBEAT_IVL) == 1000 and sock.getsockopt(zmq.HEARTBEAT_TIMEOUT) == 5000
        assert sock.getsockopt(zmq.RECONNECT_IVL) == 200 and sock.getsockopt(zmq.RECONNECT_IVL_MAX) == 5000
        assert sock.getsockopt(zmq.HANDSHAKE_IVL) == 5000
        sock.close()
    finally:
        context.destroy(linger=0)


# ------------------------------------------------------------------ compact profile

COMPACT = {"id": "surfpatch.compact.v3", "max_error_mm": 1.0, "relative_error": 0.0, "effort": "fast"}


def test_compact_settings_make_the_compact_codec():
    default = cfg.resolve(cfg.ENCODER_SETTINGS, {}, environ={})
    assert codec_choice(default)[:2] == (COMPACT, {"key_interval": 1})
    settings = cfg.resolve(cfg.ENCODER_SETTINGS, {"profile": "compact", "max-error": "2", "key-interval": "5",
                                                  "effort": "max"}, environ={})
    # The key interval is the stream's, not the codec's: it never travels in a record.
    config, stream, described = codec_choice(settings)
    assert config == {"id": "surfpatch.compact.v3", "max_error_mm": 2.0, "relative_error": 0.0, "effort": "max"}
    assert described == "compact max error 2 mm, effort max, key frame every 5"
    with pytest.raises(cfg.ConfigError, match="effort"):
        cfg.resolve(cfg.ENCODER_SETTINGS, {"effort": "warp"}, environ={})
    assert stream == {"key_interval": 5}
    with pytest.raises(cfg.ConfigError, match="relative-error"):
        cfg.resolve(cfg.ENCODER_SETTINGS, {"relative-error": "1.5"}, environ={})


def test_compact_temporal_records_decode_per_sensor_and_recover_from_a_loss():
    from surfpatch.daemon.encoding import StreamTable
    state, decoders = StreamTable(), {}

    def still_frame(seq):                  # a still scene: delta frames pay
        z = synthetic_frame(0)
        return np.where(z > 0, z + seq % 3, 0).astype(np.uint16)

    records = [encode_frame(pack_frame(still_frame(seq), sensor="cam0", seq=seq, capture_ns=time.time_ns(),
                                       pitch_mm=(1.5, 1.5)), COMPACT, state, {"key_interval": 4})[0]
               for seq in range(8)]
    kinds = [b" frame=delta " in r[3].split(b"\n", 1)[0] for r in records]
    assert kinds == [False, True, True, True, False, True, True, True]
    for seq, parts in enumerate(records):
        _, grid = reconstruct(parts, streams=decoders)
        z = still_frame(seq).astype(float)
        valid = z > 0
        assert np.array_equal(~np.isnan(grid.z_mm), valid)
        assert np.abs(grid.z_mm[valid] - z[valid]).max() <= 1.0
    decoders = {}
    reconstruct(records[0], streams=decoders)
    with pytest.raises(SurfpatchError, match="next key frame"):
        reconstruct(records[2], streams=decoders)                # record 1 was lost
    reconstruct(records[4], streams=decoders)                    # the next key frame
    reconstruct(records[5], streams=decoders)


@pytest.mark.parametrize("effort", ["fast", "max"])
def test_compact_frames_flow_over_real_sockets(tmp_path, effort):
    """At either effort: the receiver needs no option to follow it."""
    from surfpatch.codec.compact import TemporalEncoder, TemporalDecoder
    with running_pipeline(tmp_path, "--profile", "compact", "--max-error", "1", "--key-interval", "5",
                          "--effort", effort) as (scanner, encoder, receiver, out):
        for seq in range(12):
            scanner.send_multipart(frame_parts(seq))
        lines = wait_delivered(out, 12)
        assert [line["seq"] for line in lines] == list(range(12)) and all(line["ok"] for line in lines)
        offline_encoder = TemporalEncoder(1.0, key_interval=5, effort=effort)
        offline_decoder = TemporalDecoder()
        for seq, line in enumerate(lines):
            z = synthetic_frame(seq).astype(float)
            record = offline_encoder.encode(Grid(np.where(z == 0, np.nan, z), 1.5, 1.5))
            assert line["record_bytes"] == len(record)                   # the record this effort writes
            expected = offline_decoder.decode(record)
            assert np.load(out / f"cam0_{seq:08d}.npy").tobytes() == expected.z_mm.tobytes()
        summary = encoder.stop()
        assert summary["records_out"] == 12 and not summary["errors"]
        assert receiver.stop()["records"] == 12


def test_frame_grid_and_grid_frame_agree_on_the_conventions():
    """uint16: 0 is invalid; float: NaN and infinities are; and back to the wire."""
    from surfpatch.daemon.grids import frame_grid, grid_frame
    from surfpatch.daemon.wire import unpack
    depth = synthetic_frame(3)
    message = unpack(pack_frame(depth, sensor="cam0", seq=0, capture_ns=1, pitch_mm=(1.5, 2.0)))
    grid = frame_grid(message)
    # The integers as they came: the codec reads the message's own buffer, no float copy.
    assert grid.depth_mm.dtype == np.uint16 and np.shares_memory(grid.depth_mm, np.frombuffer(message.payload, np.uint8))
    assert np.array_equal(np.isnan(grid.z_mm), depth == 0) and (grid.k1_mm, grid.k2_mm) == (1.5, 2.0)
    assert np.array_equal(grid.z_mm[depth > 0], depth[depth > 0])
    back, fields = grid_frame(grid)
    assert back.dtype == np.uint16 and np.array_equal(back, depth) and fields == {"pitch_mm": (1.5, 2.0)}
    floats = depth.astype(np.float32)
    floats[0, :3] = (np.inf, -np.inf, np.nan)
    grid = frame_grid(unpack(pack_frame(floats, sensor="cam0", seq=0, capture_ns=1)))
    assert np.isnan(grid.z_mm[0, :3]).all() and grid.z_mm.dtype == np.float64
    assert grid_frame(grid, floats=True)[0].dtype == np.float32
