"""CurveZMQ: key files, the encoder's ZAP gate and self-test, revocation by SIGHUP,
and a junk flood at the CURVE port while a good stream runs."""

import json
import os
import signal
import socket
import stat
import subprocess
import sys
import threading
import time

import pytest
import zmq

from support import frame_parts, tear_down, wait_delivered, wait_for_log
from surfpatch.codec import SurfpatchError
from surfpatch.daemon.process import DaemonProcess
from surfpatch.daemon.security import (CurveServer, KeyFileError, generate_keys, load_secret, make_curve_client,
                                       resolve_path)



@pytest.fixture
def keys(tmp_path):
    generate_keys(tmp_path / "server", "encoder")
    generate_keys(tmp_path / "clients", "rx1")
    generate_keys(tmp_path / "strangers", "intruder")
    return tmp_path


def test_key_files_are_written_private_and_checked(tmp_path, monkeypatch):
    public, secret = generate_keys(tmp_path, "enc")
    assert stat.S_IMODE(secret.stat().st_mode) == 0o600 and stat.S_IMODE(public.stat().st_mode) == 0o644
    assert len(load_secret(secret)[1]) == 40
    with pytest.raises(KeyFileError, match="exists"):
        generate_keys(tmp_path, "enc")
    os.chmod(secret, 0o640)
    with pytest.raises(KeyFileError, match="group or others can read"):
        load_secret(secret)
    with pytest.raises(KeyFileError, match="no secret key"):
        load_secret(public)
    monkeypatch.setenv("CREDENTIALS_DIRECTORY", str(tmp_path))
    assert resolve_path("credential:enc.key") == public
    monkeypatch.delenv("CREDENTIALS_DIRECTORY")
    with pytest.raises(KeyFileError, match="CREDENTIALS_DIRECTORY"):
        resolve_path("credential:enc.key")


def _count(sock, wait_s=0.3, first_wait_s=None):
    """Messages ``sock`` receives until none comes for ``wait_s`` (``first_wait_s`` for
    the first: what a loaded machine's handshake may take)."""
    n = 0
    while sock.poll(int((wait_s if n or first_wait_s is None else first_wait_s) * 1000)):
        sock.recv_multipart()
        n += 1
    return n


def test_only_allowed_keys_get_in_and_the_self_test_catches_an_open_door(keys):
    context = zmq.Context()
    try:
        server = CurveServer(context, keys / "server/encoder.key_secret", keys / "clients")
        pub = context.socket(zmq.XPUB)
        server.apply(pub)
        pub.bind("tcp://127.0.0.1:*")
        endpoint = pub.getsockopt(zmq.LAST_ENDPOINT).decode()
        assert server.self_test(endpoint, zmq.SUB)
        clients = {}
        for name, secret in (("allowed", keys / "clients/rx1.key_secret"),
                             ("unknown", keys / "strangers/intruder.key_secret"), ("null", None)):
            sock = context.socket(zmq.SUB)
            sock.setsockopt(zmq.SUBSCRIBE, b"")
            sock.setsockopt(zmq.LINGER, 0)
            if secret:
                make_curve_client(sock, secret, keys / "server/encoder.key")
            sock.connect(endpoint)
            clients[name] = sock
        # The allowed client's subscription reaching the XPUB is its handshake done (a
        # sleep here lost messages on a loaded machine).
        assert pub.poll(20_000) and pub.recv() == b"\x01"
        for n in range(5):
            pub.send_multipart([b"x", b"%d" % n])
        first = {"allowed": 20.0, "unknown": 0.5, "null": 0.5}
        assert {name: _count(sock, 1.0, first[name]) for name, sock in clients.items()} == {
            "allowed": 5, "unknown": 0, "null": 0}
        for sock in clients.values():
            sock.close()
        server.stop()
        pub.close(linger=0)
        # A CURVE server in a context with no ZAP handler (the authenticator-in-another-
        # context pitfall), without the enforced domain: the self-test refuses it.
        other = zmq.Context()
        open_door = other.socket(zmq.XPUB)
        open_door.curve_secretkey, open_door.curve_publickey = server.secret, server.public
        open_door.curve_server = True
        open_door.bind("tcp://127.0.0.1:*")
        bare = CurveServer.__new__(CurveServer)
        bare.context, bare.public = other, server.public
        try:
            with pytest.raises(SurfpatchError, match="unknown key was let in"):
                bare.self_test(open_door.getsockopt(zmq.LAST_ENDPOINT).decode(), zmq.SUB)
        finally:
            open_door.close(linger=0)
            other.destroy(linger=0)
    finally:
        context.destroy(linger=0)


