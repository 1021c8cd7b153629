"""The hostile-peer scenarios of benchmarks/fault_injection.py (issue 19): one message
that would stop, blind or mislead a daemon, against real processes, and what it cost.

* ``oversized_frame``: one frame over the encoder's --max-message-mb, then good frames;
* ``poison_record``: a record no --save png can hold, in a reliable stream;
* ``delivery_attacks``: a ghost that acks and leaves, hellos 10^9 and 2^64 - 2 ahead,
  a second connection claiming the live receiver's name;
* ``poison_headers``: header numbers no later stage could hold (2038 stamps, seqs past
  2^32, pitches of 1e-300 and 1e300) at a densifying, recording receiver;
* ``state_bombs``: eight large cameras and 120 sensor names at one receiver;
* ``metrics_slowloris``: slow half-requests at a receiver's /metrics, scraped meanwhile;
* ``decoder_bombs``: a tiny chunk declaring 8192 x 8192 at the array API and numcodecs;
* ``restored_spool``: the encoder's spool replaced by an older copy (a VM snapshot);
* ``descriptor_flood``: idle TCP connections past the encoder's descriptor limit;
* ``record_budget``: memory and time of the hostile records at the receiver (a flat
  4096 x 4096 wall at --densify 3, and records at the --max-samples budget);
* ``sink_cost``: time and memory of each --save type at the largest frame it takes,
  through a strongly distorted lens;
* ``ready``: time from start to READY, warm kernel cache, both daemons (``ready_cold``:
  the encoder with an empty cache);
* ``encoder_restart``: frames lost across an encoder restart, SUB and PULL ingest.
"""

import statistics
import time
import tracemalloc

import numpy as np
import zmq

from faultlib import Pacer, Scanner, delivered, frame, start_encoder, start_receiver, wait_for_count
from surfpatch.daemon.process import DaemonProcess
from surfpatch.daemon.wire import NO_SEQ, pack_delivery, pack_frame

__all__ = ["SCENARIOS", "render_hostile"]


def _wait(out, count, timeout_s=60):
    """The delivery log once ``count`` records are in it (or the time is up)."""
    wait_for_count(out, count, timeout_s)
    return delivered(out)


def oversized_frame(work):
    scanner = Scanner()
    encoder = start_encoder(work, scanner, "live", extra=["--max-message-mb", "1"])
    try:
        scanner.sock.send_multipart(pack_frame(np.full((1024, 1024), 1000, np.uint16), sensor="cam0", seq=0,
                                               capture_ns=1))
        time.sleep(2)
        for seq in range(1, 26):
            scanner.sock.send_multipart(frame(seq))
        time.sleep(2)
        summary = encoder.stop()
    finally:
        encoder.kill()
        scanner.close()
    return {"injected": "one 2 MiB frame against --max-message-mb 1, then 25 good frames (PULL)",
            "sent": 25, "encoded": summary["records_out"], "errors": summary["errors"]}


def poison_record(work):
    scanner = Scanner()
    encoder = start_encoder(work, scanner)
    receiver = start_receiver(work, extra=["--save", "png"])
    try:
        negative = frame(0)
        depth = np.frombuffer(negative[3], np.uint16).reshape(120, 160).astype(np.float32) - 3000
        scanner.sock.send_multipart(pack_frame(depth, sensor="cam0", seq=0, capture_ns=time.time_ns()))
        for seq in range(1, 30):
            scanner.sock.send_multipart(frame(seq))
        lines = _wait(work["dir"] / "rx", 30)
        first = receiver.stop()
        again = start_receiver(work, log="receiver2.log", extra=["--save", "png"])
        time.sleep(2)
        second = again.stop()
    finally:
        for daemon in (encoder, receiver):
            daemon.kill()
        scanner.close()
    return {"injected": "a record of negative depths (no PNG holds it), then 29 good, reliable --save png",
            "sent": 30, "delivered": len({line["spool_seq"] for line in lines}),
            "quarantined": len(list((work["dir"] / "rx" / "quarantine").glob("*.msg"))),
            "receiver_errors": first["errors"], "resent_after_restart": second["records"]}


