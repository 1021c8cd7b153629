"""What a receiver keeps in ``--out`` besides its frames: its position, its lock and its quarantine.

``.surfpatch-receiver.lock`` is held (``flock``, exclusive) by the one receiver that
writes the folder: a second receiver on the same ``--out`` is refused at start with one
line naming the first one's pid, instead of both interleaving one frames.jsonl.  The
kernel drops the lock with its process, so a killed receiver leaves nothing to clean.

``position.json`` (reliable delivery) is the receiver's checkpoint, rewritten
atomically after the delivery log is fsynced and before each acknowledgement::

    {"version": 1, "log_bytes": N, "positions": {ENDPOINT: [EPOCH, SEQ], ...}}

``log_bytes`` is how long ``frames.jsonl`` was then: lines past it were delivered but
never acknowledged, so they will come again, and they are cut off at the start (the
log holds each record once).  A checkpoint that is not one (not JSON, or numbers no
position can be: Infinity, 1e400, a seq past 2^63) is moved aside to
``position.json.bad`` and reported, and the position is read from the log instead: a
crash-looping receiver would never get past it.  Reading it costs the same after a minute or a year of
uptime; the log itself rotates at ``max_log_bytes`` to ``frames.jsonl.1``.  A receiver
from before 0.4 has no checkpoint: its position is read from the log once, line by
line.

``quarantine/`` keeps every record a sink could not store (and every record that did
not decode): ``<received_ns>_<sensor>_<seq>_<reason>.msg`` holds its frames as the
spool stores them (:func:`.wire.pack_parts`), and a ``.json`` beside it says why.  The
newest are kept within ``max_bytes`` of disk, both files and their blocks counted (the
newest one always).  A quarantined record is acknowledged: a reliable
stream moves on, and nothing is lost without a trace.
"""

import json
import os
import re
from collections import deque
from collections.abc import Callable, Iterable
from os import PathLike
from pathlib import Path
from typing import Any, TextIO

from .spool import write_atomically
from .wire import Parts, pack_parts

__all__ = ["Checkpoint", "Quarantine", "LOG_NAME", "LOCK_NAME", "lock_folder"]

LOG_NAME = "frames.jsonl"
LOCK_NAME = ".surfpatch-receiver.lock"


def lock_folder(folder: "str | PathLike[str]") -> "TextIO":
    """The open lock file of ``folder`` (made if missing), locked for this process
    (keep it open); SurfpatchError when another process holds it."""
    import fcntl

    from surfpatch.base import SurfpatchError
    Path(folder).mkdir(parents=True, exist_ok=True)
    lock = open(Path(folder) / LOCK_NAME, "a+")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        lock.seek(0)
        holder = lock.read().strip() or "?"
        lock.close()
        raise SurfpatchError(f"receiver: --out {folder} is in use by another receiver (pid {holder}); give each "
                             "receiver a folder of its own") from None
    lock.seek(0)
    lock.truncate()
    lock.write(f"{os.getpid()}\n")
    lock.flush()
    return lock
_TAIL_BYTES = 1 << 16


def _cut_torn_tail(log):
    """Cut a last line a crash left unfinished; reads only the log's last block."""
    size = log.stat().st_size
    with open(log, "r+b") as f:
        f.seek(max(0, size - _TAIL_BYTES))
        tail = f.read()
        if tail and not tail.endswith(b"\n"):
            cut = tail.rfind(b"\n")
            f.truncate(size - len(tail) + cut + 1 if cut >= 0 else max(0, size - len(tail)))


def _positions_from_log(log):
    """endpoint -> (epoch, seq) of a pre-0.4 log, read line by line (bounded memory)."""
    positions = {}
    with open(log, "rb") as f:
        for line in f:
            try:
                entry = json.loads(line)
            except ValueError:
                continue
            if isinstance(entry, dict) and "spool_seq" in entry and "endpoint" in entry:
                positions[entry["endpoint"]] = (entry["epoch"], entry["spool_seq"])
    return positions


_SEQ_LIMIT = 1 << 63


def _whole(value, low, high):
    """``value`` if it is an integer in [low, high), else ValueError."""
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value < high:
        raise ValueError(f"{value!r} is not a whole number in {low}..{high - 1}")
    return value


def _read_checkpoint(path):
    """(positions, log_bytes) of a checkpoint file; ValueError naming what is wrong."""
    try:
        data = json.loads(path.read_text())
        items = data["positions"].items()
        positions = {str(k): (_whole(v[0], 0, 1 << 64), _whole(v[1], -1, _SEQ_LIMIT)) for k, v in items}
        return positions, _whole(data["log_bytes"], 0, _SEQ_LIMIT)
    except (KeyError, TypeError, IndexError, AttributeError) as exc:
        raise ValueError(f"{type(exc).__name__}: {exc}") from None


