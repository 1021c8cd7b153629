"""The encoder's worker pool, both kinds, with the real worker loop and codec."""

import msgpack
import numpy as np
import pytest
import zmq

from support import frame_parts
from surfpatch.codec import get_codec, profile_codec
from surfpatch.daemon.encoding import worker_loop
from surfpatch.daemon.pool import WorkerPool
from surfpatch.daemon.wire import unpack

CONFIG = profile_codec("compact", max_error_mm=1.0).get_config()
SPEC = msgpack.packb({"codec": CONFIG, "stream": {"key_interval": 1}})


def drain(pool, count, timeout_s=10.0):
    """The next ``count`` released replies, in order."""
    import time
    replies, deadline = [], time.monotonic() + timeout_s
    while len(replies) < count and time.monotonic() < deadline:
        pool.results.poll(50)
        pool.collect()
        replies += list(pool.released(timeout_s=timeout_s))
    return replies


def encode_through(pool, frames):
    for seq, parts in enumerate(frames):
        assert pool.submit(SPEC, parts, pin="cam0" if seq % 2 else None)
    return drain(pool, len(frames))


def test_threads_release_every_record_in_order_and_keep_no_frame():
    context = zmq.Context()
    pool = WorkerPool(context, 2, worker_loop, kind="threads")
    try:
        frames = [frame_parts(seq) for seq in range(20)]
        replies = encode_through(pool, frames)
        assert [reply[1] for reply in replies] == [b"ok"] * 20
        assert [unpack(reply[3:]).seq for reply in replies] == list(range(20))
        codec = get_codec(CONFIG)
        for seq, reply in enumerate(replies):               # each record is the frame, within 1 mm
            depth = unpack(frame_parts(seq)).payload
            z = codec.decode(unpack(reply[3:]).payload.decode()).z_mm
            depth = np.frombuffer(depth, np.uint16).reshape(z.shape)
            assert np.array_equal(np.isnan(z), depth == 0) and np.nanmax(np.abs(z - depth)) <= 1.0
        assert pool.handoff == {} and pool.inflight == 0    # the frames went by reference, and are gone
    finally:
        pool.close()
        context.destroy(linger=0)
    assert not any(worker.is_alive() for worker in pool.workers)


def test_a_bad_frame_is_an_error_reply_and_the_threads_go_on():
    context = zmq.Context()
    pool = WorkerPool(context, 2, worker_loop, kind="threads")
    try:
        bad = frame_parts(1)
        bad[3] = bad[3][:-2]                                # payload shorter than its shape
        for parts in (frame_parts(0), bad, frame_parts(2)):
            pool.submit(SPEC, parts)
        replies = drain(pool, 3)
        assert [reply[1] for reply in replies] == [b"ok", b"error", b"ok"] and replies[1][2] == b"size_mismatch"
    finally:
        pool.close()
        context.destroy(linger=0)


def _dies_on_its_first_task(context, task_endpoints, result_endpoint, alive, handoff=None):
    """A worker loop that says hello, then ends at its first task (as a bug in a kernel would)."""
    tasks = context.socket(zmq.PULL)
    for endpoint in task_endpoints:
        tasks.connect(endpoint)
    results = context.socket(zmq.PUSH)
    results.connect(result_endpoint)
    results.send_multipart([b"hello"])
    tasks.poll(5000)
    tasks.close(linger=0)
    results.close(linger=0)
    # and returns: the thread is gone, as after an exception, without a warning in the test log


def test_a_dead_thread_is_restarted_and_its_frame_times_out():
    context = zmq.Context()
    pool = WorkerPool(context, 1, _dies_on_its_first_task, kind="threads")
    try:
        pool.submit(SPEC, frame_parts(0))
        pool.workers[0].thread.join(5)
        dead = pool.restart_dead()
        assert dead == ["worker thread encode-0 stopped"] and pool.workers[0].is_alive()
        replies = drain(pool, 1, timeout_s=0.2)
        assert replies[0][1:3] == [b"error", b"encode_timeout"] and pool.handoff == {}
    finally:
        pool.close()
        context.destroy(linger=0)


def test_threads_and_processes_give_the_same_records():
    context = zmq.Context()
    frames = [frame_parts(seq) for seq in range(6)]
    records = {}
    for kind in ("threads", "processes"):
        pool = WorkerPool(context, 2, worker_loop, kind=kind)
        try:
            records[kind] = [reply[3:] for reply in encode_through(pool, frames)]
        finally:
            pool.close()
    context.destroy(linger=0)
    strip = [[part for i, part in enumerate(record) if i != 2] for record in records["threads"]]
    assert len(records["threads"]) == 6
    # The header holds each frame's own encode time; the rest is identical.
    assert strip == [[part for i, part in enumerate(record) if i != 2] for record in records["processes"]]
    for a, b in zip(records["threads"], records["processes"]):
        ha, hb = msgpack.unpackb(a[2]), msgpack.unpackb(b[2])
        ha.pop("encode_ms"), hb.pop("encode_ms")
        assert ha == hb


def test_an_unknown_worker_kind_is_refused():
    with pytest.raises(ValueError, match="threads, processes"):
        WorkerPool(None, 1, worker_loop, kind="fibres")