def _curve_encoder(tmp_path, keys, scanner_endpoint, reliable=True, extra=()):
    args = ["encoder", "--ingest", scanner_endpoint, "--ingest-mode", "pull", "--publish", "tcp://127.0.0.1:*",
            "--workers", "1", "--curve-secret", str(keys / "server/encoder.key_secret"),
            "--curve-clients", str(keys / "clients"), *extra]
    if reliable:
        args += ["--delivery", "reliable", "--spool", str(tmp_path / "spool"), "--task-timeout-s", "60"]
    encoder = DaemonProcess(args, tmp_path / "encoder.log")
    return encoder, encoder.wait_for("ready", 60)["publish"]


def _scanner():
    context = zmq.Context()
    scanner = context.socket(zmq.PUSH)
    scanner.setsockopt(zmq.LINGER, 0)
    scanner.setsockopt(zmq.SNDTIMEO, 20_000)        # a dead encoder fails the test, never hangs it
    return context, scanner, f"tcp://127.0.0.1:{scanner.bind_to_random_port('tcp://127.0.0.1')}"


def test_a_good_stream_loses_nothing_under_a_junk_flood_and_strangers_get_nothing(tmp_path, keys):
    context, scanner, scanner_endpoint = _scanner()
    encoder, endpoint = _curve_encoder(tmp_path, keys, scanner_endpoint)
    receiver = DaemonProcess(["receiver", "--connect", endpoint, "--delivery", "reliable", "--name", "rx1",
                        "--out", str(tmp_path / "rx"), "--curve-secret", str(keys / "clients/rx1.key_secret"),
                        "--curve-server-key", str(keys / "server/encoder.key")], tmp_path / "receiver.log")
    stranger = DaemonProcess(["receiver", "--connect", endpoint, "--delivery", "reliable", "--name", "intruder",
                        "--out", str(tmp_path / "stranger"), "--curve-secret",
                        str(keys / "strangers/intruder.key_secret"), "--curve-server-key",
                        str(keys / "server/encoder.key")], tmp_path / "stranger.log")
    host, port = endpoint.rsplit("/", 1)[1].rsplit(":", 1)
    stop = threading.Event()
    flooded = [0]

    def flood():
        # Paced (a few hundred connections a second): the unbounded flood of
        # benchmarks/fault_injection.py starves two cores and once in about ten runs
        # trips libzmq 4.3.5's '_input_stopped' assertion (zeromq/libzmq#3937).
        junk = os.urandom(4096)
        while not stop.is_set():
            try:
                with socket.create_connection((host, int(port)), timeout=1) as raw:
                    raw.sendall(junk)
                    flooded[0] += 1
            except OSError:
                pass
            time.sleep(0.003)

    try:
        receiver.wait_for("ready", 60)
        stranger.wait_for("ready", 60)
        threads = [threading.Thread(target=flood, daemon=True)]
        for thread in threads:
            thread.start()
        for seq in range(60):
            scanner.send_multipart(frame_parts(seq))
            time.sleep(1 / 30)
        lines = wait_delivered(tmp_path / "rx", 60)
        stop.set()
        assert [line["seq"] for line in lines] == list(range(60)) and flooded[0] > 20
        assert not (tmp_path / "stranger" / "frames.jsonl").exists() or not (
            tmp_path / "stranger" / "frames.jsonl").read_text()
        summary = encoder.stop()
        assert summary["spool"]["acks"] == {"rx1": 59}         # the stranger never got a session
    finally:
        stop.set()
        tear_down((encoder, receiver, stranger), [scanner], context)


def test_a_revoked_key_loses_its_open_session_on_sighup(tmp_path, keys):
    context, scanner, scanner_endpoint = _scanner()
    # It ingests (PULL: the frames wait) only once the subscriber below is in.
    encoder, endpoint = _curve_encoder(tmp_path, keys, scanner_endpoint, reliable=False,
                                       extra=["--wait-subscribers", "1"])
    sub = context.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.setsockopt(zmq.LINGER, 0)
    make_curve_client(sub, keys / "clients/rx1.key_secret", keys / "server/encoder.key")
    sub.connect(endpoint)
    try:
        for seq in range(5):
            scanner.send_multipart(frame_parts(seq))
        encoder.wait_for("ingesting", 60)
        assert _count(sub, 1.0, 20.0) == 5
        (keys / "clients/rx1.key").unlink()
        encoder.process.send_signal(signal.SIGHUP)
        wait_for_log(tmp_path / "encoder.log", "every session was reset")
        for seq in range(5, 10):
            scanner.send_multipart(frame_parts(seq))
        assert _count(sub, 2.0) == 0
    finally:
        encoder.kill()
        sub.close()
        scanner.close()
        context.destroy(linger=0)