def delivery_attacks(work):
    scanner = Scanner()
    encoder = start_encoder(work, scanner, extra=["--receiver-ttl-s", "2"])
    receiver = start_receiver(work)
    context = zmq.Context()
    endpoint = f"tcp://127.0.0.1:{work['port']}"
    peers = []
    try:
        for seq in range(30):
            scanner.sock.send_multipart(frame(seq))
        _wait(work["dir"] / "rx", 30)
        epoch = int((work["dir"] / "spool" / "epoch").read_text(), 16)
        for kind, seq, name in (("hello", NO_SEQ, "ghost"), ("ack", 0, None), ("hello", 10 ** 9, "skip"),
                                ("hello", 2 ** 64 - 2, "overflow"), ("hello", 29, "rx1"), ("ack", 29, None)):
            if kind == "hello":
                peers.append(context.socket(zmq.DEALER))
                peers[-1].setsockopt(zmq.LINGER, 0)
                peers[-1].connect(endpoint)
            peers[-1].send_multipart(pack_delivery(kind, epoch if seq != NO_SEQ else 0, seq, 64, name=name))
        time.sleep(1)
        peers[0].close()                          # the ghost leaves
        for seq in range(30, 150):
            scanner.sock.send_multipart(frame(seq))
            time.sleep(1 / 30)
        lines = _wait(work["dir"] / "rx", 150)
        hijacker_got = sum(1 for _ in iter(lambda: peers[-1].poll(0), 0) if peers[-1].recv_multipart())
        summary = encoder.stop()
        received = receiver.stop()
    finally:
        for daemon in (encoder, receiver):
            daemon.kill()
        for peer in peers[1:]:
            peer.close()
        context.term()
        scanner.close()
    return {"injected": "ghost ack-and-leave, hellos 10^9 and 2^64 - 2 ahead, a hijacker claiming rx1",
            "sent": 150, "delivered": len({line["spool_seq"] for line in lines if line["ok"]}),
            "lost": 150 - len({line["spool_seq"] for line in lines if line["ok"]}),
            "encoder_errors": summary["errors"], "spool_acks": summary["spool"]["acks"],
            "hijacker_records": hijacker_got, "receiver_gap_seqs": received["delivery"]["gap_seqs"]}


def restored_spool(work, before=5, lost=10, after=15):
    """An encoder's spool replaced by a backup taken ``lost`` records earlier (a restored
    VM snapshot), then ``after`` new frames: the receiver, ahead of the restored spool,
    must take every new frame and say what happened (0.6 took 10 of 15 for duplicates)."""
    import shutil
    scanner = Scanner()
    receiver = encoder = None
    rx = work["dir"] / "rx"
    try:
        encoder = start_encoder(work, scanner)
        receiver = start_receiver(work)
        for seq in range(before):
            scanner.sock.send_multipart(frame(seq))
        _wait(rx, before)
        encoder.stop()
        shutil.copytree(work["dir"] / "spool", work["dir"] / "backup")
        encoder = start_encoder(work, scanner, log="encoder2.log")
        for seq in range(before, before + lost):
            scanner.sock.send_multipart(frame(seq))
        _wait(rx, before + lost)
        encoder.stop()
        shutil.rmtree(work["dir"] / "spool")
        shutil.copytree(work["dir"] / "backup", work["dir"] / "spool")
        encoder = start_encoder(work, scanner, log="encoder3.log")
        for seq in range(1000, 1000 + after):
            scanner.sock.send_multipart(frame(seq))
            time.sleep(1 / 30)
        lines = _wait(rx, before + lost + after)
        summary = encoder.stop()
        received = receiver.stop()
    finally:
        for daemon in (encoder, receiver):
            if daemon is not None:
                daemon.kill()
        scanner.close()
    new = {line["seq"] for line in lines if line.get("ok") and line.get("seq", 0) >= 1000}
    rollbacks = [line["error"] for line in lines if str(line.get("error", "")).startswith("rollback")]
    return {"injected": f"the spool restored from a copy {lost} records old, then {after} new frames",
            "new_sent": after, "new_delivered": len(new), "rollback_lines": rollbacks,
            "encoder_errors": summary["errors"], "receiver_delivery": received["delivery"]}


