"""Fault injection and hostile input against the daemons, on loopback: the figures of
issue 6.

    python -m benchmarks.fault_injection [--out results] [--only NAME,...] [--quick]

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

from .faultlib import (FPS, Pacer, SHAPE, render, Sampler, Scanner, delivered, frame, free_port, kill, rss_kib, settled_tally,
                     start_encoder, start_receiver, tally, wait_for_count)
from .hostile import SCENARIOS
from surfpatch.daemon.delivery import ReliableReceiver, ReliableSender
from surfpatch.daemon.process import DaemonProcess
from surfpatch.daemon.spool import ENTRY_MAGIC, Spool
from surfpatch.daemon.wire import SIGNATURE, WireError, pack_parts, pack_record, unpack, unpack_parts

REPO = Path(__file__).resolve().parents[1]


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

            def send_multipart(self, frames, flags=0, copy=True):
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
        **SCENARIOS,
    }
    chosen = [name for name in scenarios if not args.only or name in args.only.split(",")]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "reliability.json"
    results = json.loads(path.read_text()) if path.exists() and args.only else {}
    results["exposure"] = exposure()
    for name in chosen:
        work = {"dir": Path(tempfile.mkdtemp(prefix=f"surfpatch-{name}-")), "port": free_port()}
        print(f"{name} ...", file=sys.stderr, flush=True)
        started = time.monotonic()
        results[name] = scenarios[name](work)
        results[name]["elapsed_s"] = round(time.monotonic() - started, 1)
        print(f"{name}: {json.dumps(results[name])}", file=sys.stderr, flush=True)
        shutil.rmtree(work["dir"], ignore_errors=True)
        # Written after every scenario: a scenario that fails loses only itself.
        path.write_text(json.dumps(results, indent=1) + "\n")
        (out / "reliability.md").write_text(render(results))
    print(f"wrote {path} and reliability.md", file=sys.stderr)


if __name__ == "__main__":
    main()
