"""Paced publishing of depth frames, and `surfpatch replay` of recorded ones.

:func:`publish_stream` is the one paced publisher (the simulator's live mode uses it
too).  Frame i is due at start + i / fps on the monotonic clock: a late frame does not
push the later ones back, so the rate does not drift; frames sent more than half a
period after their slot are counted as late.  Two modes (:data:`PUBLISH_MODES`), as
the encoder's ``--ingest-mode`` takes them:

* ``pub``: a bound XPUB socket, for SUB ingest.  It first waits until a subscriber has
  subscribed, which XPUB reports, so no frame is lost to ZeroMQ's slow-joiner effect;
  a subscriber that falls behind loses frames (the encoder counts them).
* ``push``: a bound PUSH socket, for PULL ingest: nothing is lost.  A frame waits
  for the encoder to take it (a short send queue, :data:`PUSH_QUEUE` frames), so an
  encoder that pushes back, or restarts, slows the replay instead of dropping frames;
  one that takes nothing for ``wait_s`` ends it with an error.
"""

import sys
import time
from collections.abc import Iterable
from typing import TYPE_CHECKING, Any

from .wire import pack_frame

if TYPE_CHECKING:
    import zmq

__all__ = ["open_publisher", "publish_stream", "MAX_STAMP_STEP_S", "PUBLISH_MODES", "PUSH_QUEUE"]

PUBLISH_MODES = ("pub", "push")
#: Frames a PUSH socket queues before a send waits: back-pressure reaches the replay
#: within a few frames, and its memory stays a few frames (not SNDHWM's 1000).
PUSH_QUEUE = 4

#: With --realtime, the longest wait between two recorded stamps that is kept; a longer
#: one (or a stamp going back) is a jump, and the timeline starts again there.
MAX_STAMP_STEP_S = 10.0


def open_publisher(context: "zmq.Context[Any]", endpoint: str, mode: str = "pub",
                   wait_s: float = 10.0) -> "zmq.Socket[bytes]":
    """An XPUB (``mode`` pub) or PUSH (push) socket bound to ``endpoint``
    (``tcp://127.0.0.1:*`` picks a free port; the socket's ``last_endpoint`` says
    which).  A PUSH socket's sends, and its close, wait at most ``wait_s``."""
    import zmq
    if mode not in PUBLISH_MODES:
        raise ValueError(f"publish mode {mode!r}: choose {', '.join(PUBLISH_MODES)}")
    socket = context.socket(zmq.XPUB if mode == "pub" else zmq.PUSH)
    if mode == "pub":
        socket.setsockopt(zmq.LINGER, 2000)      # bounded: close never hangs
        socket.setsockopt(zmq.SNDHWM, 1000)
    else:
        # Lossless: what is queued at the end is still delivered, within wait_s.
        socket.setsockopt(zmq.LINGER, int(wait_s * 1000))
        socket.setsockopt(zmq.SNDHWM, PUSH_QUEUE)
        socket.setsockopt(zmq.SNDTIMEO, int(wait_s * 1000))
    try:
        socket.bind(endpoint)
    except zmq.ZMQError:
        socket.close(linger=0)
        raise
    return socket


def publish_stream(socket: "zmq.Socket[bytes]", frames: "Iterable[tuple[Any, dict[str, Any]]]", fps: float,
                   sensor_id: str = "sim0", wait_s: float = 10.0, total: "int | None" = None, progress: bool = True,
                   realtime: bool = False) -> "dict[str, Any]":
    """Publish ``frames``, an iterable of (depth array, header fields), at ``fps`` on a
    bound XPUB or PUSH ``socket`` (:func:`open_publisher`; closed at the end); return a
    summary dict.

    A frame whose fields hold ``capture_ns`` (a recording's stamp) keeps it; the others
    are stamped when sent.  With ``realtime`` the frames keep their recorded spacing
    (their ``capture_ns``) instead of ``fps``; a stamp that jumps (back, or ahead by
    more than :data:`MAX_STAMP_STEP_S`) starts the timeline again from its frame,
    counted as ``stamp_jumps`` (one far-future stamp held 0.5's replay for ever)."""
    import zmq
    endpoint = socket.getsockopt_string(zmq.LAST_ENDPOINT)
    try:
        if socket.type == zmq.XPUB:
            if socket.poll(int(wait_s * 1000), zmq.POLLIN) == 0:
                raise TimeoutError(f"{endpoint}: no subscriber within {wait_s:g} s")
            socket.recv()                         # the subscription message
        period_s = 1.0 / fps
        start = time.monotonic()
        sent, late, worst_late_ms, first_ns, previous_ns, jumps, anchor = 0, 0, 0.0, None, None, 0, start
        for index, (depth, fields) in enumerate(frames):
            fields = dict(fields)
            capture_ns = fields.pop("capture_ns", None)
            if realtime and capture_ns is not None:
                if previous_ns is None:
                    first_ns = capture_ns
                elif not 0 <= capture_ns - previous_ns <= MAX_STAMP_STEP_S * 1e9:
                    jumps += 1                    # sent now, and the timeline goes on from it
                    first_ns, anchor = capture_ns, time.monotonic()
                previous_ns = capture_ns
                due = anchor + (capture_ns - first_ns) / 1e9
            else:
                due = start + index * period_s
            now = time.monotonic()
            if now < due:
                time.sleep(due - now)
            elif now - due > period_s / 2:        # more than half a frame behind its slot
                late += 1
                worst_late_ms = max(worst_late_ms, 1e3 * (now - due))
            stamp_ns = time.time_ns() if capture_ns is None else capture_ns
            try:
                socket.send_multipart(pack_frame(depth, sensor=sensor_id, seq=index, capture_ns=stamp_ns, **fields),
                                      copy=False)
            except zmq.Again:                     # PUSH: no encoder took a frame for wait_s
                raise TimeoutError(f"{endpoint}: no encoder took frame {index} within {wait_s:g} s "
                                   f"({sent} sent)") from None
            sent += 1
            if progress and total and (sent % max(1, total // 10) == 0 or sent == total):
                print(f"sent {sent}/{total} frames", file=sys.stderr)
        elapsed = time.monotonic() - start
    finally:
        socket.close()
    return {"frames_sent": sent, "frames_late": late, "worst_late_ms": round(worst_late_ms, 1),
            **({"stamp_jumps": jumps} if realtime else {}),
            "elapsed_s": round(elapsed, 3),
            # N frames span N - 1 frame periods, from the first send to the last.
            "achieved_fps": round((sent - 1) / elapsed, 2) if sent > 1 and elapsed > 0 else None}