def descriptor_flood(work, limit=256, connections=1000, frames=150):
    """An idle TCP flood at a reliable encoder held to ``limit`` descriptors (0.5's
    encoder exited at 3,000 connections and a limit of 1,024): frames streamed while
    ``connections`` raw TCP connections are opened and held."""
    import os
    import resource
    import socket
    scanner = Scanner()
    encoder = receiver = None
    flood = []
    try:
        encoder = start_encoder(work, scanner)
        resource.prlimit(encoder.process.pid, resource.RLIMIT_NOFILE, (limit, limit))
        receiver = start_receiver(work)
        for seq in range(10):
            scanner.sock.send_multipart(frame(seq))
        _wait(work["dir"] / "rx", 10)
        for _ in range(connections):
            try:
                flood.append(socket.create_connection(("127.0.0.1", work["port"]), timeout=0.2))
            except OSError:
                pass                              # the listen backlog is full: the rest wait in SYN
        open_fds = []
        for seq in range(10, frames):
            scanner.sock.send_multipart(frame(seq))
            open_fds.append(len(os.listdir(f"/proc/{encoder.process.pid}/fd")))
            time.sleep(1 / 30)
        for sock in flood:
            sock.close()
        lines = _wait(work["dir"] / "rx", frames, 30)
        alive = encoder.process.poll() is None
        summary = encoder.stop()
        received = receiver.stop()
    finally:
        for sock in flood:
            sock.close()
        for daemon in (encoder, receiver):
            if daemon is not None:
                daemon.kill()
        scanner.close()
    return {"injected": f"{len(flood)} idle TCP connections at an encoder held to {limit} descriptors, "
                        f"{frames - 10} frames at 30 fps meanwhile", "sent": frames,
            "delivered": len({line["seq"] for line in lines if line.get("ok")}), "encoder_alive": alive,
            "encoder_open_fds_max": max(open_fds), "limit": limit,
            "encoder_errors": summary["errors"], "receiver_errors": received["errors"]}


def poison_headers(work, good=30):
    """Frames whose header numbers no later stage could hold, through a default reliable
    encoder to a receiver that densifies and records MCAP (0.5: each killed it, and the
    spool sent it again for ever), then good frames."""
    from faultlib import free_port
    scanner = Scanner()
    encoder = receiver = None
    z = np.rint(1500 + 2 * np.arange(120)[:, None] + np.zeros((1, 160))).astype(np.uint16)
    poisons = {"stamp after 2038-01-19": {"capture_ns": 2 ** 31 * 10 ** 9},
               "stamp 2^63 - 1 ns": {"capture_ns": 2 ** 63 - 1}, "seq 2^40": {"seq": 2 ** 40},
               "pitch 1e-300 mm": {"pitch_mm": (1e-300, 1e-300)}, "pitch 1e300 mm": {"pitch_mm": (1e300, 1e300)}}
    try:
        encoder = start_encoder(work, scanner)
        receiver = start_receiver(work, extra=["--densify", "3", "--record", str(work["dir"] / "rx.mcap"),
                                               "--metrics-port", str(free_port())])
        for index, fields in enumerate(poisons.values()):
            header = {"sensor": "cam0", "seq": index, "capture_ns": time.time_ns(), "pitch_mm": (1.0, 1.0), **fields}
            scanner.sock.send_multipart(pack_frame(z, **header))
        for seq in range(100, 100 + good):
            scanner.sock.send_multipart(frame(seq))
            time.sleep(1 / 30)
        lines = _wait(work["dir"] / "rx", good + 1)          # seq 2^40 is delivered (MCAP keeps its low 32 bits)
        alive = receiver.process.poll() is None
        received = receiver.stop()
        encoder.stop()
    finally:
        for daemon in (encoder, receiver):
            if daemon is not None:
                daemon.kill()
        scanner.close()
    return {"injected": ", ".join(poisons), "good_sent": good,
            "good_delivered": len({line["seq"] for line in lines
                                   if line.get("ok") and 100 <= line["seq"] < 100 + good}),
            "seq_2_40_delivered": any(line.get("ok") and line["seq"] == 2 ** 40 for line in lines),
            "receiver_alive": alive, "receiver_errors": received["errors"], "quarantined": received["quarantined"]}


