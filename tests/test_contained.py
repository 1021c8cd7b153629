"""One record's failure is that record's (issue 27, the receiver's part): header
numbers past what a sink holds, a sink that raises, hostile pitches, and per-camera
and per-sensor state that stays bounded."""

import json
import logging
import time

import numpy as np
import pytest

from support import in_process_receiver, synthetic_frame
from surfpatch.codec import Camera, CompactCodec, Grid
from surfpatch.codec import camera as camera_module
from surfpatch.daemon import config as cfg
from surfpatch.daemon.encoding import encode_frame
from surfpatch.daemon.pipeline import Pipeline
from surfpatch.daemon.reconstruct import MAX_STREAMS
from surfpatch.daemon.recorder import MAX_STAMP_NS
from surfpatch.daemon.sinks import Sink, Sinks
from surfpatch.daemon.wire import pack_frame

CONFIG = CompactCodec(1.0).get_config()
CAMERA = {"fx": 60.0, "fy": 60.0, "cx": 31.5, "cy": 23.5, "width": 64, "height": 48}


def _receiver(tmp_path, **changes):
    return in_process_receiver(tmp_path / "rx", **changes)


def _record(seq, sensor="cam0", capture_ns=1_700_000_000_000_000_000, **fields):
    parts, _ = encode_frame(pack_frame(synthetic_frame(seq % 7), sensor=sensor, seq=seq, capture_ns=capture_ns,
                                       camera=CAMERA, **fields), CONFIG)
    return parts


def _lines(tmp_path):
    return [json.loads(line) for line in (tmp_path / "rx" / "frames.jsonl").read_text().splitlines()]


def test_stamps_after_2038_and_seqs_past_2_32_do_not_stop_a_recording_receiver(tmp_path):
    """0.5: a struct.error in the MCAP recorder (a ROS 2 stamp's seconds are int32; MCAP's
    sequence is u32) and exit 1."""
    from mcap.reader import make_reader
    receiver = _receiver(tmp_path, record=str(tmp_path / "rx.mcap"))
    receiver.handle(_record(0))
    receiver.handle(_record(1, capture_ns=MAX_STAMP_NS + 1))                 # 2038-01-19T03:14:08Z
    receiver.handle(_record(2, capture_ns=2 ** 63 - 1))
    receiver.handle(_record(2 ** 40))
    receiver.handle(_record(2 ** 40 + 1, capture_ns=MAX_STAMP_NS))           # the last stamp it holds
    for sink in receiver.sinks:
        sink.close()
    receiver.jsonl.close()
    assert receiver.counts["records"] == 3 and receiver.counts["error:bad_header"] == 2
    lines = _lines(tmp_path)
    assert [line["ok"] for line in lines] == [True, False, False, True, True]
    assert "after 2038-01-19" in lines[1]["error"]
    with open(tmp_path / "rx.mcap", "rb") as f:
        images = [(message.sequence, message.log_time) for _, channel, message in make_reader(f).iter_messages()
                  if channel.topic.endswith("/image")]
    assert images == [(0, 1_700_000_000_000_000_000), (0, 1_700_000_000_000_000_000), (1, MAX_STAMP_NS)]


def test_a_sink_that_raises_counts_that_record_as_internal_and_the_stream_goes_on(tmp_path, caplog):
    receiver = _receiver(tmp_path)

    class Broken(Sink):
        def write(self, frame):
            raise KeyError("a bug in a sink")
    receiver.sinks = Sinks([Broken()])
    from surfpatch.daemon.checkpoint import Quarantine
    receiver.quarantine = Quarantine(tmp_path / "rx" / "quarantine", 1 << 20)
    receiver.log.propagate = True
    with caplog.at_level(logging.ERROR, logger="surfpatch.receiver"):
        receiver.handle(_record(0))
    receiver.sinks = Sinks([])
    receiver.handle(_record(1))
    receiver.jsonl.close()
    assert receiver.counts["error:internal"] == 1 and receiver.counts["records"] == 1
    logged = [record for record in caplog.records if record.exc_info]
    assert len(logged) == 1 and logged[0].exc_info[0] is KeyError and "internal" in logged[0].getMessage()
    assert [line["ok"] for line in _lines(tmp_path)] == [False, True]
    assert receiver.counts["quarantined"] == 1