class Checkpoint:
    """A receiver's position in each encoder's spool, and the length of its log."""

    FILE = "position.json"

    def __init__(self, folder: "str | PathLike[str]", positions: "dict[str, tuple[int, int]]", log_bytes: int,
                 max_log_bytes: int, problems: "Iterable[str]" = ()) -> None:
        self.folder = Path(folder)
        self.positions = positions
        self.log_bytes = log_bytes
        self.max_log_bytes = max_log_bytes
        self.problems = list(problems)          # what was wrong with the files found (the daemon logs them)

    @classmethod
    def open(cls, folder: "str | PathLike[str]", reliable: bool = True, max_log_bytes: int = 256 << 20,
             report: "Callable[[str], object] | None" = None) -> "Checkpoint":
        """The checkpoint in ``folder``.  A live receiver (not ``reliable``) has no
        position: its log only loses a torn last line, whatever a checkpoint from an
        earlier reliable run says.  ``report(line)`` is told what was wrong with the
        files found (also kept in :attr:`problems`)."""
        folder = Path(folder)
        path, log = folder / cls.FILE, folder / LOG_NAME
        positions, log_bytes, problems = {}, 0, []
        if reliable and path.exists():
            try:
                positions, log_bytes = _read_checkpoint(path)
            except (OSError, ValueError) as exc:
                os.replace(path, path.with_name(cls.FILE + ".bad"))
                problems.append(f"{path}: not a surfpatch checkpoint ({exc}): moved aside to {cls.FILE}.bad; the "
                                f"position is read from {LOG_NAME}")
            else:
                if log.exists() and log.stat().st_size > log_bytes:
                    os.truncate(log, log_bytes)  # delivered, never acknowledged: they come again
                return cls(folder, positions, log_bytes, max_log_bytes)
        if log.exists():
            _cut_torn_tail(log)
            if reliable:
                positions = _positions_from_log(log)
        if report is not None:
            for problem in problems:
                report(problem)
        return cls(folder, positions, log_bytes, max_log_bytes, problems)

    def rotated(self, log: "TextIO") -> "TextIO":
        """The log to write on: ``log``, or a new one when it passed ``max_log_bytes``
        (the old one is ``frames.jsonl.1``).  A live receiver calls it as it writes; a
        reliable one's :meth:`save` does."""
        if log.tell() <= self.max_log_bytes:
            return log
        log.close()
        os.replace(self.folder / LOG_NAME, self.folder / f"{LOG_NAME}.1")
        return open(self.folder / LOG_NAME, "a", buffering=1)

    def save(self, positions: "dict[str, tuple[int, int]]", log: "TextIO") -> "TextIO":
        """Checkpoint ``positions`` with the open log file ``log`` (flushed and fsynced
        by the caller); return the log to write on (a new one when it rotated)."""
        self.positions = dict(positions)
        log = self.rotated(log)
        self.log_bytes = log.tell()
        write_atomically(self.folder / self.FILE, json.dumps(
            {"version": 1, "log_bytes": self.log_bytes,
             "positions": {k: list(v) for k, v in self.positions.items()}}))
        return log


_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]")


def _on_disk(stem):
    """What a quarantined record takes on disk: its frames and its reason, in the
    blocks the file system gives them (a small record's two files take 8 KiB, not its
    200 bytes: --quarantine-max-mb 1 held 18.4 MiB when only the frames were counted)."""
    total = 0
    for suffix in (".msg", ".json"):
        try:
            status = stem.with_suffix(suffix).stat()
        except FileNotFoundError:
            continue
        total += max(status.st_size, status.st_blocks * 512)
    return total


class Quarantine:
    """``folder``: the records a sink could not store, the newest within ``max_bytes``."""

    def __init__(self, folder: "str | PathLike[str]", max_bytes: int) -> None:
        self.folder = Path(folder)
        self.max_bytes = max_bytes
        self.kept: "deque[tuple[Path, int]]" = deque()     # (stem, bytes), oldest first
        self.evicted = 0
        if self.folder.is_dir():
            for path in sorted(self.folder.glob("*.msg")):
                self.kept.append((path.with_suffix(""), _on_disk(path.with_suffix(""))))
        self.bytes = sum(size for _, size in self.kept)

    def keep(self, parts: Parts, reason: str, error: str, received_ns: int, sensor: "str | None" = None,
             seq: "int | None" = None, **fields: Any) -> Path:
        """Store one message and why; return the path of its frames.  OSError (a full
        disk) goes to the caller, which counts it."""
        self.folder.mkdir(parents=True, exist_ok=True)
        name = f"{received_ns:020d}_{_UNSAFE.sub('_', str(sensor or 'unknown'))[:64]}_{seq if seq is not None else 'x'}"
        stem = self.folder / f"{name}_{_UNSAFE.sub('_', reason)[:32]}"
        stem.with_suffix(".msg").write_bytes(pack_parts(parts))
        stem.with_suffix(".json").write_text(json.dumps({"reason": reason, "error": error, "received_ns": received_ns,
                                                         "sensor": sensor, "seq": seq, **fields}) + "\n")
        size = _on_disk(stem)
        self.kept.append((stem, size))
        self.bytes += size
        while self.bytes > self.max_bytes and len(self.kept) > 1:
            old, size = self.kept.popleft()
            for suffix in (".msg", ".json"):
                old.with_suffix(suffix).unlink(missing_ok=True)
            self.bytes -= size
            self.evicted += 1
        return stem.with_suffix(".msg")
