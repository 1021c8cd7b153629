"""A daemon as a child process, for tests, benchmarks and the demo.

:class:`DaemonProcess` starts ``python -m surfpatch <args>`` (an encoder or a
receiver), reads the JSON events it prints on stdout (``ready``, ``ingesting``,
``publishing``, ``summary``) on a thread, and stops it the way systemd does::

    >>> encoder = DaemonProcess(["encoder", "--ingest", endpoint, "--publish", "tcp://127.0.0.1:*"],
    ...                         "encoder.log")
    >>> publish = encoder.wait_for("ready", 60)["publish"]
    >>> ...
    >>> summary = encoder.stop()           # SIGTERM, drained; summary event
    >>> encoder.cpu_s                       # CPU time of the process and its workers

Its stderr (the daemon's log) goes to ``log_path``.  :meth:`kill` is the teardown of a
test that failed, or that crashed the daemon on purpose.
"""

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from os import PathLike
from typing import Any

__all__ = ["DaemonProcess"]


class DaemonProcess:
    """A surfpatch daemon process whose stdout JSON events are read by a thread.

    ``prefix`` goes before the interpreter (a sandbox wrapper, say) and ``env``
    replaces the environment."""

    def __init__(self, args: "Sequence[str | PathLike[str]]", log_path: "str | PathLike[str]",
                 prefix: "Sequence[str]" = (), env: "Mapping[str, str] | None" = None) -> None:
        self.log = open(log_path, "w")
        self.command = str(args[0]) if args else "surfpatch"       # the daemon's subcommand, for messages
        self.process = subprocess.Popen([*prefix, sys.executable, "-m", "surfpatch", *args], stdout=subprocess.PIPE,
                                        stderr=self.log, text=True, env=env)
        self.events: "queue.Queue[dict[str, Any]]" = queue.Queue()
        self.seen: "list[dict[str, Any]]" = []
        self.cpu_s: "float | None" = None
        self.cpu_mark_s: "float | None" = None   # cpu_now_s() at mark_cpu(): what to take away from cpu_s
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.process.stdout:
            try:
                self.events.put(json.loads(line))
            except ValueError:
                pass

    def wait_for(self, name: str, timeout_s: float) -> "dict[str, Any]":
        """The first event called ``name`` (waiting at most ``timeout_s``); RuntimeError
        naming the log when the daemon exits or the time runs out first."""
        deadline = time.monotonic() + timeout_s
        for event in self.seen:
            if event.get("event") == name:
                return event
        while time.monotonic() < deadline:
            try:
                event = self.events.get(timeout=0.1)
            except queue.Empty:
                if self.process.poll() is not None:
                    break
                continue
            self.seen.append(event)
            if event.get("event") == name:
                return event
        raise RuntimeError(f"{self.command} did not report {name!r} (exit status {self.process.poll()}; "
                           f"see {self.log.name})")

    def kill(self) -> None:
        """SIGKILL the daemon if it still runs and reap it, then close its log."""
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()
        self.log.close()

    def cpu_now_s(self) -> "float | None":
        """CPU seconds the running process has used so far (its threads; Linux's
        /proc), or None where that cannot be read: what its start cost, to take away."""
        try:
            fields = open(f"/proc/{self.process.pid}/stat").read().rsplit(")", 1)[1].split()
        except OSError:
            return None
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")     # utime + stime

    def mark_cpu(self) -> None:
        """Note the CPU used so far (say, once started), to count only what comes after."""
        self.cpu_mark_s = self.cpu_now_s()

    def stop(self, timeout_s: float = 15) -> "dict[str, Any]":
        """SIGTERM, wait (reaping with wait4 for the CPU time of the process and its
        workers: :attr:`cpu_s`), and return its summary event."""
        self.process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        while True:
            pid, status, usage = os.wait4(self.process.pid, os.WNOHANG)
            if pid:
                break
            if time.monotonic() > deadline:
                self.process.kill()
                pid, status, usage = os.wait4(self.process.pid, 0)
                break
            time.sleep(0.05)
        self.process.returncode = os.waitstatus_to_exitcode(status)
        self.cpu_s = usage.ru_utime + usage.ru_stime   # includes its reaped worker processes
        try:
            return self.wait_for("summary", 5)
        finally:
            self.log.close()