def state_bombs(work, cameras=8, sensors=120, side=2896):
    """Memory that stays: ``cameras`` small records (flat walls) of ``side``-pixel
    frames (the encoder's default --max-samples) with a camera each, saved as PCD (0.5
    kept each camera's rays: 2.45 GB), then frames from ``sensors`` sensor names (0.5
    kept a decoder and a frame per name: 1 GB)."""
    from faultlib import Sampler, rss_kib
    scanner = Scanner()
    encoder = receiver = sampler = None
    try:
        encoder = start_encoder(work, scanner, "live", extra=["--max-message-mb", "64"])
        receiver = start_receiver(work, "live", extra=["--save", "pcd", "--keep-last", "1"])
        time.sleep(1)                                          # subscriptions settle
        sampler = Sampler(receiver.process.pid)
        start_kib = rss_kib(receiver.process.pid)
        wall = np.full((side, side), 1000, np.uint16)
        for index in range(cameras):
            camera = {"fx": 0.8 * side + index, "fy": 0.8 * side, "cx": side / 2, "cy": side / 2, "width": side,
                      "height": side, "distortion": [0.05, -0.01, 0.0, 0.0, 0.0]}
            scanner.sock.send_multipart(pack_frame(wall, sensor="cam0", seq=index, capture_ns=time.time_ns(),
                                                   camera=camera))
            wait_for_count(work["dir"] / "rx", index + 1, 60)
        after_cameras_kib = rss_kib(receiver.process.pid)
        for index in range(sensors):
            scanner.sock.send_multipart(frame(index, sensor=f"s{index:03d}"))
            time.sleep(1 / 60)
        wait_for_count(work["dir"] / "rx", cameras + sensors, 60)
        time.sleep(1)
        end_kib = rss_kib(receiver.process.pid)
        received = receiver.stop()
        encoder.stop()
    finally:
        if sampler is not None:
            sampler.stop.set()
        for daemon in (encoder, receiver):
            if daemon is not None:
                daemon.kill()
        scanner.close()
    return {"injected": f"{cameras} records of {side} x {side} walls with a camera each (--save pcd), then "
                        f"{sensors} sensor names", "records": received["records"], "errors": received["errors"],
            "rss_start_mb": round(start_kib / 1024), "rss_after_cameras_mb": round(after_cameras_kib / 1024),
            "rss_end_mb": round(end_kib / 1024), "rss_peak_mb": round(sampler.peak / 1024)}


def metrics_slowloris(work, slow=200, rounds=5):
    """``slow`` sockets at a receiver's /metrics, each sending half a request and
    nothing more, in ``rounds``; a scrape after each (0.5's metrics thread died of a
    KeyError at the first and every later scrape failed)."""
    import socket
    import urllib.request

    from faultlib import free_port
    port = free_port()
    receiver = start_receiver(work, "live", extra=["--metrics-port", str(port)])
    held, scrapes = [], []
    try:
        for _ in range(rounds):
            for _ in range(slow):
                try:
                    sock = socket.create_connection(("127.0.0.1", port), timeout=2)
                    sock.sendall(b"GET /metr")
                    held.append(sock)
                except OSError:
                    pass
            started = time.monotonic()
            try:
                text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
                answered = "surfpatch_receiver_received_bytes_total" in text
                scrapes.append((answered, round(time.monotonic() - started, 3)))
            except OSError:
                scrapes.append((False, round(time.monotonic() - started, 3)))
        alive = receiver.process.poll() is None
        receiver.stop()
    finally:
        for sock in held:
            sock.close()
        receiver.kill()
    return {"injected": f"{rounds} rounds of {slow} slow sockets at /metrics", "connections": len(held),
            "scrapes_ok": sum(ok for ok, _ in scrapes), "scrapes": len(scrapes),
            "slowest_scrape_s": max(seconds for _, seconds in scrapes), "receiver_alive": alive}


