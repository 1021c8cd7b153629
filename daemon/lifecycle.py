"""What both daemons share: systemd notification, signals, logging, metrics server.

* :func:`sd_notify` speaks the ``NOTIFY_SOCKET`` protocol (a datagram to a unix socket,
  abstract when the path starts with ``@``).  Outside systemd it does nothing, and it
  never raises: a daemon must not die because its supervisor went away.
* :class:`Signals` installs handlers that only set flags (TERM/INT: stop, HUP: reload);
  the main loop looks at the flags and acts.
* :class:`Watchdog` sends ``WATCHDOG=1`` from the main loop at half the interval systemd
  asked for (``WATCHDOG_USEC``), so a stuck loop really gets restarted.
"""

import json
import logging
import os
import re
import signal
import socket
import sys
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import zmq

__all__ = ["host_name", "raise_descriptor_limit", "sd_notify", "Signals", "Watchdog", "setup_logging", "open_context",
           "network_socket", "SequenceGaps", "recv_bounded", "TooManyParts", "bind_retrying"]


def host_name() -> str:
    """The host name as a receiver name (characters a name may not have become '-')."""
    return re.sub(r"[^A-Za-z0-9_.-]", "-", socket.gethostname())[:64] or "receiver"


def raise_descriptor_limit(cap: int = 1 << 16) -> "int | None":
    """Raise the soft limit on open files to the hard one (at most ``cap``): a flood of
    idle connections took the last of 1,024 descriptors and the spool could open no
    file.  (The units set ``LimitNOFILE=65536`` themselves.)  Return the limit now."""
    import resource
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    wanted = cap if hard == resource.RLIM_INFINITY else min(hard, cap)
    if soft != resource.RLIM_INFINITY and soft < wanted:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (wanted, hard))
            return wanted
        except (ValueError, OSError):
            pass
    return soft


