"""ZeroMQ endpoints, checked once wherever one is taken (the daemons' settings, the
TOML layers, ``--check-config``, ``replay --endpoint``, ``simulate --publish``).

libzmq takes a TCP port modulo 2^16 (``tcp://127.0.0.1:70000`` bound 4464, and
``:99999`` 34463), so an endpoint is refused here, in one line, unless it is one of::

    tcp://HOST:PORT     HOST a name, an IPv4 address, [an IPv6 address], or (to bind)
                        * or an interface; PORT 1..65535, or (to bind) * or 0 for any
                        free port
    ipc://PATH          a Unix socket path of at most 107 bytes, or @NAME (abstract)
    inproc://NAME       within one process
"""

import re

__all__ = ["check_endpoint", "MAX_IPC_PATH_BYTES"]

#: sockaddr_un's sun_path holds 108 bytes with its terminating NUL.
MAX_IPC_PATH_BYTES = 107
_SCHEMES = ("tcp", "ipc", "inproc")
_HOST = re.compile(r"\[[0-9A-Fa-f:.%A-Za-z]+\]|[A-Za-z0-9_.-]+")


def check_endpoint(endpoint: str, bind: bool = False) -> str:
    """``endpoint`` if a socket can ``bind`` (else connect) to it as written; a
    ValueError of one line saying what is wrong otherwise."""
    if not isinstance(endpoint, str) or "://" not in endpoint:
        raise ValueError(f"{endpoint!r} is not a ZeroMQ endpoint (tcp://HOST:PORT, ipc://PATH, inproc://NAME)")
    scheme, rest = endpoint.split("://", 1)
    if scheme not in _SCHEMES:
        raise ValueError(f"{endpoint}: the scheme {scheme!r} is not one of {', '.join(_SCHEMES)}")
    if not rest:
        raise ValueError(f"{endpoint}: no {'address' if scheme == 'tcp' else 'path' if scheme == 'ipc' else 'name'}")
    if scheme == "ipc" and not rest.startswith("@") and len(rest.encode()) > MAX_IPC_PATH_BYTES:
        raise ValueError(f"{endpoint}: an ipc path holds at most {MAX_IPC_PATH_BYTES} bytes, this one "
                         f"{len(rest.encode())}")
    if scheme == "tcp":
        _check_tcp(endpoint, rest.rsplit(";", 1)[-1], bind)      # (a connect may name a source first: SRC;HOST:PORT)
    return endpoint


def _check_tcp(endpoint, address, bind):
    host, colon, port = address.rpartition(":")
    if not colon or not host:
        raise ValueError(f"{endpoint}: a tcp endpoint is tcp://HOST:PORT")
    if host == "*":
        if not bind:
            raise ValueError(f"{endpoint}: * (every interface) is for binding; connect to a host")
    elif not _HOST.fullmatch(host):
        raise ValueError(f"{endpoint}: {host!r} is not a host name or address (an IPv6 address goes in [ ])")
    if port == "*" or (port == "0" and bind):
        if not bind:
            raise ValueError(f"{endpoint}: port {port} (any free port) is for binding; connect to a port")
        return
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"{endpoint}: port {port!r} is not 1..65535" + (" (or * for any free port)" if bind else ""))
