"""The third red-team round's scenarios (issue 27: every record bounded, every failure
contained), run by benchmarks/fault_injection.py through :mod:`hostile`:

* ``poison_headers``: header numbers no later stage could hold (2038 stamps, seqs past
  2^32, pitches of 1e-300 and 1e300) at a densifying, recording receiver;
* ``state_bombs``: eight large cameras and 120 sensor names at one receiver;
* ``metrics_slowloris``: slow half-requests at a receiver's /metrics, scraped meanwhile;
* ``decoder_bombs``: a tiny chunk declaring 8192 x 8192 at the array API and numcodecs;
* ``restored_spool``: the encoder's spool replaced by an older copy (a VM snapshot);
* ``descriptor_flood``: idle TCP connections past the encoder's descriptor limit;
* ``sink_cost``: time and memory of each --save type at the largest frame it takes,
  through a strongly distorted lens.
"""

import time
import tracemalloc

import numpy as np

from .faultlib import Sampler, Scanner, frame, free_port, kill, rss_kib, start_encoder, start_receiver, wait_delivered, \
    wait_for_count
from surfpatch.daemon.wire import pack_frame

__all__ = ["SCENARIOS", "THIRD_ROUND"]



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
        wait_delivered(rx, before)
        encoder.stop()
        shutil.copytree(work["dir"] / "spool", work["dir"] / "backup")
        encoder = start_encoder(work, scanner, log="encoder2.log")
        for seq in range(before, before + lost):
            scanner.sock.send_multipart(frame(seq))
        wait_delivered(rx, before + lost)
        encoder.stop()
        shutil.rmtree(work["dir"] / "spool")
        shutil.copytree(work["dir"] / "backup", work["dir"] / "spool")
        encoder = start_encoder(work, scanner, log="encoder3.log")
        for seq in range(1000, 1000 + after):
            scanner.sock.send_multipart(frame(seq))
            time.sleep(1 / 30)
        lines = wait_delivered(rx, before + lost + after)
        summary = encoder.stop()
        received = receiver.stop()
    finally:
        for daemon in (encoder, receiver):
            kill(daemon)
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
        wait_delivered(work["dir"] / "rx", 10)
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
        lines = wait_delivered(work["dir"] / "rx", frames, 30)
        alive = encoder.process.poll() is None
        summary = encoder.stop()
        received = receiver.stop()
    finally:
        for sock in flood:
            sock.close()
        for daemon in (encoder, receiver):
            kill(daemon)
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
        lines = wait_delivered(work["dir"] / "rx", good + 1)     # seq 2^40 is delivered (MCAP keeps its low 32 bits)
        alive = receiver.process.poll() is None
        received = receiver.stop()
        encoder.stop()
    finally:
        for daemon in (encoder, receiver):
            kill(daemon)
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
            kill(daemon)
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


SCENARIOS = {"poison_headers": poison_headers, "state_bombs": state_bombs, "metrics_slowloris": metrics_slowloris,
             "decoder_bombs": decoder_bombs, "restored_spool": restored_spool, "descriptor_flood": descriptor_flood,
             "sink_cost": sink_cost}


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
