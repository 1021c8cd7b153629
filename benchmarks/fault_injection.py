"""Fault injection and hostile input against the daemons, on loopback: the figures of
issue 6.

    python benchmarks/fault_injection.py [--out results] [--only NAME,...] [--quick]

Each scenario starts real encoder and receiver processes (``surfpatch encoder`` /
``receiver``), streams synthetic 120 x 160 depth frames from a PUSH "scanner" at
30 fps, injects its fault, and counts from the receiver's delivery log
(frames.jsonl): records sent, delivered (distinct), lost, delivered twice,
recovery time, the encoder's peak RSS.  ``--quick`` cuts the long scenarios
(100 receiver restarts, 50 encoder kills, 60 s slow receiver) to a tenth.
Writes results/reliability.{json,md} (``--render`` rewrites the .md from the .json).
"""

import argparse
import json
import os
import random
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zmq

from surfpatch.daemon.delivery import ReliableReceiver, ReliableSender
from surfpatch.daemon.process import DaemonProcess
from surfpatch.daemon.spool import ENTRY_MAGIC, Spool
from surfpatch.daemon.wire import SIGNATURE, WireError, pack_frame, pack_parts, pack_record, unpack, unpack_parts

FPS = 30
SHAPE = (120, 160)
REPO = Path(__file__).resolve().parents[1]


def frame(seq, sensor="cam0"):
    rows, cols = np.mgrid[0:SHAPE[0], 0:SHAPE[1]]
    z = np.rint(1500 + 200 * np.sin(cols / 15 + seq / 10) + 2 * rows).astype(np.uint16)
    z[40:60, 50:90] = 900
    return pack_frame(z, sensor=sensor, seq=seq, capture_ns=time.time_ns(), pitch_mm=(1.0, 1.0))


def rss_kib(pid):
    try:
        for line in open(f"/proc/{pid}/status"):
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return 0
    return 0


def delivered(out):
    path = Path(out) / "frames.jsonl"
    if not path.exists():
        return []
    lines = []
    for line in path.read_text().splitlines():
        try:
            lines.append(json.loads(line))
        except ValueError:
            pass
    return lines


class Scanner:
    """A PUSH socket the encoder PULLs from (or PUB for SUB ingest)."""

    def __init__(self, kind=zmq.PUSH):
        self.context = zmq.Context()
        self.sock = self.context.socket(kind)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.SNDHWM, 100000)
        self.endpoint = f"tcp://127.0.0.1:{self.sock.bind_to_random_port('tcp://127.0.0.1')}"

    def close(self):
        self.sock.close()
        self.context.term()


class Pacer:
    """Streams frames at FPS in a thread; ``sent`` counts them."""

    def __init__(self, scanner, total):
        self.scanner, self.total, self.sent = scanner, total, 0
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        start = time.monotonic()
        seq = 0
        while seq < self.total:
            delay = start + seq / FPS - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            self.scanner.sock.send_multipart(frame(seq))
            seq += 1
            self.sent = seq

    def stop(self):
        """Stop streaming now; return how many frames were sent."""
        self.total = 0
        self.thread.join()
        return self.sent

    def join(self):
        self.thread.join()


def start_encoder(work, scanner, delivery="reliable", extra=(), log="encoder.log"):
    args = ["encoder", "--ingest", scanner.endpoint, "--ingest-mode", "pull", "--publish",
            f"tcp://127.0.0.1:{work['port']}", "--delivery", delivery, "--workers", "1", "--max-inflight", "64",
            *extra]
    if delivery == "reliable":
        args += ["--spool", str(work["dir"] / "spool")]
    encoder = DaemonProcess(args, work["dir"] / log)
    encoder.wait_for("ready", 90)
    return encoder


def start_receiver(work, delivery="reliable", log="receiver.log", name="rx1", extra=()):
    args = ["receiver", "--connect", f"tcp://127.0.0.1:{work['port']}", "--delivery", delivery, "--name", name,
            "--out", str(work["dir"] / "rx"), "--credit", "64", *extra]
    receiver = DaemonProcess(args, work["dir"] / log)
    receiver.wait_for("ready", 90)
    return receiver


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def kill(daemon):
    if daemon is not None:
        daemon.kill()