@pytest.mark.parametrize("pitch", [1e-300, 1e-154, 1e154, 1e300])
def test_a_hostile_pitch_with_densify_is_that_records_failure(tmp_path, pitch):
    """0.5: ZeroDivisionError / OverflowError in the Laplace solve, and the receiver died."""
    receiver = _receiver(tmp_path, densify=3)
    grid = Grid(np.where(synthetic_frame(0) == 0, np.nan, synthetic_frame(0).astype(float)), pitch, 1.0)
    text = CompactCodec(1.0).encode(grid)
    from surfpatch.daemon.wire import pack_record
    receiver.handle(pack_record(text, sensor="cam0", seq=0, capture_ns=1, shape=grid.shape, codec=CONFIG))
    receiver.handle(_record(1))
    receiver.jsonl.close()
    assert receiver.counts["error:record_failed"] == 1 and receiver.counts["records"] == 1
    assert "outside 1e-100 .. 1e+100 mm" in _lines(tmp_path)[0]["error"]


def test_the_rays_of_many_cameras_stay_within_their_byte_limit(monkeypatch):
    """0.5 kept 8 cameras' rays whatever their size: 2.45 GB after 8 small records."""
    cache = camera_module.RaysCache(limit_bytes=3 * 640 * 480 * 16)
    monkeypatch.setattr(camera_module, "RAYS", cache)
    for index in range(8):
        camera = Camera(500.0 + index, 500.0, 319.5, 239.5, 640, 480, distortion=(0.1, -0.05, 0.0, 0.0, 0.01))
        x, y = camera.rays()
        assert x.shape == (480, 640)
        assert cache.bytes <= cache.limit_bytes
    assert cache.bytes == 3 * 640 * 480 * 16                 # the three most recent
    too_big = Camera(500.0, 500.0, 1000, 1000, 2000, 2000)
    assert too_big.rays()[0].shape == (2000, 2000) and cache.bytes <= cache.limit_bytes


def test_many_sensor_names_keep_a_bounded_number_of_decoders_and_grids(tmp_path):
    """0.5 kept a decoder and a frame for every sensor name: 120 names held 1 GB."""
    receiver = _receiver(tmp_path, **{"save-last": True})
    for index in range(2 * MAX_STREAMS):
        receiver.handle(_record(0, sensor=f"cam{index}"))
    receiver.jsonl.close()
    assert receiver.counts["records"] == 2 * MAX_STREAMS
    (files,) = receiver.sinks
    assert len(receiver.streams) == MAX_STREAMS and len(files.last.values()) == MAX_STREAMS
    assert files.last.values()[-1][0].sensor == f"cam{2 * MAX_STREAMS - 1}"


def test_the_pool_keeps_no_ordering_state_for_streams_with_nothing_pending():
    pipeline = Pipeline(2)
    try:
        for index in range(200):
            pipeline.submit(index, lambda ready: None, stream=f"sensor{index}")
        released = []
        deadline = time.monotonic() + 30
        while len(released) < 200 and time.monotonic() < deadline:
            released += list(pipeline.released())
            time.sleep(0.01)
        assert len(released) == 200 and pipeline.streams == 0
    finally:
        pipeline.close()


def test_metrics_survive_a_slowloris_that_evicts_clients_mid_batch():
    """0.5: with its connections full, a new one evicted a client that was ready in the
    same select batch; the thread died of a KeyError and every later scrape failed."""
    import socket
    import urllib.request

    from prometheus_client import CollectorRegistry, Counter

    from surfpatch.daemon.metrics import MetricsServer
    registry = CollectorRegistry()
    Counter("surfpatch_test_things", "things", registry=registry).inc()
    server = MetricsServer(registry, "127.0.0.1", 0, timeout_s=30, max_connections=8)
    slow = []
    try:
        for round_ in range(25):
            for _ in range(8):                   # more than it keeps: every accept evicts one
                sock = socket.create_connection(("127.0.0.1", server.port))
                sock.sendall(b"GET /metr")          # and never the rest
                slow.append(sock)
            for sock in slow[-16:]:
                try:
                    sock.sendall(b"i")               # ready to read in the same batch as the accepts
                except OSError:
                    pass
            time.sleep(0.01)
        assert server.alive
        text = urllib.request.urlopen(f"http://127.0.0.1:{server.port}/metrics", timeout=5).read().decode()
        assert "surfpatch_test_things_total 1.0" in text
    finally:
        for sock in slow:
            sock.close()
        server.shutdown()