def sd_notify(message: str) -> bool:
    """Send ``message`` (e.g. ``"READY=1"``) to systemd; True if it was sent."""
    address = os.environ.get("NOTIFY_SOCKET")
    if not address:
        return False
    if address.startswith("@"):
        address = "\0" + address[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
            sock.connect(address)
            sock.sendall(message.encode("utf-8"))
        return True
    except OSError:
        return False


class Signals:
    """Flags set by SIGTERM / SIGINT (``stop``) and SIGHUP (``reload``)."""

    def __init__(self) -> None:
        self.stop = False
        self.reload = False
        self.stop_signal: "int | None" = None

    def install(self) -> "Signals":
        signal.signal(signal.SIGTERM, self._on_stop)
        signal.signal(signal.SIGINT, self._on_stop)
        signal.signal(signal.SIGHUP, self._on_reload)
        return self

    def _on_stop(self, signum, frame):      # handlers only set flags: the loop acts
        self.stop = True
        self.stop_signal = signum

    def _on_reload(self, signum, frame):
        self.reload = True


class Watchdog:
    def __init__(self) -> None:
        usec = os.environ.get("WATCHDOG_USEC")
        pid = os.environ.get("WATCHDOG_PID")
        enabled = bool(usec and usec.isdigit() and (not pid or pid == str(os.getpid())))
        self.interval_s = int(usec) / 2e6 if enabled and usec else None
        self._last = 0.0

    def tick(self) -> None:
        if self.interval_s is not None and time.monotonic() - self._last >= self.interval_s:
            sd_notify("WATCHDOG=1")
            self._last = time.monotonic()


class _JsonFormatter(logging.Formatter):
    def format(self, record):
        entry = {"ts": round(record.created, 3), "level": record.levelname.lower(), "logger": record.name,
                 "msg": record.getMessage()}
        entry.update(getattr(record, "fields", {}))
        return json.dumps(entry)


class _PlainFormatter(logging.Formatter):
    def format(self, record):
        fields = " ".join(f"{k}={v}" for k, v in getattr(record, "fields", {}).items())
        return f"{self.formatTime(record)} {record.levelname.lower()} {record.name}: {record.getMessage()}" + (
            f" {fields}" if fields else "")


#: syslog priorities of the log levels, for journald's "<N>" line prefix.
_PRIORITIES = {logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4, logging.INFO: 6, logging.DEBUG: 7}


class _JournalPrefix(logging.Formatter):
    """A line prefixed with its syslog priority, which journald reads from a stream
    (so ``journalctl -p warning`` filters) and strips."""

    def __init__(self, inner):
        super().__init__()
        self.inner = inner

    def format(self, record):
        return f"<{_PRIORITIES.get(record.levelno, 6)}>{self.inner.format(record)}"


def stderr_is_journal(environ=None, stream=None):
    """Whether stderr is journald's stream: ``JOURNAL_STREAM`` names its device and
    inode (systemd sets it, and a redirected stderr no longer matches it)."""
    environ = os.environ if environ is None else environ
    stream = sys.stderr if stream is None else stream
    try:
        device, inode = (int(v) for v in environ["JOURNAL_STREAM"].split(":"))
        status = os.fstat(stream.fileno())
    except (KeyError, ValueError, OSError, AttributeError):
        return False
    return (status.st_dev, status.st_ino) == (device, inode)


def setup_logging(name: str, log_format: str = "plain", level: str = "info") -> logging.Logger:
    """A logger writing to stderr in plain text or JSON lines; ``extra={"fields": {...}}``
    adds structured fields.  Under journald each line carries its priority."""
    handler = logging.StreamHandler(sys.stderr)
    formatter = _JsonFormatter() if log_format == "json" else _PlainFormatter()
    handler.setFormatter(_JournalPrefix(formatter) if stderr_is_journal() else formatter)
    logger = logging.getLogger(name)
    logger.handlers[:] = [handler]
    logger.setLevel(level.upper())
    logger.propagate = False
    return logger


def open_context(open_sockets: "Callable[[zmq.Context[Any]], object]", name: str) -> "zmq.Context[Any]":
    """A ZeroMQ context with a daemon's sockets opened by ``open_sockets(context)``; on
    failure the context is destroyed and a bind/connect error becomes one clear
    SurfpatchError naming the daemon."""
    import zmq

    from surfpatch.base import SurfpatchError
    context = zmq.Context()
    try:
        open_sockets(context)
    except zmq.ZMQError as exc:
        context.destroy(linger=0)
        raise SurfpatchError(f"{name}: cannot open its sockets: {exc}") from None
    except BaseException:
        context.destroy(linger=0)
        raise
    return context


def network_socket(context: "zmq.Context[Any]", kind: int, linger_ms: int = 0) -> "zmq.Socket[bytes]":
    """A socket that may cross hosts: ZeroMQ heartbeats notice a frozen or vanished peer
    within seconds (ping every 1 s, give up after 5 s without traffic), a peer that does
    not finish its handshake within 5 s is closed, reconnection
    backs off from 0.2 s to 5 s, and LINGER is bounded so close() never hangs.

    A PULL socket gets TCP keepalives instead of heartbeats (a dead peer is found within
    about 25 s): its owner stops reading to push the sender back, libzmq then stops
    reading the connection too, the peer's PONG waits behind the frames, and a heartbeat
    would drop the link after 5 s with every frame in it (54-60 of 400 were lost so
    under load, in a "lossless" ingest)."""
    import zmq
    sock = context.socket(kind)
    sock.setsockopt(zmq.LINGER, linger_ms)
    if kind == zmq.PULL:
        for option, value in ((zmq.TCP_KEEPALIVE, 1), (zmq.TCP_KEEPALIVE_IDLE, 10), (zmq.TCP_KEEPALIVE_INTVL, 5),
                              (zmq.TCP_KEEPALIVE_CNT, 3)):
            sock.setsockopt(option, value)
    else:
        sock.setsockopt(zmq.HEARTBEAT_IVL, 1000)
        sock.setsockopt(zmq.HEARTBEAT_TIMEOUT, 5000)
        sock.setsockopt(zmq.HEARTBEAT_TTL, 5000)
    # A connection that never completes its greeting (an idle raw TCP client) is closed
    # after 5 s, not libzmq's 30: a thousand of them cannot hold descriptors for long.
    sock.setsockopt(zmq.HANDSHAKE_IVL, 5000)
    sock.setsockopt(zmq.RECONNECT_IVL, 200)
    sock.setsockopt(zmq.RECONNECT_IVL_MAX, 5000)
    return sock


class SequenceGaps:
    """Per-sensor sequence tracking: how many numbers are missing before each one seen.

    A number lower than the last (a restarted scanner starting again at 0) is no gap;
    tracking goes on from it."""

    def __init__(self) -> None:
        self.last: "dict[str, int]" = {}

    def missing_before(self, sensor: str, seq: int) -> int:
        last = self.last.get(sensor)
        self.last[sensor] = seq
        return seq - last - 1 if last is not None and seq > last + 1 else 0


class TooManyParts(ValueError):
    """A message with more frames than its schema has (the extra ones were dropped)."""

    reason = "too_many_parts"


def _contents(frame):
    return frame.buffer if len(frame) > 65536 else frame.bytes


def _user_id(frame):
    try:
        return frame.get("User-Id") or None    # the ZAP user id: a CURVE client's Z85 key
    except Exception:                           # NULL security has no such property (EINVAL)
        return None


def recv_bounded(sock: "zmq.Socket[bytes]", max_parts: int, flags: int = 0,
                 properties: "dict[str, Any] | None" = None) -> "list[Any]":
    """The frames of the next message, at most ``max_parts`` of them: bytes, or for
    a frame over 64 KiB (a depth frame) a memoryview of ZeroMQ's own buffer, which
    spares the main thread a copy of every frame.

    MAXMSGSIZE bounds each frame and the high-water mark counts whole messages, so
    one message of 200 frames of 1 MiB sits in ZeroMQ's queue as 200 MiB.  This
    reads frame by frame and lets every frame past ``max_parts`` go at once instead
    of holding a Python copy of the lot; then it raises :class:`TooManyParts`.
    Raises zmq.Again like ``recv_multipart`` with NOBLOCK.  A ``properties`` dict gets
    the connection's ``user_id`` (None without CURVE), read from the message's last
    frame (a ROUTER's routing-id frame has none)."""
    frame = sock.recv(flags, copy=False)
    parts, extra = [_contents(frame)], 0
    while frame.more:
        frame = sock.recv(copy=False)
        if properties is not None and not frame.more:
            properties["user_id"] = _user_id(frame)
        if len(parts) < max_parts:
            parts.append(_contents(frame))
        else:
            extra += 1
    if extra:
        raise TooManyParts(f"message of {len(parts) + extra} frames; the schema has at most {max_parts}")
    return parts


def bind_retrying(sock: "zmq.Socket[bytes]", endpoint: str, timeout_s: float = 5.0) -> None:
    """Bind, retrying while the address is still held: a socket closed a moment ago (a
    re-created server socket) releases its port in ZeroMQ's I/O thread, not at once."""
    import errno

    import zmq
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            sock.bind(endpoint)
            return
        except zmq.ZMQError as exc:
            if exc.errno != errno.EADDRINUSE or time.monotonic() > deadline:
                raise
            time.sleep(0.05)