def decoder_bombs(work):
    """Time and Python-traced peak of a 230-byte compact chunk declaring 8192 x 8192
    (0.5: 0.9-1.3 GB before its shape was checked), through the array API and the
    numcodecs codec."""
    from surfpatch.arrays import compact_decode, compact_encode
    from surfpatch.storage import SurfpatchCompact
    record = compact_encode(np.full((8192, 8192), 1000, np.uint16), 1.0)
    cases = {}
    for label, decode in (("surfpatch.arrays.compact_decode", lambda: compact_decode(record)),
                          ("numcodecs SurfpatchCompact().decode, out=640 x 480",
                           lambda: SurfpatchCompact().decode(record, out=np.empty((480, 640), np.uint16)))):
        tracemalloc.start()
        started = time.perf_counter()
        try:
            decode()
            outcome = "decoded"
        except ValueError as exc:
            outcome = str(exc).split(";")[0][:80]
        elapsed = time.perf_counter() - started
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        cases[label] = {"outcome": outcome, "peak_kb": round(peak / 1024), "ms": round(elapsed * 1e3, 2)}
    return {"record_bytes": len(record), "cases": cases}


def _cost(record, m, method, budget):
    from surfpatch.daemon.receiver import reconstruct
    from surfpatch.daemon.wire import WireError
    tracemalloc.start()
    started = time.perf_counter()
    try:
        _, grid = reconstruct(record, densify_m=m, method=method, max_samples=budget)
        outcome = f"{grid.shape[0]} x {grid.shape[1]}"
    except WireError as exc:
        outcome = exc.reason
    elapsed = time.perf_counter() - started
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return {"outcome": outcome, "peak_mb": round(peak / 2 ** 20, 1), "seconds": round(elapsed, 3)}


def record_budget(work):
    from surfpatch.codec import profile_codec
    from surfpatch.daemon.encoder import encode_frame
    config = profile_codec("compact", max_error_mm=1.0).get_config()
    budget = 1 << 24

    def record_of(z):
        return encode_frame(pack_frame(z, sensor="cam0", seq=0, capture_ns=1), config)[0]

    wall = record_of(np.full((4096, 4096), 1000, np.uint16))
    noise = record_of(np.random.default_rng(0).integers(1, 60000, (2048, 4096)).astype(np.uint16))
    smooth = record_of((1000 + np.arange(1024)[:, None] + 50 * np.sin(np.arange(4096) / 40)[None, :])
                       .astype(np.uint16))
    cases = {}
    for label, record, m, method in (("flat 4096 x 4096 wall, --densify 3", wall, 3, "laplace"),
                                     ("flat 4096 x 4096 wall, no densify", wall, 0, "laplace"),
                                     ("noise 2048 x 4096, --densify 1 (laplace)", noise, 1, "laplace"),
                                     ("noise 2048 x 4096, --densify 1 (cubic)", noise, 1, "cubic"),
                                     ("relief 1024 x 4096, --densify 3 (laplace)", smooth, 3, "laplace"),
                                     ("relief 1024 x 4096, --densify 3 (cubic)", smooth, 3, "cubic")):
        cases[label] = {"record_bytes": len(record[3]), **_cost(record, m, method, budget)}
    return {"max_samples": budget, "cases": cases}