def test_a_reload_says_which_changed_settings_need_a_restart(tmp_path, caplog):
    """0.5 ignored a changed setting that does not reload, without a word."""
    receiver = _receiver(tmp_path)
    fresh = cfg.resolve(cfg.RECEIVER_SETTINGS, {"connect": ["tcp://127.0.0.1:1"], "out": str(tmp_path / "rx"),
                                                "densify": 2, "workers": 4, "queue": 8}, environ={})
    receiver._reload_settings = lambda: fresh
    receiver.log.propagate = True
    with caplog.at_level(logging.WARNING, logger="surfpatch.receiver"):
        receiver.reload()
    receiver.jsonl.close()
    assert receiver.settings["densify"] == 2 and receiver.settings["workers"] == 2     # reloaded; kept
    warnings = [record.getMessage() for record in caplog.records if record.levelno == logging.WARNING]
    assert warnings == ["reload: workers, queue changed, and take effect only at a restart"]


@pytest.mark.parametrize("bound", ["1e-300", "1e-7"])
def test_a_bound_no_frame_can_be_coded_with_is_refused_at_start_and_at_reload(bound):
    """0.5 took --max-error 1e-300 (start, --check-config, reload), then every float frame failed."""
    with pytest.raises(cfg.ConfigError, match=r"max-error \(from --max-error\): must be 0 \(lossless\) or 1e-06"):
        cfg.resolve(cfg.ENCODER_SETTINGS, {"max-error": bound}, environ={})
    assert cfg.resolve(cfg.ENCODER_SETTINGS, {"max-error": "0"}, environ={})["max-error"] == 0


@pytest.mark.parametrize("acks", ['{"rx": Infinity}', '{"rx": 1e30}', '{"rx": 18446744073709551616}', '[1, 2]',
                                  '{"rx": true}', "{nope"])
def test_corrupt_spool_acks_are_moved_aside_and_reported(tmp_path, acks):
    """0.5: READY, then a crash at the first record (a seq past the wire's u64), a restart loop."""
    from surfpatch.daemon.spool import Spool
    spool = Spool.open(tmp_path / "spool")
    spool.append(b"one")
    spool.commit()
    spool.close()
    (tmp_path / "spool" / "acks.json").write_text(acks)
    spool = Spool.open(tmp_path / "spool")
    try:
        assert spool.acks == {} and spool.next_seq == 1
        assert len(spool.problems) == 1 and "acks.json" in spool.problems[0] and "moved aside" in spool.problems[0]
        assert (tmp_path / "spool" / "acks.json.bad").read_text() == acks
        assert spool.append(b"two") == 1
    finally:
        spool.close()


def test_a_segment_no_spool_issues_is_moved_aside_and_reported(tmp_path):
    from surfpatch.daemon.spool import Spool
    spool = Spool.open(tmp_path / "spool")
    spool.append(b"one")
    spool.commit()
    spool.close()
    (tmp_path / "spool" / ("9" * 25 + ".seg")).write_bytes(b"")
    spool = Spool.open(tmp_path / "spool")
    try:
        assert spool.next_seq == 1 and len(spool.problems) == 1 and "9" * 25 in spool.problems[0]
        assert (tmp_path / "spool" / ("9" * 25 + ".seg.bad")).exists()
    finally:
        spool.close()


def test_a_wall_clock_step_of_days_evicts_nothing_from_the_spool(tmp_path, monkeypatch):
    """0.5 aged records by the wall clock: an NTP correction of two days on a board
    without an RTC evicted 81 of 110 fresh records."""
    from surfpatch.daemon import spool as spool_module
    spool = spool_module.Spool.open(tmp_path / "spool", max_age_s=3600)
    try:
        for index in range(6):
            spool.append(b"record %d" % index)
            spool.commit()
            spool._roll = True                       # a segment each, so the oldest may go
        wall = time.time()
        monkeypatch.setattr(spool_module.time, "time", lambda: wall + 2 * 86400)
        assert spool.trim() == 0 and spool.counts["evicted"] == 0
        assert spool.trim(now_s=time.monotonic() + 3601) == 5          # really old: gone, counted
    finally:
        spool.close()


