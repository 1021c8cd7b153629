"""The hostile-peer scenarios of benchmarks/fault_injection.py (issue 19): one message
that would stop, blind or mislead a daemon, against real processes, and what it cost.

* ``oversized_frame``: one frame over the encoder's --max-message-mb, then good frames;
* ``poison_record``: a record no --save png can hold, in a reliable stream;
* ``delivery_attacks``: a ghost that acks and leaves, hellos 10^9 and 2^64 - 2 ahead,
  a second connection claiming the live receiver's name;
* ``record_budget``: memory and time of the hostile records at the receiver (a flat
  4096 x 4096 wall at --densify 3, and records at the --max-samples budget);
* ``ready``: time from start to READY, warm kernel cache, both daemons (``ready_cold``:
  the encoder with an empty cache);
* ``encoder_restart``: frames lost across an encoder restart, SUB and PULL ingest;
* and the third round's (:mod:`contained`).
"""

import statistics
import time
import tracemalloc

import numpy as np
import zmq

from .contained import SCENARIOS as CONTAINED
from .contained import THIRD_ROUND
from .faultlib import Pacer, Scanner, frame, start_encoder, start_receiver, wait_delivered
from surfpatch.daemon.process import DaemonProcess
from surfpatch.daemon.wire import NO_SEQ, pack_delivery, pack_frame

__all__ = ["SCENARIOS", "render_hostile"]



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
        lines = wait_delivered(work["dir"] / "rx", 30)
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
        wait_delivered(work["dir"] / "rx", 30)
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
        lines = wait_delivered(work["dir"] / "rx", 150)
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
    from surfpatch.daemon.encoding import encode_frame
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
            lines = wait_delivered(work_mode["dir"] / "rx", frames, 10)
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
             "delivery_attacks": delivery_attacks, "record_budget": record_budget, "ready": ready,
             "ready_cold": ready_cold, "encoder_restart": encoder_restart, **CONTAINED}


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
