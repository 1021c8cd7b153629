"""CurveZMQ on the sockets that cross hosts, with ZAP deciding who may connect.

Keys are ZeroMQ certificate files (``surfpatch keys generate DIR --name NAME``)::

    NAME.key          public key, shareable (0644)
    NAME.key_secret   public and secret key, 0600; a daemon refuses one that group
                      or others can read

A path ``credential:NAME`` means ``$CREDENTIALS_DIRECTORY/NAME``: what systemd's
``LoadCredential=`` hands a unit (the units use it, so no secret sits in the unit's
environment or its configuration).

**Server side** (the encoder's ``--publish``): :class:`CurveServer`.  Four ways an
unknown client got in, measured when this was designed, are closed here:

* CURVE without a ZAP handler lets any client in: the server sockets get the ZAP
  domain ``surfpatch`` with ``ZMQ_ZAP_ENFORCE_DOMAIN``, so with no handler the
  handshake fails closed;
* an authenticator in another ``zmq.Context`` sees no requests: it runs in the
  daemon's own context;
* one started after ``bind`` misses the first handshakes: it starts, and is
  configured, before any server socket exists;
* and the daemon does not report READY until :meth:`CurveServer.self_test` has seen a
  throw-away key rejected on the real endpoint.

ZAP runs only at the handshake, so a key removed from the clients folder (SIGHUP)
would keep its open session: :meth:`CurveServer.reload` reports whether a key went,
and the daemon then closes and re-creates the server socket, so every client
handshakes again and the revoked one is refused.
"""

import os
import stat
import time
from collections.abc import Iterable, Mapping
from os import PathLike
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import zmq

from surfpatch.base import SurfpatchError

__all__ = ["generate_keys", "load_secret", "load_public", "resolve_path", "CurveServer", "make_curve_client",
           "check_keys", "ZAP_DOMAIN", "KeyFileError"]

ZAP_DOMAIN = "surfpatch"


class KeyFileError(SurfpatchError):
    """A key file that is missing, unreadable, malformed or too open."""


def resolve_path(path: "str | PathLike[str]") -> Path:
    """``credential:NAME`` -> $CREDENTIALS_DIRECTORY/NAME; other paths as they are."""
    path = str(path)
    if path.startswith("credential:"):
        folder = os.environ.get("CREDENTIALS_DIRECTORY")
        if not folder:
            raise KeyFileError(f"{path}: no $CREDENTIALS_DIRECTORY (not started by systemd with LoadCredential=)")
        return Path(folder) / path[len("credential:"):]
    return Path(path)


def generate_keys(folder: "str | PathLike[str]", name: str) -> "tuple[Path, Path]":
    """Write NAME.key (public) and NAME.key_secret (0600) into ``folder``; return their paths.
    Refuses to overwrite."""
    import zmq
    if not name or any(ch in name for ch in "/\\\0") or name.startswith("."):
        raise KeyFileError(f"key name {name!r}: use letters, digits, '-' and '_'")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    public_path, secret_path = folder / f"{name}.key", folder / f"{name}.key_secret"
    for path in (public_path, secret_path):
        if path.exists():
            raise KeyFileError(f"{path}: exists; remove it first to make a new key")
    public, secret = zmq.curve_keypair()
    header = "#   ZeroMQ CURVE certificate (surfpatch keys generate)\n"
    _write(secret_path, f"{header}metadata\ncurve\n    public-key = \"{public.decode()}\"\n"
                        f"    secret-key = \"{secret.decode()}\"\n", 0o600)
    _write(public_path, f"{header}metadata\ncurve\n    public-key = \"{public.decode()}\"\n", 0o644)
    return public_path, secret_path


def _write(path, text, mode):
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, mode)                        # whatever the umask


def _load(path, need_secret):
    import zmq.auth
    path = resolve_path(path)
    try:
        info = path.stat()
        public, secret = zmq.auth.load_certificate(path)
    except (OSError, ValueError) as exc:
        raise KeyFileError(f"{path}: not a readable key file ({exc})") from None
    if need_secret:
        if secret is None:
            raise KeyFileError(f"{path}: has no secret key (that is the .key_secret file's job)")
        if info.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise KeyFileError(f"{path}: group or others can read this secret key (mode "
                            f"{stat.S_IMODE(info.st_mode):04o}); chmod 600 it")
    if len(public) != 40 or (secret is not None and len(secret) != 40):
        raise KeyFileError(f"{path}: a Z85 key is 40 characters")
    return public, secret


def load_secret(path: "str | PathLike[str]") -> "tuple[bytes, bytes]":
    """(public, secret) of a secret key file, refused when group/others can read it."""
    return _load(path, True)


