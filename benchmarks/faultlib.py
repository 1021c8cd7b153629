"""What the fault-injection scenarios share (benchmarks/fault_injection.py): a paced
PUSH scanner, the daemons started with the scenarios' settings, the delivery log's
tally, an RSS sampler, and the report (:func:`render`)."""

import json
import socket
import threading
import time
from pathlib import Path

import numpy as np
import zmq

from surfpatch.daemon.process import DaemonProcess
from surfpatch.daemon.wire import pack_frame

FPS = 30
SHAPE = (120, 160)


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
        if "--curve-secret" not in extra:
            args += ["--allow-unauthenticated"]
    encoder = DaemonProcess(args, work["dir"] / log)
    encoder.wait_for("ready", 90)
    return encoder


def start_receiver(work, delivery="reliable", log="receiver.log", name="rx1", extra=()):
    args = ["receiver", "--connect", f"tcp://127.0.0.1:{work['port']}", "--delivery", delivery,
            "--out", str(work["dir"] / "rx"), *extra]
    if delivery == "reliable":                     # a name and credit apply only to reliable delivery
        args += ["--name", name, "--credit", "64"]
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


def wait_delivered(out, count, timeout_s=60):
    """The delivery log once ``count`` records are in it (or the time is up)."""
    wait_for_count(out, count, timeout_s)
    return delivered(out)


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
    from hostile import render_hostile
    lines += ["", *render_hostile(results)]
    return "\n".join(lines)
