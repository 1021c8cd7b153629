"""Hostile peers and poison records (issue 19): each attack of the red team's run, over
real sockets, against running daemons.  No one message may stop, blind or mislead a
daemon: it is counted, logged, and the stream goes on."""

import time

import numpy as np
import pytest
import zmq

from support import frame_parts, tear_down
from surfpatch.daemon.process import DaemonProcess
from surfpatch.daemon.wire import pack_frame

pytestmark = pytest.mark.processes


def _scanner(context, kind):
    sock = context.socket(kind)
    sock.setsockopt(zmq.LINGER, 0)
    return sock, f"tcp://127.0.0.1:{sock.bind_to_random_port('tcp://127.0.0.1')}"


def _wait_subscribed(scanner, timeout_s=20):
    """Until the XPUB scanner sees a subscription (an unsubscription may come first)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if scanner.poll(100) and scanner.recv()[:1] == b"\x01":
            return
    raise AssertionError("the encoder never subscribed")


@pytest.mark.parametrize("mode", ["sub", "pull"])
def test_an_oversized_frame_drops_the_link_which_is_counted_and_connected_again(tmp_path, mode):
    """libzmq ends a link on a frame over MAXMSGSIZE and never reconnects it: 25 good
    frames after one oversized frame were lost, with nothing counted; with PULL the
    scanner's PUSH blocked for ever."""
    context = zmq.Context()
    scanner, endpoint = _scanner(context, zmq.XPUB if mode == "sub" else zmq.PUSH)
    encoder = DaemonProcess(["encoder", "--ingest", endpoint, "--ingest-mode", mode, "--publish", "tcp://127.0.0.1:*",
                             "--max-message-mb", "1", "--max-inflight", "1000"], tmp_path / "encoder.log")
    try:
        encoder.wait_for("ready", 60)
        if mode == "sub":
            _wait_subscribed(scanner)
        scanner.send_multipart(frame_parts(0))
        oversized = np.full((1024, 1024), 1000, np.uint16)                   # 2 MiB against 1 MiB
        scanner.send_multipart(pack_frame(oversized, sensor="cam0", seq=1, capture_ns=1))
        if mode == "sub":
            _wait_subscribed(scanner)                                        # it came back
        else:
            time.sleep(2)
        for seq in range(2, 27):
            scanner.send_multipart(frame_parts(seq), flags=zmq.NOBLOCK if mode == "sub" else 0)
        time.sleep(2)
        summary = encoder.stop()
        assert summary["errors"] == {"link_dropped": 1}
        assert summary["frames_in"] == 26 and summary["records_out"] == 26       # the 25 after it, and the first
        assert "dropped the link" in (tmp_path / "encoder.log").read_text()
    finally:
        tear_down([encoder], [scanner], context)