def test_a_chunk_is_held_to_its_size_before_it_is_decoded():
    """0.5 decoded a chunk before checking its shape: 230 bytes declaring 8192 x 8192
    allocated 0.9-1.3 GB in numcodecs and zarr."""
    import tracemalloc

    from surfpatch.arrays import compact_decode, compact_encode
    from surfpatch.storage import SurfpatchCompact
    flat = np.full((2048, 2048), 1000, np.uint16)
    record = compact_encode(flat, 1.0)
    assert len(record) < 2000
    tracemalloc.start()
    with pytest.raises(ValueError, match="declares 2048 x 2048 samples; more than the 1048576 allowed"):
        compact_decode(record, max_samples=1 << 20)
    with pytest.raises(ValueError, match="declares 2048 x 2048 samples; out holds 307200"):
        SurfpatchCompact().decode(record, out=np.empty((480, 640), np.uint16))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 1 << 20
    np.testing.assert_array_equal(compact_decode(record, dtype=np.uint16), flat)     # within the default limit


def test_a_compressed_depth_png_is_held_to_the_frame_bound_before_it_is_decoded():
    """0.5: a 329 KB compressedDepth PNG declaring 13000 x 13000 took replay to 1 GB (7.3
    GB as 32FC1).  A PNG's size is in its header: checked before its pixels are read."""
    import struct
    import zlib
    from types import SimpleNamespace

    from surfpatch import bags

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    png = (bags.PNG_MAGIC + chunk(b"IHDR", struct.pack(">IIBBBBB", 13000, 13000, 16, 0, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(b"\0" * 1000)) + chunk(b"IEND", b""))
    for fmt in ("16UC1; compressedDepth png", "32FC1; compressedDepth png"):
        message = SimpleNamespace(format=fmt, data=np.frombuffer(bytes(12) + png, np.uint8))
        with pytest.raises(bags.BadMessage) as caught:
            bags.compressed_depth(message, None)
        assert caught.value.reason == "oversize"


def test_realtime_replay_takes_a_stamp_that_jumps_as_a_new_start():
    """0.5 waited for a far-future stamp for ever (and sent everything after a stamp
    that went back as late as it could be)."""
    import threading

    import zmq

    from surfpatch.daemon.replay import open_publisher, publish_stream
    context = zmq.Context()
    publisher = open_publisher(context, "tcp://127.0.0.1:*")
    sub = context.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.connect(publisher.getsockopt(zmq.LAST_ENDPOINT).decode())
    base = 1_700_000_000_000_000_000
    future = base + 10 ** 9 * 86400 * 365 * 30
    stamps = [base, base + 50_000_000, future, future + 50_000_000, base - 10 ** 12, base - 10 ** 12 + 50_000_000]
    frames = [(synthetic_frame(0), {"capture_ns": stamp}) for stamp in stamps]
    result = {}
    thread = threading.Thread(target=lambda: result.update(publish_stream(publisher, frames, 30, "rec", 10,
                                                                          realtime=True, progress=False)))
    started = time.monotonic()
    thread.start()
    thread.join(30)
    try:
        assert not thread.is_alive() and time.monotonic() - started < 10
        assert result["frames_sent"] == 6 and result["stamp_jumps"] == 2
    finally:
        sub.close(linger=0)
        context.destroy(linger=0)


def test_the_quarantine_counts_what_it_takes_on_disk(tmp_path):
    """0.5 counted only the frames' bytes: --quarantine-max-mb 1 held 18.4 MiB."""
    from surfpatch.daemon.checkpoint import Quarantine
    quarantine = Quarantine(tmp_path / "q", 64 << 10)
    for seq in range(100):
        quarantine.keep([b"record.cam0", b"x", b"h", b"p" * 200], "bad_record", "why", 10 + seq, "cam0", seq)
    on_disk = sum(max(p.stat().st_size, p.stat().st_blocks * 512) for p in (tmp_path / "q").iterdir())
    assert on_disk <= 64 << 10 and quarantine.bytes == on_disk
    assert len(list((tmp_path / "q").glob("*.msg"))) == len(list((tmp_path / "q").glob("*.json")))


def test_a_live_receivers_log_rotates(tmp_path):
    from surfpatch.daemon.checkpoint import Checkpoint
    checkpoint = Checkpoint.open(tmp_path, reliable=False, max_log_bytes=1000)
    log = open(tmp_path / "frames.jsonl", "a", buffering=1)
    for index in range(100):
        log.write(json.dumps({"seq": index, "ok": True}) + "\n")
        log = checkpoint.rotated(log)
    log.close()
    assert (tmp_path / "frames.jsonl.1").stat().st_size <= 1100 and (tmp_path / "frames.jsonl").stat().st_size <= 1100


@pytest.mark.parametrize("unit", [1e300, 1e306])
def test_a_re_sealed_record_whose_unit_makes_infinite_depths_is_refused(unit):
    """A header edited and sealed again (its CRC made to match) decoded to infinities
    (1e306) or to depths no later stage can square (1e300)."""
    from surfpatch.codec import RecordError
    from surfpatch.codec.compact.header import dearmour, parse_compact_header, seal_record
    from surfpatch.codec.compact.header import VERSIONS
    grid = Grid(np.where(synthetic_frame(0) == 0, np.nan, synthetic_frame(0).astype(float)), 1.0, 1.0)
    first, armoured = CompactCodec(1.0).encode(grid).rstrip("\n").split("\n")
    header = parse_compact_header(first)
    payload = dearmour(armoured, VERSIONS[header.version], header.payload_bytes, "test")
    header.unit_mm = unit
    with pytest.raises(RecordError, match=r"are not depths \(beyond 1e\+15 mm\)"):
        CompactCodec(1.0).decode(seal_record(header, payload))


def test_one_frame_of_another_size_in_a_recording_is_skipped_and_counted(tmp_path):
    """0.5 stopped the whole replay on it, though one unreadable message is skipped."""
    from support import write_depth_bag
    from surfpatch.bags import DepthRecording
    frames = [synthetic_frame(0), synthetic_frame(1)[:24, :32].copy(), synthetic_frame(2)]
    path = write_depth_bag(tmp_path / "d.bag", "ros1", frames)
    with DepthRecording(path) as recording:
        got = [frame.depth_mm.shape for frame in recording.frames()]
    assert got == [(48, 64), (48, 64)] and recording.skipped.reasons == {"camera_size_mismatch": 1}


def test_a_ghost_that_said_hello_once_cannot_pin_a_full_spool(tmp_path):
    """0.5 (--allow-unauthenticated): one hello at seq 0, then silence, and the spool kept
    everything for it for --receiver-ttl-s (an hour): 1,081 of 1,257 frames dropped as
    spool_full.  A full spool gives a silent undeclared receiver live_s (5 s)."""
    from surfpatch.daemon.delivery import ReliableSender
    from surfpatch.daemon.spool import Spool
    from surfpatch.daemon.wire import NO_SEQ, pack_delivery, pack_parts

    class Wire:
        def send_multipart(self, frames, flags=0, copy=True):
            pass
    spool = Spool.open(tmp_path / "spool", max_bytes=4096)
    now = [0.0]
    sender = ReliableSender(Wire(), spool, ttl_s=3600, declared=["keeper"], clock=lambda: now[0])
    sender.handle([b"ghost-route"] + pack_delivery("hello", 0, NO_SEQ, 64, name="ghost"))
    now[0] = 6.0
    assert sender.expire() == []                                   # not full: the ghost has its hour
    for n in range(100):
        spool.append(pack_parts([b"record.cam0", b"surfpatch/1", b"h", b"p" * 100 + b"%d" % n]))
    spool.commit()
    assert spool.full()
    assert sender.expire() == ["ghost"] and "ghost" not in spool.acks
    assert "keeper" in spool.acks                                  # a declared receiver is kept for
    spool.close()


def test_the_receiver_says_what_it_holds(tmp_path):
    from prometheus_client import generate_latest
    from prometheus_client.parser import text_string_to_metric_families
    receiver = _receiver(tmp_path)
    for index in range(3):
        receiver.handle(_record(0, sensor=f"cam{index}"))
    receiver.jsonl.close()
    held = {sample.labels["what"]: sample.value
            for family in text_string_to_metric_families(generate_latest(receiver.registry).decode())
            for sample in family.samples if sample.name == "surfpatch_receiver_held"}
    assert held["stream_decoders"] == 3 and held["backlog_records"] == 0
    assert held["rays_cache_bytes"] == camera_module.rays_cache_bytes()


def test_a_spool_that_cannot_open_a_file_costs_a_turn_not_the_encoder(tmp_path, monkeypatch):
    """0.5: an idle TCP flood took the last descriptor, the spool's read raised
    'Too many open files' through the sender, and the encoder exited.  (A read of an
    older segment still needs a descriptor: test_reliable holds the rest to none.)"""
    import builtins
    import errno

    from surfpatch.daemon import spool as spool_module
    from surfpatch.daemon.delivery import ReliableSender
    from surfpatch.daemon.wire import NO_SEQ, pack_delivery, pack_parts
    bodies = [pack_parts([b"record.cam0", b"surfpatch/1", b"h", b"p%d" % n]) for n in range(5)]
    # Segments of two entries: the first records are in segments the spool holds no
    # reader for yet (the one being written is read through its own file).
    spool = spool_module.Spool.open(tmp_path / "spool", max_bytes=8 * 2 * (28 + len(bodies[0])))
    for body in bodies:
        spool.append(body)
    spool.commit()
    assert len(spool.segments) == 3
    sent, counted = [], []

    class Wire:
        def send_multipart(self, frames, flags=0, copy=True):
            sent.append(frames)
    sender = ReliableSender(Wire(), spool, count=lambda kind, reason, message=None, **f: counted.append(reason))
    sender.handle([b"route"] + pack_delivery("hello", 0, NO_SEQ, 64, name="rx"))
    real_open = builtins.open

    def no_descriptors(path, *args, **kwargs):
        if str(path).endswith(".seg"):
            raise OSError(errno.EMFILE, "Too many open files")
        return real_open(path, *args, **kwargs)
    monkeypatch.setattr(builtins, "open", no_descriptors)
    sender.pump()
    assert counted == ["spool_failed"]
    monkeypatch.setattr(builtins, "open", real_open)
    assert sender.pump() == 5                                    # the next turn sends them
    spool.close()


def test_the_daemons_raise_their_descriptor_limit():
    import subprocess
    import sys
    code = ("import resource; soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE); "
            "resource.setrlimit(resource.RLIMIT_NOFILE, (256, hard)); "
            "from surfpatch.daemon.lifecycle import raise_descriptor_limit; "
            "print(raise_descriptor_limit(), min(hard, 1 << 16) if hard != resource.RLIM_INFINITY else 1 << 16)")
    now, wanted = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert int(now) == int(wanted) >= 256


STRONG_DISTORTION = (-0.9, 0.5, 0.01, 0.01, -0.3)         # the red team's lens: it folds inside the image


def test_a_strongly_distorted_camera_gets_rays_where_they_exist_and_nan_beyond_its_fold():
    """0.5: 50 whole-image rounds (16.7 M pixels: 40 s, 1.9 GB); now each pixel stops on
    its own and a pixel no ray maps to is NaN, not the last iterate."""
    from surfpatch.codec.camera import distort
    n = 512
    camera = Camera(fx=0.4 * n, fy=0.4 * n, cx=n / 2, cy=n / 2, width=n, height=n, distortion=STRONG_DISTORTION)
    import tracemalloc
    Camera(**CAMERA, distortion=STRONG_DISTORTION).rays()         # the kernel loaded (its memory is not the rays')
    camera_module.RAYS.clear()
    tracemalloc.start()
    x, y = camera.rays()
    peak_bytes = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak_bytes < 16 * n * n + (1 << 20)                 # the rays themselves and no temporaries
    v, u = np.mgrid[0:n, 0:n].astype(float)
    x_d, y_d = (u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy
    has_ray = ~np.isnan(x)
    assert np.array_equal(has_ray, ~np.isnan(y)) and has_ray[n // 2, n // 2] and not has_ray[0, 0]
    # Radially, k1 = -0.9 folds at r = 0.70 (r_d = 0.45): no pixel beyond r_d 0.47 has a ray.
    r_d = np.hypot(x_d, y_d)
    assert not has_ray[r_d > 0.47].any() and has_ray[r_d < 0.40].all()
    back_x, back_y = distort(x[has_ray], y[has_ray], STRONG_DISTORTION)
    assert np.abs(back_x - x_d[has_ray]).max() * camera.fx < 1e-6
    assert np.abs(back_y - y_d[has_ray]).max() * camera.fy < 1e-6


def _camera_grid(n, distortion=()):
    camera = Camera(fx=0.8 * n, fy=0.8 * n, cx=n / 2, cy=n / 2, width=n, height=n, distortion=distortion)
    rows = np.arange(n)[:, None]
    return Grid(1000.0 + 0.1 * rows + 0.0 * np.arange(n)[None, :], 1.0, 1.0, camera=camera)


@pytest.mark.parametrize("suffix, bytes_per_sample", [(".ply", 120), (".obj", 120), (".pcd", 80)])
def test_a_sinks_memory_is_bounded_by_its_samples(tmp_path, suffix, bytes_per_sample):
    """0.5: a mesh of a 4096 x 4096 frame peaked at 6.5 GB (390 bytes a sample): whole-array
    passes over its 33 M triangles and the whole text held at once."""
    import tracemalloc

    from surfpatch.codec import save_grid
    grid = _camera_grid(600, (0.1, -0.05, 0.001, 0.001, 0.0))
    grid.camera.rays()                                          # the rays cache is not the sink's
    tracemalloc.start()
    save_grid(grid, tmp_path / f"frame{suffix}")
    peak_bytes = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak_bytes < bytes_per_sample * grid.z_mm.size
    assert (tmp_path / f"frame{suffix}").stat().st_size > 12 * grid.z_mm.size


def test_a_large_mesh_ticks_the_watchdog_as_it_is_written(tmp_path):
    from surfpatch.codec import save_grid
    from surfpatch.codec.meshtext import BLOCK
    ticks = []
    grid = _camera_grid(600)                                    # 360,000 samples, 717,602 triangles
    save_grid(grid, tmp_path / "frame.ply", progress=lambda: ticks.append(1))
    assert len(ticks) == 1 + -(-grid.z_mm.size // BLOCK) + -(-717_602 // BLOCK)    # header, vertices, faces


def test_a_grid_over_a_save_types_limit_fails_that_type_and_the_others_are_written(tmp_path, monkeypatch, caplog):
    from surfpatch.daemon import outputs
    monkeypatch.setitem(outputs.SAVE_MAX_SAMPLES, "obj", 47 * 64)            # one row short of the frame
    receiver = _receiver(tmp_path, save=["obj", "npy", "ply"])
    receiver.log.propagate = True
    receiver.handle(_record(0))
    receiver.handle(_record(1))
    receiver.jsonl.close()
    lines = _lines(tmp_path)
    assert receiver.counts["error:save_failed"] == 2
    assert all(line["ok"] for line in lines) and receiver.counts["records"] == 2     # the record itself is fine
    assert "--save obj: a grid of 3072 samples is over the 3008 this type is written for" in caplog.text
    assert sorted(p.name for p in (tmp_path / "rx").glob("cam0_*")) == [
        "cam0_00000000.npy", "cam0_00000000.ply", "cam0_00000001.npy", "cam0_00000001.ply"]


def test_a_receiver_given_a_scanners_frames_says_where_to_connect(tmp_path):
    """0.6 quarantined a scanner's frames as bad_topic with no hint that it was connected
    to the scanner's endpoint instead of the encoder's."""
    receiver = _receiver(tmp_path)
    receiver.handle(pack_frame(synthetic_frame(0), sensor="cam0", seq=0, capture_ns=1))
    receiver.handle(_record(1))
    receiver.jsonl.close()
    lines = _lines(tmp_path)
    assert receiver.counts["error:bad_topic"] == 1 and [line["ok"] for line in lines] == [False, True]
    assert "not frame messages; frames come from a scanner (or replay, or simulate): connect the receiver to the " \
           "encoder's --publish endpoint instead" in lines[0]["error"]


def test_a_scene_is_made_only_when_a_sink_shows_scenes():
    """Fusion offers its mesh every --fuse-every frames; the decimation that makes the
    scene runs only when a sink (the live view) takes scenes, once for all of them."""
    import numpy as np
    from surfpatch.daemon.sinks import Scene

    class Shows(Sink):
        shows_scenes = True

        def __init__(self):
            self.got = []

        def scene(self, scene):
            self.got.append(scene)

    made = []

    def make():
        made.append(1)
        return Scene(np.zeros((3, 3), np.float32), np.array([[0, 1, 2]], np.uint32), 7)

    maker, plain = Sink(), Sink()
    Sinks([maker, plain])
    maker.share_scene(make)
    assert made == []                                  # nobody shows scenes: never made
    first, second = Shows(), Shows()
    maker = Sink()
    Sinks([maker, plain, first, second])
    maker.share_scene(make)
    assert len(made) == 1 and first.got == second.got and first.got[0].stamp_ns == 7
    first.share_scene(make)                            # a sink is not shown its own scene
    assert len(made) == 2 and len(first.got) == 1 and len(second.got) == 2