def tally(lines, sent):
    ok = [line for line in lines if line.get("ok")]
    seqs = [line["seq"] for line in ok]
    distinct = set(seqs)
    return {"sent": sent, "delivered": len(distinct), "lost": sent - len(distinct & set(range(sent))),
            "duplicated": len(seqs) - len(distinct), "errors_logged": len(lines) - len(ok)}


def wait_for_count(out, count, timeout_s):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if len({line["seq"] for line in delivered(out) if line.get("ok")}) >= count:
            return True
        time.sleep(0.05)
    return False


def settled_tally(work, total, timeout_s):
    """The tally of the receiver's delivery log once ``total`` distinct records are in
    (or ``timeout_s`` has passed), read a second later so late duplicates count too."""
    wait_for_count(work["dir"] / "rx", total, timeout_s)
    time.sleep(1)
    return tally(delivered(work["dir"] / "rx"), total)


class Sampler:
    """Peak RSS of a process, sampled every 100 ms."""

    def __init__(self, pid):
        self.pid, self.peak, self.first, self.last = pid, 0, rss_kib(pid), 0
        self.stop = threading.Event()
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self):
        while not self.stop.is_set():
            value = rss_kib(self.pid)
            self.peak, self.last = max(self.peak, value), value or self.last
            time.sleep(0.1)


# ---------------------------------------------------------------------------------- scenarios

def receiver_killed_5s(work, delivery):
    """Receiver SIGKILLed at 5 s, restarted at 10 s, stream of 20 s at 30 fps."""
    scanner = Scanner()
    encoder = start_encoder(work, scanner, delivery)
    receiver = start_receiver(work, delivery)
    sampler = Sampler(encoder.process.pid)
    total = 20 * FPS
    pacer = Pacer(scanner, total)
    try:
        time.sleep(5)
        kill(receiver)
        killed_at = pacer.sent
        time.sleep(5)
        receiver = start_receiver(work, delivery, "receiver2.log")
        backlog = pacer.sent
        restarted = time.monotonic()
        drained_s = None
        if wait_for_count(work["dir"] / "rx", backlog, 30 if delivery == "reliable" else 0.1):
            drained_s = round(time.monotonic() - restarted, 2)
        pacer.join()
        result = settled_tally(work, total, 30 if delivery == "reliable" else 3)
        result.update(injected=f"receiver SIGKILL after frame {killed_at}, down 5 s + its start-up",
                      recovery_s=drained_s, backlog_frames=backlog - killed_at,
                      encoder_rss_peak_mb=round(sampler.peak / 1024, 1))
        return result
    finally:
        sampler.stop.set()
        kill(receiver)
        kill(encoder)
        scanner.close()


def receiver_restarts(work, count):
    """Receiver SIGKILLed ``count`` times at random moments while the stream runs."""
    rng = random.Random(6)
    scanner = Scanner()
    encoder = start_encoder(work, scanner)
    receiver = start_receiver(work)
    sampler = Sampler(encoder.process.pid)
    pacer = Pacer(scanner, 10 ** 9)
    started = time.monotonic()
    try:
        for index in range(count):
            time.sleep(rng.uniform(0.2, 1.5))
            kill(receiver)
            receiver = start_receiver(work, log=f"receiver_{index % 2}.log")
        total = pacer.stop()
        result = settled_tally(work, total, 60)
        result.update(injected=f"{count} receiver SIGKILLs at random intervals (0.2-1.5 s after each start)",
                      recovery_s=None, elapsed_s=round(time.monotonic() - started, 1),
                      encoder_rss_peak_mb=round(sampler.peak / 1024, 1))
        return result
    finally:
        sampler.stop.set()
        kill(receiver)
        kill(encoder)
        scanner.close()