def sink_cost(work, distortion=(-0.9, 0.5, 0.01, 0.01, -0.3)):
    """Time and Python-traced peak of each --save type for the largest frame it takes:
    a flat wall seen through the red team's strongly distorted lens (its rays worked out
    first, once per camera, and measured apart)."""
    from surfpatch.codec import Camera, Grid
    from surfpatch.daemon.outputs import SAVE_FORMATS, SAVE_MAX_SAMPLES, SavedFiles
    from surfpatch.daemon.wire import Message
    largest = 1 << 24
    cases = {}
    for ext in ("rays",) + SAVE_FORMATS:
        side = int(SAVE_MAX_SAMPLES.get(ext, largest) ** 0.5)
        camera = Camera(fx=0.4 * side, fy=0.4 * side, cx=side / 2, cy=side / 2, width=side, height=side,
                        distortion=distortion, frame_id=f"sink_{ext}")
        grid = Grid(np.full((side, side), 1000.0), 1.0, 1.0, camera=camera)
        tracemalloc.start()
        started = time.perf_counter()
        if ext == "rays":
            camera.rays()
            failed = []
        else:
            camera.rays()                        # kept for the camera's next frame: not this sink's cost
            tracemalloc.reset_peak()
            started = time.perf_counter()
            message = Message("record", "sink", {"seq": 0}, b"")
            failed = SavedFiles(work["dir"]).write(message, grid, (ext,))
        elapsed = time.perf_counter() - started
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        samples = side * side
        cases[ext] = {"samples": samples, "seconds": round(elapsed, 2), "peak_mb": round(peak / 2 ** 20),
                      "us_per_sample": round(elapsed / samples * 1e6, 3), "bytes_per_sample": round(peak / samples),
                      "failed": [str(exc) for _, exc in failed]}
        for path in work["dir"].glob("sink_*"):
            path.unlink()
    return {"distortion": list(distortion), "cases": cases}


def ready(work, starts=5):
    scanner = Scanner()
    times = {"encoder": [], "receiver": []}
    try:
        for index in range(starts):
            started = time.monotonic()
            encoder = DaemonProcess(["encoder", "--ingest", scanner.endpoint, "--ingest-mode", "pull", "--publish",
                                     "tcp://127.0.0.1:*"], work["dir"] / f"encoder{index}.log")
            endpoint = encoder.wait_for("ready", 60)["publish"]
            times["encoder"].append(time.monotonic() - started)
            started = time.monotonic()
            receiver = DaemonProcess(["receiver", "--connect", endpoint], work["dir"] / f"receiver{index}.log")
            receiver.wait_for("ready", 60)
            times["receiver"].append(time.monotonic() - started)
            receiver.stop()
            encoder.stop()
    finally:
        scanner.close()
    return {name: {"median_s": round(statistics.median(t), 2), "max_s": round(max(t), 2)}
            for name, t in times.items()} | {"starts": starts}


def encoder_restart(work, frames=300, at=90):
    """Frames lost when the encoder restarts mid-stream (SIGTERM, then a new one at
    once), live delivery, SUB and PULL ingest, 30 fps."""
    out = {}
    for mode in ("sub", "pull"):
        work_mode = {"dir": work["dir"] / mode, "port": work["port"] + (1 if mode == "pull" else 0)}
        work_mode["dir"].mkdir()
        scanner = Scanner(zmq.PUB if mode == "sub" else zmq.PUSH)
        extra = ["--ingest-mode", mode]
        encoder = start_encoder(work_mode, scanner, "live", extra=extra)
        receiver = start_receiver(work_mode, "live")
        time.sleep(1)                                         # subscriptions settle
        pacer = Pacer(scanner, frames)
        try:
            while pacer.sent < at:
                time.sleep(0.01)
            started = time.monotonic()
            encoder.stop()
            encoder = start_encoder(work_mode, scanner, "live", extra=extra, log="encoder2.log")
            restart_s = time.monotonic() - started
            pacer.join()
            lines = _wait(work_mode["dir"] / "rx", frames, 10)
        finally:
            for daemon in (encoder, receiver):
                daemon.kill()
            scanner.close()
        got = len({line["seq"] for line in lines if line.get("ok")})
        out[mode] = {"sent": frames, "delivered": got, "lost": frames - got, "restart_s": round(restart_s, 2)}
    return {"injected": f"encoder SIGTERM after frame {at} of {frames} at 30 fps, a new one started at once", **out}


