"""The encoder's pure step and its workers: :func:`encode_frame` (a frame message in, a
record message out, in its sensor's stream of a :class:`StreamTable`) and
:func:`worker_loop`, the loop each worker of the encoder's pool (:mod:`.pool`) runs.
The workers and the tests call :func:`encode_frame` directly."""

import time
from collections.abc import Callable, Sequence
from typing import Any

import msgpack

from surfpatch.codec import StreamEncoder, SurfpatchError, get_codec, warm_up

from .grids import frame_grid
from .pool import TASK_ID
from .wire import Parts, WireError, pack_record, unpack

__all__ = ["StreamTable", "encode_frame", "worker_loop"]


class StreamTable:
    """A worker's stream encoders, one per sensor and settings: all of a sensor's
    frames go to the same worker when its stream is stateful, so the reference is
    always the frame this worker coded last.  At most ``limit`` streams are kept (the
    least recently used goes), so a flood of sensor names cannot grow it."""

    def __init__(self, limit: int = 256) -> None:
        self.limit = limit
        self._streams: "dict[tuple[str, str, str], StreamEncoder]" = {}

    def get(self, sensor: str, config: "dict[str, Any]", stream: "dict[str, Any]") -> StreamEncoder:
        key = (sensor, repr(sorted(config.items())), repr(sorted(stream.items())))
        coder = self._streams.pop(key, None)
        if coder is None:
            coder = get_codec(config).stream_encoder(**stream)
            if len(self._streams) >= self.limit:
                del self._streams[next(iter(self._streams))]
        self._streams[key] = coder                    # most recently used last
        return coder


def encode_frame(parts: Parts, config: "dict[str, Any]", streams: "StreamTable | None" = None,
                 stream: "dict[str, Any] | None" = None, checked: bool = False,
                 received_ns: "int | None" = None) -> "tuple[list[bytes], dict[str, Any]]":
    """Encode one frame message; return (record parts, figures).  Raises WireError
    (reason = the failed check) or SurfpatchError.  ``streams`` (a worker's
    :class:`StreamTable`) and ``stream`` (its settings) code the frame in its
    sensor's stream; without them it is coded alone.  ``checked``: the encoder's main
    loop has unpacked this message already, its payload's CRC32C included (a worker's
    frame), so it is not computed again.  ``received_ns``: when the encoder took the
    frame in (wall clock), which the record carries for the receiver's latency."""
    message = unpack(parts, checksum=not checked)
    if message.kind != "frame":
        raise WireError("bad_topic", "the encoder takes frame messages")
    grid = frame_grid(message)
    if not grid.valid.any():
        raise WireError("nan_flood", "frame has no valid sample")
    started = time.perf_counter()
    if streams is not None:
        record = streams.get(message.sensor, config, stream or {}).encode(grid, message.seq)
    else:
        record = get_codec(config).encode(grid)
    encode_ms = 1e3 * (time.perf_counter() - started)
    header = message.header
    extra = {k: header[k] for k in ("pose",) if k in header}
    if received_ns is not None:
        extra["received_ns"] = int(received_ns)
    if grid.camera is not None:
        extra["camera"] = grid.camera.get_config()       # a paper record cannot hold it; the header can
    out = pack_record(record, sensor=message.sensor, seq=message.seq, capture_ns=message.capture_ns,
                      shape=header["shape"], codec=config, encode_ms=round(encode_ms, 3),
                      frame_bytes=len(message.payload), **extra)
    return out, {"encode_ms": encode_ms, "record_bytes": len(record), "frame_bytes": len(message.payload)}


def worker_loop(context: Any, task_endpoints: "Sequence[str]", result_endpoint: str, alive: "Callable[[], bool]",
                handoff: "dict[int, Any] | None" = None) -> None:
    """A worker (:mod:`.pool`, a thread or a process): PULL tasks, encode, PUSH
    results, until told to stop or until ``alive()`` is false.  A thread's frames are
    in ``handoff`` (by task id), a process's on the socket after the spec."""
    import zmq
    tasks = context.socket(zmq.PULL)
    tasks.setsockopt(zmq.LINGER, 0)
    for endpoint in task_endpoints:                  # the shared queue and this worker's own
        tasks.connect(endpoint)
    results = context.socket(zmq.PUSH)
    results.setsockopt(zmq.LINGER, 2000)
    results.connect(result_endpoint)
    warm_up(densify=False)                           # the compact kernels, loaded or compiled
    results.send_multipart([b"hello"])               # imports done: ready for work
    streams = StreamTable()
    while True:
        if not tasks.poll(1000):
            if not alive():
                break
            continue
        task = tasks.recv_multipart()
        if task[0] == b"stop":
            break
        task_id, spec = task[0], msgpack.unpackb(task[1])
        parts = task[2:] if handoff is None else handoff.pop(TASK_ID.unpack(task_id)[0], None)
        if parts is None:
            continue                                 # given up as encode_timeout meanwhile
        try:
            record_parts, figures = encode_frame(parts, spec["codec"], streams, spec["stream"], checked=True,
                                                 received_ns=spec.get("received_ns"))
            results.send_multipart([task_id, b"ok", msgpack.packb(figures)] + record_parts)
        except WireError as exc:
            results.send_multipart([task_id, b"error", exc.reason.encode(), str(exc).encode()[:500]])
        except (SurfpatchError, ValueError, MemoryError) as exc:
            results.send_multipart([task_id, b"error", b"encode_failed", str(exc).encode()[:500]])
    tasks.close(linger=0)
    results.close()