def test_a_readable_secret_key_stops_the_daemon_with_one_line(tmp_path, keys):
    os.chmod(keys / "server/encoder.key_secret", 0o644)
    result = subprocess.run([sys.executable, "-m", "surfpatch", "encoder", "--ingest", "tcp://127.0.0.1:1",
                             "--publish", "tcp://127.0.0.1:*", "--curve-secret",
                             str(keys / "server/encoder.key_secret"), "--curve-clients", str(keys / "clients")],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "chmod 600" in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_keys_generate_cli(tmp_path):
    result = subprocess.run([sys.executable, "-m", "surfpatch", "keys", "generate", str(tmp_path), "--name", "rx9"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and json.loads(result.stdout)["secret"].endswith("rx9.key_secret")


def test_the_receivers_publish_socket_lets_in_only_allowed_consumers(tmp_path, keys):
    generate_keys(tmp_path / "consumers", "viewer")
    context = zmq.Context()
    pub = context.socket(zmq.XPUB)
    pub.setsockopt(zmq.LINGER, 0)
    port = pub.bind_to_random_port("tcp://127.0.0.1")
    # It reads its records only once the viewer is in: they wait in its SUB till then.
    receiver = DaemonProcess(["receiver", "--connect", f"tcp://127.0.0.1:{port}", "--publish", "tcp://127.0.0.1:*",
                        "--curve-secret", str(keys / "clients/rx1.key_secret"), "--publish-clients",
                        str(tmp_path / "consumers"), "--wait-subscribers", "1"], tmp_path / "receiver.log")
    try:
        endpoint = receiver.wait_for("ready", 60)["publish"]
        consumers = {}
        for name, secret in (("viewer", tmp_path / "consumers/viewer.key_secret"),
                             ("intruder", keys / "strangers/intruder.key_secret")):
            sock = context.socket(zmq.SUB)
            sock.setsockopt(zmq.SUBSCRIBE, b"")
            sock.setsockopt(zmq.LINGER, 0)
            make_curve_client(sock, secret, keys / "clients/rx1.key")
            sock.connect(endpoint)
            consumers[name] = sock
        assert pub.poll(10_000)
        pub.recv()                                   # the receiver's subscription
        from surfpatch.codec import CompactCodec, Grid
        import numpy as np
        codec = CompactCodec(1.0)
        from surfpatch.daemon.wire import pack_record
        for seq in range(3):
            pub.send_multipart(pack_record(codec.encode(Grid(np.full((8, 8), 900.0))), sensor="cam0", seq=seq,
                                           capture_ns=time.time_ns(), shape=[8, 8], codec=codec.get_config()))
        first = {"viewer": 20.0, "intruder": 1.0}
        assert {name: _count(sock, 1.0, first[name]) for name, sock in consumers.items()} == {"viewer": 3,
                                                                                              "intruder": 0}
        for sock in consumers.values():
            sock.close()
    finally:
        receiver.kill()
        pub.close()
        context.destroy(linger=0)


def test_check_config_refuses_a_secret_key_others_can_read(tmp_path):
    """--check-config runs the start-up's checks, key files included: a 0644 secret is
    refused there, not at the first start."""
    import subprocess
    import sys

    from surfpatch.daemon.security import generate_keys
    generate_keys(tmp_path, "encoder")
    secret = next(tmp_path.glob("*.key_secret"))
    (tmp_path / "clients").mkdir()
    command = [sys.executable, "-m", "surfpatch", "encoder", "--check-config", "--ingest", "tcp://127.0.0.1:1",
               "--publish", "tcp://127.0.0.1:2", "--curve-secret", str(secret), "--curve-clients",
               str(tmp_path / "clients")]
    secret.chmod(0o644)
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 2 and "group or others can read this secret key" in result.stderr
    assert "Traceback" not in result.stderr
    secret.chmod(0o600)
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