def ready_cold(work):
    """Time to READY with an empty kernel cache (every kernel compiled first)."""
    import os
    scanner = Scanner()
    environment = {**os.environ, "NUMBA_CACHE_DIR": str(work["dir"] / "empty-cache")}
    try:
        started = time.monotonic()
        encoder = DaemonProcess(["encoder", "--ingest", scanner.endpoint, "--ingest-mode", "pull", "--publish",
                                 "tcp://127.0.0.1:*"], work["dir"] / "encoder.log", env=environment)
        encoder.wait_for("ready", 300)
        cold = time.monotonic() - started
        encoder.stop()
    finally:
        scanner.close()
    return {"encoder_cold_s": round(cold, 1)}


SCENARIOS = {"oversized_frame": oversized_frame, "poison_record": poison_record,
             "delivery_attacks": delivery_attacks, "restored_spool": restored_spool, "record_budget": record_budget,
             "sink_cost": sink_cost, "descriptor_flood": descriptor_flood, "poison_headers": poison_headers,
             "state_bombs": state_bombs, "metrics_slowloris": metrics_slowloris, "decoder_bombs": decoder_bombs,
             "ready": ready, "ready_cold": ready_cold, "encoder_restart": encoder_restart}


#: The third red-team round's paragraphs of results/reliability.md, by scenario.
THIRD_ROUND = {
    "poison_headers": lambda r: (
        f"**Poison headers** ({r['injected']}) through a default reliable encoder to a receiver with --densify 3 "
        f"--record: {r['good_delivered']} of {r['good_sent']} good frames after them delivered, receiver still up: "
        f"{r['receiver_alive']}, receiver errors {r['receiver_errors']}, {r['quarantined']} quarantined; seq 2^40 "
        f"delivered: {r['seq_2_40_delivered']} (0.5: the first of them killed it)."),
    "state_bombs": lambda r: (
        f"**Memory that stays**: {r['injected']}: {r['records']} records, errors {r['errors']}; receiver RSS "
        f"{r['rss_start_mb']} MB at the start, {r['rss_after_cameras_mb']} MB after the cameras, {r['rss_end_mb']} MB "
        f"at the end, peak {r['rss_peak_mb']} MB (0.5: 2.45 GB after the cameras, 1 GB after the names; the unit's "
        "MemoryMax is 2G)."),
    "metrics_slowloris": lambda r: (
        f"**Metrics slowloris**: {r['injected']} ({r['connections']} connections made): {r['scrapes_ok']} of "
        f"{r['scrapes']} scrapes answered, the slowest in {r['slowest_scrape_s']} s; receiver still up: "
        f"{r['receiver_alive']} (0.5: the metrics thread died at the first)."),
    "decoder_bombs": lambda r: (
        f"**Decoder bombs**: a {r['record_bytes']}-byte compact chunk declaring 8192 x 8192: "
        + "; ".join(f"{label}: {c['outcome']} ({c['peak_kb']} KB traced, {c['ms']} ms)"
                    for label, c in r["cases"].items()) + " (0.5: 0.9-1.3 GB each)."),
    "restored_spool": lambda r: (
        f"**Restored spool**: {r['injected']}: {r['new_delivered']} of {r['new_sent']} new frames delivered (0.6: "
        f"5 of 15, the rest taken for duplicates); the receiver logged {r['rollback_lines']}; encoder errors "
        f"{r['encoder_errors']}; receiver delivery {r['receiver_delivery']}."),
    "descriptor_flood": lambda r: (
        f"**Descriptor flood**: {r['injected']}: the encoder held {r['encoder_open_fds_max']} of its {r['limit']} "
        f"descriptors at most; {r['delivered']} of {r['sent']} delivered, encoder still up: {r['encoder_alive']}, "
        f"encoder errors {r['encoder_errors']}, receiver errors {r['receiver_errors']} (0.6: 337 spool_failed "
        "turns; 0.5 exited)."),
}