def load_public(path: "str | PathLike[str]") -> bytes:
    return _load(path, False)[0]


def make_curve_client(socket: "zmq.Socket[bytes]", secret_file: "str | PathLike[str]",
                      server_key_file: "str | PathLike[str]") -> None:
    """Make ``socket`` a CURVE client of the server whose public key is in ``server_key_file``."""
    public, secret = load_secret(secret_file)
    socket.curve_publickey, socket.curve_secretkey = public, secret
    socket.curve_serverkey = load_public(server_key_file)


class CurveServer:
    """The ZAP authenticator of one context and the server keys."""

    def __init__(self, context: "zmq.Context[Any]", secret_file: "str | PathLike[str]",
                 clients_folder: "str | PathLike[str]") -> None:
        from zmq.auth.thread import ThreadAuthenticator
        self.context = context
        self.public, self.secret = load_secret(secret_file)
        self.clients_folder = resolve_path(clients_folder)
        self.clients = self._client_keys()
        self.auth = ThreadAuthenticator(context)       # this context, started before any bind
        self.auth.start()
        self.auth.configure_curve(domain=ZAP_DOMAIN, location=str(self.clients_folder))

    def _client_keys(self):
        """Z85 public key -> the client's name (its key file's stem)."""
        if not self.clients_folder.is_dir():
            raise KeyFileError(f"{self.clients_folder}: the allowed clients' folder does not exist")
        keys = {}
        for path in sorted(self.clients_folder.glob("*.key")):
            keys[load_public(path).decode("ascii")] = path.stem
        return keys

    def name_of(self, user_id: "str | None") -> "str | None":
        """The client a connection's ZAP user id (its Z85 key) is, or None."""
        return self.clients.get(user_id)

    def apply(self, socket: "zmq.Socket[bytes]") -> None:
        """Make ``socket`` a CURVE server that fails closed without ZAP."""
        import zmq
        socket.curve_secretkey, socket.curve_publickey = self.secret, self.public
        socket.curve_server = True
        socket.zap_domain = ZAP_DOMAIN.encode()
        socket.setsockopt(zmq.ZAP_ENFORCE_DOMAIN, 1)

    def reload(self) -> bool:
        """Read the clients folder again; True when a key was removed (its sessions
        must be dropped: re-create the server socket)."""
        fresh = self._client_keys()
        removed = bool(set(self.clients) - set(fresh))
        self.clients = fresh
        self.auth.configure_curve(domain=ZAP_DOMAIN, location=str(self.clients_folder))
        return removed

    def self_test(self, endpoint: str, socket_type: int, timeout_s: float = 5.0) -> bool:
        """Connect to ``endpoint`` with a throw-away key and expect the handshake to be
        refused (True); raise SurfpatchError when it is not (the daemon must not start)."""
        import zmq
        from zmq.utils.monitor import recv_monitor_message
        endpoint = endpoint.replace("tcp://0.0.0.0:", "tcp://127.0.0.1:").replace("tcp://[::]:", "tcp://[::1]:")
        client = self.context.socket(socket_type)
        client.setsockopt(zmq.LINGER, 0)
        client.curve_publickey, client.curve_secretkey = zmq.curve_keypair()
        client.curve_serverkey = self.public
        monitor = client.get_monitor_socket(zmq.EVENT_HANDSHAKE_SUCCEEDED | zmq.EVENT_HANDSHAKE_FAILED_AUTH
                                            | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
                                            | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL)
        try:
            client.connect(endpoint)
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                if not monitor.poll(100):
                    continue
                event = recv_monitor_message(monitor)["event"]
                if event == zmq.EVENT_HANDSHAKE_SUCCEEDED:
                    raise SurfpatchError(f"CURVE self-test: an unknown key was let in at {endpoint}; not starting")
                if event == zmq.EVENT_HANDSHAKE_FAILED_AUTH:
                    return True
            raise SurfpatchError(f"CURVE self-test: no handshake result from {endpoint} within {timeout_s:g} s")
        finally:
            client.disable_monitor()
            monitor.close(linger=0)
            client.close(linger=0)

    def stop(self) -> None:
        self.auth.stop()


def check_keys(settings: "Mapping[str, Any]", daemon: str, public_keys: "Iterable[str]") -> None:
    """The key files the settings name are readable keys, and the secret one is not
    readable by group or others: --check-config says so, not the first start."""
    try:
        if settings["curve-secret"]:
            load_secret(settings["curve-secret"])
        for name in public_keys:
            if settings[name]:
                load_public(settings[name])
    except KeyFileError as exc:
        raise SurfpatchError(f"{daemon}: {exc}") from None