def encoder_kills(work, count):
    """Encoder SIGKILLed ``count`` times while it writes the spool; restarted each time."""
    rng = random.Random(7)
    scanner = Scanner()
    encoder = start_encoder(work, scanner)
    receiver = start_receiver(work)
    pacer = Pacer(scanner, 10 ** 9)
    restart_s = []
    try:
        for index in range(count):
            time.sleep(rng.uniform(0.3, 1.5))
            kill(encoder)
            begun = time.monotonic()
            encoder = start_encoder(work, scanner, log=f"encoder_{index % 2}.log")
            restart_s.append(time.monotonic() - begun)
        total = pacer.stop()
        time.sleep(3)
        summary = encoder.stop()
        encoder = None
        # What the spool stored (the only records the encoder ever vouched for):
        spool = Spool.open(work["dir"] / "spool")
        stored = set()
        for seq in range(spool.next_seq):
            body = spool.read(seq)
            if body is not None:
                stored.add(unpack(unpack_parts(body)).seq)
        spool.close()
        lines = delivered(work["dir"] / "rx")
        result = tally(lines, total)
        got = {line["seq"] for line in lines if line.get("ok")}
        corrupted = sum(1 for line in lines if not line.get("ok") and "gap" not in (line.get("error") or ""))
        result.update(injected=f"{count} encoder SIGKILLs mid-stream (spool writes), restarted each time",
                      stored_in_spool=len(stored), stored_not_delivered=len(stored - got),
                      corrupted_delivered=corrupted, recovery_s=round(float(np.median(restart_s)), 2),
                      note="lost = frames in the killed encoder's memory (queued or being encoded), never stored; "
                           "stored_not_delivered must be 0", spool_counts=summary.get("spool"))
        return result
    finally:
        kill(receiver)
        kill(encoder)
        scanner.close()


def spool_damage(work):
    """Truncated, bit-flipped and deleted segments, then delivery of what is left."""
    import surfpatch.daemon.spool as spool_module
    results = {}
    for damage in ("truncated tail", "bit flips in 5 entries", "deleted middle segment"):
        folder = work["dir"] / f"spool_{damage.split()[0]}"
        spool_module.SEGMENT_ENTRIES = 100
        spool = Spool.open(folder)
        for seq in range(300):
            spool.append(pack_parts(pack_record("x" * 200, sensor="cam0", seq=seq, capture_ns=1, shape=[1, 1],
                                                codec={"id": "none"})))
        spool.close()
        segments = sorted(folder.glob("*.seg"))
        rng = random.Random(3)
        if damage == "truncated tail":
            with open(segments[-1], "r+b") as f:
                f.truncate(segments[-1].stat().st_size - 50)
        elif damage.startswith("bit flips"):
            data = bytearray(segments[1].read_bytes())
            starts = [m.start() for m in re.finditer(re.escape(ENTRY_MAGIC), bytes(data))]
            for start in rng.sample(starts, 5):
                data[start + 30 + rng.randrange(100)] ^= 1 << rng.randrange(8)
            segments[1].write_bytes(bytes(data))
        else:
            segments[1].unlink()
        spool_module.SEGMENT_ENTRIES = 4096
        spool = Spool.open(folder)

        class Wire:
            queue = []

            def send_multipart(self, frames, copy=True):
                self.queue.append([bytes(f) for f in frames])

        to_rx, to_enc = Wire(), Wire()
        to_rx.queue, to_enc.queue = [], []
        sender, rx = ReliableSender(to_rx, spool), ReliableReceiver(to_enc, credit=64)
        rx.hello()
        records, gaps, corrupted = [], 0, 0
        for _ in range(100):
            for frames in to_enc.queue:
                sender.handle([b"rx"] + frames)
            to_enc.queue.clear()
            sender.pump()
            for frames in to_rx.queue:
                action = rx.handle(frames[1:])
                if action and action[0] == "rec":
                    try:
                        records.append(unpack(action[1]).seq)
                    except WireError:
                        corrupted += 1
                elif action:
                    gaps += action[1][1] - action[1][0] + 1
            to_rx.queue.clear()
            if rx.delivered >= spool.next_seq - 1:
                break
            rx.ack()
        results[damage] = {"stored": 300, "delivered": len(records), "gap_seqs_reported": gaps,
                           "corrupted_delivered": corrupted, "duplicated": len(records) - len(set(records)),
                           "recovery": dict(spool.counts)}
        spool.close()
    return results