def render_hostile(results):
    """The hostile-peer section of results/reliability.md."""
    lines = []
    r = results.get("oversized_frame")
    if r:
        lines += ["## Hostile peers and poison records", "",
                  f"**Oversized frame**: {r['injected']}: {r['encoded']} of {r['sent']} good frames encoded "
                  f"after it, errors {r['errors']} (the link was connected again).", ""]
    r = results.get("poison_record")
    if r:
        lines += [f"**Poison record**: {r['injected']}: {r['delivered']} of {r['sent']} delivered, "
                  f"{r['quarantined']} quarantined, receiver errors {r['receiver_errors']}; a restarted receiver "
                  f"was resent {r['resent_after_restart']} records (it had acknowledged the poison).", ""]
    r = results.get("delivery_attacks")
    if r:
        lines += [f"**Delivery attacks**: {r['injected']}: rx1 got {r['delivered']} of {r['sent']} "
                  f"({r['lost']} lost, {r['receiver_gap_seqs']} gap seqs), the hijacker {r['hijacker_records']} "
                  f"records; encoder errors {r['encoder_errors']}; spool acks at the end {r['spool_acks']} (the "
                  "ghost expired after --receiver-ttl-s 2).", ""]
    lines += [line for name, text in THIRD_ROUND.items() if results.get(name) for line in (text(results[name]), "")]
    r = results.get("record_budget")
    if r:
        lines += [f"**Memory and time per hostile record** at the receiver (--max-samples {r['max_samples']}; "
                  "Python-traced peak):", "", "| record | bytes | outcome | peak MB | seconds |", "|---|---|---|---|---|"]
        lines += [f"| {label} | {c['record_bytes']} | {c['outcome']} | {c['peak_mb']} | {c['seconds']} |"
                  for label, c in r["cases"].items()]
        lines.append("")
    r = results.get("sink_cost")
    if r:
        lines += ["**Sink cost** (`--save`, and the rays of a camera's first frame): a flat wall through a lens "
                  f"of distortion {tuple(r['distortion'])}, which folds inside the image (its pixels beyond the "
                  "fold get no ray), each type at the largest frame it takes (`SAVE_MAX_SAMPLES`; the others "
                  "up to --max-samples); seconds and Python-traced peak:", "",
                  "| output | samples | seconds | peak MB | us / sample | bytes / sample |",
                  "|---|---|---|---|---|---|"]
        lines += [f"| {ext} | {c['samples']} | {c['seconds']} | {c['peak_mb']} | {c['us_per_sample']} | "
                  f"{c['bytes_per_sample']} |" + (f" failed: {c['failed']}" if c["failed"] else "")
                  for ext, c in r["cases"].items()]
        lines.append("")
    r = results.get("ready")
    if r:
        cold = results.get("ready_cold", {}).get("encoder_cold_s")
        lines += [f"**Time to READY** (warm kernel cache, {r['starts']} starts): encoder median "
                  f"{r['encoder']['median_s']} s (max {r['encoder']['max_s']}), receiver median "
                  f"{r['receiver']['median_s']} s (max {r['receiver']['max_s']})"
                  + (f"; with an empty cache (every kernel compiled before READY) the encoder took {cold} s" if cold
                     else "") + ".", ""]
    r = results.get("encoder_restart")
    if r:
        lines += [f"**Encoder restart** ({r['injected']}, live delivery): SUB ingest lost {r['sub']['lost']} of "
                  f"{r['sub']['sent']} (restart {r['sub']['restart_s']} s, stop included), PULL ingest lost "
                  f"{r['pull']['lost']} of {r['pull']['sent']} (restart {r['pull']['restart_s']} s): the pushing "
                  "scanner's queue held its frames meanwhile.", ""]
    return lines