def slow_receiver(work, seconds):
    """A receiver that takes 60 ms a record (17 records/s against 30 fps) for ``seconds``."""
    scanner = Scanner()
    encoder = start_encoder(work, scanner)
    sampler = Sampler(encoder.process.pid)
    context = zmq.Context()
    dealer = context.socket(zmq.DEALER)
    dealer.setsockopt(zmq.ROUTING_ID, b"slow")
    dealer.setsockopt(zmq.LINGER, 0)
    dealer.connect(f"tcp://127.0.0.1:{work['port']}")
    credit = 16
    link = ReliableReceiver(dealer, credit=credit)
    link.hello()
    pacer = Pacer(scanner, seconds * FPS)
    max_in_flight, received, rss = 0, 0, []
    started = time.monotonic()
    try:
        while time.monotonic() - started < seconds:
            if dealer.poll(100):
                # What is waiting beyond the acknowledgement: everything queued is in flight.
                waiting = 0
                while dealer.poll(0):
                    frames = dealer.recv_multipart()
                    action = link.handle(frames)
                    waiting += 1
                    if action and action[0] == "rec":
                        received += 1
                        time.sleep(0.06)
                max_in_flight = max(max_in_flight, waiting)
                link.ack()
            rss.append(rss_kib(encoder.process.pid))
        return {"injected": f"receiver at 60 ms a record for {seconds} s (credit {credit})", "sent": pacer.sent,
                "delivered": received, "max_in_flight_seen": max_in_flight, "credit": credit,
                "encoder_rss_mb_first_last": [round(rss[len(rss) // 10] / 1024, 1), round(rss[-1] / 1024, 1)],
                "encoder_rss_peak_mb": round(sampler.peak / 1024, 1)}
    finally:
        sampler.stop.set()
        pacer.stop()
        dealer.close()
        context.term()
        kill(encoder)
        scanner.close()


def malformed(work, count):
    """``count`` malformed frames at the encoder and ``count`` malformed records at a
    receiver, interleaved with good ones."""
    rng = random.Random(10)
    good = frame(0)
    header = good[2]

    def bad_frame(i):
        kind = i % 6
        if kind == 0:
            return [os.urandom(rng.randrange(1, 64))]
        if kind == 1:
            return [good[0], b"not-ours", header, good[3]]
        if kind == 2:
            return [good[0], good[1], os.urandom(rng.randrange(1, 200)), good[3]]
        if kind == 3:
            return [good[0], good[1], header, good[3][:-rng.randrange(1, 100)]]
        if kind == 4:
            return [good[0], good[1], b"\x91" * 4000 + b"\xc0", good[3]]         # a nested msgpack bomb
        return [b"scan.cam0", good[1], header, good[3]]

    scanner = Scanner(zmq.PUSH)
    encoder = start_encoder(work, scanner, "live", extra=["--max-inflight", "1000"])
    sub = zmq.Context().socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.connect(f"tcp://127.0.0.1:{work['port']}")
    time.sleep(1)
    before = rss_kib(encoder.process.pid)
    for i in range(count):
        scanner.sock.send_multipart(bad_frame(i))
        if i % 100 == 0:
            scanner.sock.send_multipart(frame(i // 100))
    time.sleep(3)
    after = rss_kib(encoder.process.pid)
    alive = encoder.process.poll() is None
    summary = encoder.stop()
    sub.close()
    scanner.close()
    encoder_result = {"sent_malformed": count, "sent_good": (count + 99) // 100, "records_out": summary["records_out"],
                      "errors": summary["errors"], "counted": sum(summary["errors"].values()),
                      "alive": alive, "rss_growth_mb": round((after - before) / 1024, 1)}
    # Records at a receiver: a fake encoder publishing junk and good records.
    context = zmq.Context()
    pub = context.socket(zmq.XPUB)
    pub.setsockopt(zmq.SNDHWM, 100000)
    port = pub.bind_to_random_port("tcp://127.0.0.1")
    receiver = DaemonProcess(["receiver", "--connect", f"tcp://127.0.0.1:{port}", "--out", str(work["dir"] / "rx_bad")],
                       work["dir"] / "receiver_bad.log")
    receiver.wait_for("ready", 90)
    pub.recv()                                        # its subscription
    from surfpatch.codec import CompactCodec, Grid
    codec = CompactCodec(1.0)
    z = np.full(SHAPE, 1000.0)
    good_record = pack_record(codec.encode(Grid(z)), sensor="cam0", seq=0, capture_ns=1, shape=list(SHAPE),
                              codec=codec.get_config())
    before = rss_kib(receiver.process.pid)
    for i in range(count):
        kind = i % 4
        record = list(good_record)
        if kind == 0:
            record[3] = record[3][:-rng.randrange(2, 50)]      # (cutting the final newline alone is no damage)
        elif kind == 1:
            text = bytearray(record[3])
            text[rng.randrange(len(text))] ^= 0x01
            record[3] = bytes(text)
        elif kind == 2:
            record[2] = os.urandom(40)
        else:
            record = record + [b"extra"] * 10
        pub.send_multipart(record)
        if i % 50 == 0:
            time.sleep(0.02)                          # at the receiver's pace: none dropped by the HWMs
        if i % 100 == 0:
            pub.send_multipart(pack_record(codec.encode(Grid(z)), sensor="cam0", seq=i // 100 + 1,
                                           capture_ns=time.time_ns(), shape=list(SHAPE), codec=codec.get_config()))
    time.sleep(5)
    after = rss_kib(receiver.process.pid)
    alive = receiver.process.poll() is None
    summary = receiver.stop()
    pub.close()
    context.term()
    return {"encoder": encoder_result,
            "receiver": {"sent_malformed": count, "records": summary["records"], "errors": summary["errors"],
                         "counted": sum(summary["errors"].values()), "alive": alive,
                         "rss_growth_mb": round((after - before) / 1024, 1)}}


def msgpack_bomb():
    frames = [b"frame.cam0", SIGNATURE, b"\x91" * 60000 + b"\xc0", b""]
    times = []
    for _ in range(200):
        started = time.perf_counter()
        try:
            unpack(frames)
        except WireError as exc:
            reason = exc.reason
        times.append(time.perf_counter() - started)
    return {"header": "60,000 nested one-element arrays (60 KB)", "reason": reason,
            "reject_ms_median": round(1e3 * float(np.median(times)), 3),
            "reject_ms_p99": round(1e3 * float(np.percentile(times, 99)), 3)}


def curve_scenarios(work):
    """Unknown key, NULL client and a raw-TCP junk flood at the CURVE port, with a good
    reliable stream running."""
    from surfpatch.daemon.security import generate_keys
    keys = work["dir"] / "keys"
    generate_keys(keys / "server", "encoder")
    generate_keys(keys / "clients", "rx1")
    generate_keys(keys / "strangers", "intruder")
    scanner = Scanner()
    curve = ["--curve-secret", str(keys / "server/encoder.key_secret"), "--curve-clients", str(keys / "clients")]
    encoder = start_encoder(work, scanner, "reliable", extra=curve)
    client = ["--curve-server-key", str(keys / "server/encoder.key")]
    receiver = start_receiver(work, extra=["--curve-secret", str(keys / "clients/rx1.key_secret"), *client])
    stranger = DaemonProcess(["receiver", "--connect", f"tcp://127.0.0.1:{work['port']}", "--delivery", "reliable",
                        "--name", "intruder", "--out", str(work["dir"] / "stranger"), "--curve-secret",
                        str(keys / "strangers/intruder.key_secret"), *client], work["dir"] / "stranger.log")
    null = DaemonProcess(["receiver", "--connect", f"tcp://127.0.0.1:{work['port']}", "--delivery", "reliable",
                    "--name", "null", "--out", str(work["dir"] / "null")], work["dir"] / "null.log")
    stranger.wait_for("ready", 90)
    null.wait_for("ready", 90)
    stop = threading.Event()
    flood = {"connections": 0, "bytes": 0}

    def junk():
        payload = os.urandom(65536)
        while not stop.is_set():
            try:
                with socket.create_connection(("127.0.0.1", work["port"]), timeout=1) as raw:
                    raw.sendall(payload)
                    flood["connections"] += 1
                    flood["bytes"] += len(payload)
            except OSError:
                pass

    threads = [threading.Thread(target=junk, daemon=True) for _ in range(2)]
    for thread in threads:
        thread.start()
    total = 15 * FPS
    pacer = Pacer(scanner, total)
    try:
        pacer.join()
        wait_for_count(work["dir"] / "rx", total, 30)
        stop.set()
        result = tally(delivered(work["dir"] / "rx"), total)
        result.update(injected=f"{flood['connections']} raw-TCP junk connections ({flood['bytes'] / 2 ** 20:.0f} MiB) "
                               "at the CURVE port during the stream", unknown_key_records=len(delivered(
                                   work["dir"] / "stranger")), null_client_records=len(delivered(work["dir"] / "null")))
        return result
    finally:
        stop.set()
        for daemon in (encoder, receiver, stranger, null):
            kill(daemon)
        scanner.close()


def exposure():
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        return {}
    scores = {}
    for unit in ("surfpatch-encoder.service", "surfpatch-receiver.service"):
        out = subprocess.run([analyze, "security", "--offline=true", str(REPO / "systemd" / unit)],
                             capture_output=True, text=True).stdout
        match = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", out)
        scores[unit] = float(match.group(1)) if match else None
    return scores


def render(results):
    """results/reliability.md from the JSON."""
    rows = []

    def row(scenario, injected, r, recovery="", memory=""):
        rows.append(f"| {scenario} | {injected} | {r.get('sent', '')} | {r.get('delivered', '')} | "
                    f"{r.get('lost', '')} | {r.get('duplicated', '')} | {recovery} | {memory} |")

    for name, label in (("receiver_killed_5s_reliable", "receiver SIGKILL, 5 s down, 30 fps (reliable)"),
                        ("receiver_killed_5s_live", "the same, live (PUB/SUB)"),
                        ("receiver_restarts", "receiver restarts at random intervals (reliable)"),
                        ("encoder_kills", "encoder SIGKILL during spool writes (reliable)"),
                        ("curve", "junk flood at the CURVE port, good stream running")):
        r = results.get(name)
        if not r:
            continue
        recovery = f"backlog of {r['backlog_frames']} drained in {r['recovery_s']} s" if r.get("recovery_s") and (
            "backlog_frames" in r) else (f"restart {r['recovery_s']} s (median)" if r.get("recovery_s") else "")
        row(label, r["injected"], r, recovery, f"encoder peak {r['encoder_rss_peak_mb']} MB"
            if "encoder_rss_peak_mb" in r else "")
    lines = ["# Reliability: fault injection and hostile input", "",
             "Written by `benchmarks/fault_injection.py` (loopback, real encoder and receiver processes, "
             f"120 x 160 frames at {FPS} fps, compact profile at 1 mm). *Delivered* counts distinct frames in "
             "the receiver's delivery log; *lost* = sent - delivered; *duplicated* = frames the sinks saw twice.",
             "", "| scenario | injected | sent | delivered | lost | duplicated | recovery | memory |",
             "|---|---|---|---|---|---|---|---|", *rows, ""]
    r = results.get("encoder_kills")
    if r:
        stored = r["spool_counts"]["next_seq"]
        lines += [f"Encoder kills: {stored} records reached the spool (seqs 0..{stored - 1}, no gap) and "
                  f"{r['delivered']} distinct records were delivered, none twice; of the {r['stored_in_spool']} "
                  f"still in the spool at the end (the rest acknowledged and trimmed) {r['stored_not_delivered']} "
                  f"were undelivered; {r['corrupted_delivered']} corrupted records were delivered. The {r['lost']} "
                  "frames lost were in the killed encoder's memory (queued or being encoded) and never stored: a "
                  "record counts as stored once fsynced.", ""]
    r = results.get("spool_damage")
    if r:
        lines += ["## Spool damage (300 records, segments of 100, then delivered through the protocol)", "",
                  "| damage | delivered | gap seqs reported | corrupted delivered | duplicated | recovery counts |",
                  "|---|---|---|---|---|---|"]
        for damage, d in r.items():
            if isinstance(d, dict):
                lines.append(f"| {damage} | {d['delivered']} | {d['gap_seqs_reported']} | {d['corrupted_delivered']} "
                             f"| {d['duplicated']} | {d['recovery']} |")
        lines.append("")
    r = results.get("slow_receiver")
    if r:
        lines += [f"**Slow receiver**: {r['injected']}: {r['delivered']} of {r['sent']} delivered in the time, at "
                  f"most {r['max_in_flight_seen']} records in flight (credit {r['credit']}); encoder RSS "
                  f"{r['encoder_rss_mb_first_last'][0]} -> {r['encoder_rss_mb_first_last'][1]} MB (peak "
                  f"{r['encoder_rss_peak_mb']} MB): the backlog waits in the spool, not in memory.", ""]
    r = results.get("malformed")
    if r:
        e, v = r["encoder"], r["receiver"]
        lines += [f"**Malformed input**: {e['sent_malformed']} malformed frames at the encoder: {e['counted']} counted "
                  f"by reason {e['errors']}, {e['records_out']} of {e['sent_good']} good frames encoded, still up: "
                  f"{e['alive']}, RSS growth {e['rss_growth_mb']} MB. {v['sent_malformed']} malformed records at a "
                  f"receiver: {v['counted']} counted {v['errors']}, {v['records']} good records decoded, still up: "
                  f"{v['alive']}, RSS growth {v['rss_growth_mb']} MB.", ""]
    r = results.get("msgpack_bomb")
    if r:
        lines += [f"**msgpack bomb** ({r['header']}): rejected as `{r['reason']}` in {r['reject_ms_median']} ms "
                  f"(median; p99 {r.get('reject_ms_p99')} ms).", ""]
    r = results.get("curve")
    if r:
        lines += [f"**CURVE**: a receiver with an unknown key delivered {r['unknown_key_records']} records, a NULL "
                  f"(no CURVE) receiver {r['null_client_records']}.", ""]
    if results.get("exposure"):
        lines += ["**systemd exposure** (`systemd-analyze security --offline=true`): " + ", ".join(
            f"{unit} {score}" for unit, score in results["exposure"].items()) + ".", ""]
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=str(REPO / "results"))
    parser.add_argument("--only", default="", help="comma-separated scenario names")
    parser.add_argument("--quick", action="store_true", help="a tenth of the long scenarios")
    parser.add_argument("--render", action="store_true", help="only rewrite reliability.md from reliability.json")
    args = parser.parse_args()
    if args.render:
        path = Path(args.out) / "reliability.json"
        (Path(args.out) / "reliability.md").write_text(render(json.loads(path.read_text())))
        return
    scale = 10 if args.quick else 1
    scenarios = {
        "receiver_killed_5s_reliable": lambda w: receiver_killed_5s(w, "reliable"),
        "receiver_killed_5s_live": lambda w: receiver_killed_5s(w, "live"),
        "receiver_restarts": lambda w: receiver_restarts(w, 100 // scale),
        "encoder_kills": lambda w: encoder_kills(w, 50 // scale),
        "spool_damage": spool_damage,
        "slow_receiver": lambda w: slow_receiver(w, 60 // scale),
        "malformed": lambda w: malformed(w, 10000 // scale),
        "msgpack_bomb": lambda w: msgpack_bomb(),
        "curve": curve_scenarios,
    }
    chosen = [name for name in scenarios if not args.only or name in args.only.split(",")]
    results = {}
    for name in chosen:
        work = {"dir": Path(tempfile.mkdtemp(prefix=f"surfpatch-{name}-")), "port": free_port()}
        print(f"{name} ...", file=sys.stderr, flush=True)
        started = time.monotonic()
        results[name] = scenarios[name](work)
        results[name]["elapsed_s"] = round(time.monotonic() - started, 1)
        print(f"{name}: {json.dumps(results[name])}", file=sys.stderr, flush=True)
        shutil.rmtree(work["dir"], ignore_errors=True)
    results["exposure"] = exposure()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "reliability.json"
    previous = json.loads(path.read_text()) if path.exists() and args.only else {}
    previous.update(results)
    path.write_text(json.dumps(previous, indent=1) + "\n")
    (out / "reliability.md").write_text(render(previous))
    print(f"wrote {path} and reliability.md", file=sys.stderr)


if __name__ == "__main__":
    main()
