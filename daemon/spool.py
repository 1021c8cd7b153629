"""The encoder's on-disk spool: every record it publishes in reliable mode, kept until
every receiver has acknowledged it.

A spool is a folder::

    epoch                  the spool's identity: 16 hex digits, written once (fsynced)
    00000000000000000000.seg   segments, named by the seq of their first entry; a new one
    00000000000000004096.seg   every 4096 entries or max_bytes / 8 (at most 64 MiB)
    acks.json              each receiver's cumulative acknowledgement (rewritten atomically)
    next.spare             the next segment, empty, open before it is needed

A segment is a sequence of entries, each::

    +------+------+-----------+-----------+------------+----------+
    | SPE1 | u32  | u32       | u64 epoch | u64 seq    | body     |
    |      | size | crc32c    |           |            | (size B) |
    +------+------+-----------+-----------+------------+----------+

little-endian; the CRC32C covers epoch, seq and body; the body is the record's
wire parts (:func:`.wire.pack_parts`).  Seqs are consecutive over the spool's life,
across restarts; (epoch, seq) names a record everywhere (receivers deduplicate by
it).

**Durability.**  :meth:`Spool.append` writes an entry into the OS's buffers;
:meth:`Spool.commit` fsyncs the open segment, and only then do the entries count as
stored (the encoder publishes nothing before that).  The encoder commits once per
turn of its loop: the group-commit window is one turn, at most ``commit-ms``.

**Recovery** (:meth:`Spool.open`).  Every segment is read entry by entry.  A torn
tail (a short entry at the very end of the last segment, from a crash mid-write) is
cut off.  An entry whose CRC does not match, or whose header is impossible, is
skipped: when the next intact entry can be found (a scan for its magic and a valid
CRC), the seqs in between become a *gap* (a seq with no entry), which receivers
are told about explicitly; otherwise the rest of the segment is cut off.  Numbering
goes on past every seq the spool or a receiver has seen, so a seq is never reused.

**Descriptors.**  A flood of idle connections at the encoder can take every
descriptor the process may have, so the spool keeps open, ahead of need, the ones its
work takes: the folder (fsynced after a new segment or a trim), the segment being
written, the *next* segment (``next.spare``, renamed when the spool rolls over), and
readers of the last :data:`READERS` older segments read (the segment being written is
read through its own file).  At a rollover the old segment's descriptor, closed, is
the one the next spare takes.  So with no descriptor left it still stores, commits,
rolls over, trims and sends what receivers usually need (the recent segments); only a
reader for an older segment and the acks file need a new one, and fail as a counted
``SpoolError`` the encoder retries (or, for the acks, a position receivers restate).

**Bounds.**  ``max_bytes`` and ``max_age_s``: :meth:`Spool.full` says when the bytes
are used up (the encoder then stops taking frames: PULL ingest sees back-pressure,
SUB ingest counts ``spool_full`` drops), and :meth:`Spool.trim` deletes whole
segments that every receiver has acknowledged, and segments older than
``max_age_s`` whether acknowledged or not (counted as ``evicted``: a receiver that
comes back later is told they are a gap).
"""

import json
import os
import secrets
import struct
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path
from typing import IO

import google_crc32c

__all__ = ["Spool", "SpoolError", "ENTRY_MAGIC", "MAX_ENTRY_BYTES", "write_atomically"]

ENTRY_MAGIC = b"SPE1"
_HEAD = struct.Struct("<4sII")             # magic, body size, crc32c
_NAME = struct.Struct("<QQ")               # epoch, seq
MAX_ENTRY_BYTES = 256 * 2 ** 20            # an entry's body; anything larger is damage
SEGMENT_ENTRIES = 4096                     # entries per segment file
READERS = 8                                # segments kept open for reading (most recent use)
SPARE_NAME = "next.spare"                  # the next segment, opened before it is needed


class SpoolError(OSError):
    """The spool folder cannot be used (not writable, a foreign file, ...)."""


@dataclass
class _Segment:
    path: Path
    first_seq: int
    entries: "dict[int, tuple[int, int]]" = field(default_factory=dict)     # seq -> (offset, size)
    size: int = 0
    written_s: float = 0.0                          # when its last entry was written (monotonic clock)

    @property
    def last_seq(self):
        return max(self.entries) if self.entries else self.first_seq - 1


def _entry_bytes(epoch, seq, body):
    name = _NAME.pack(epoch, seq)
    crc = google_crc32c.extend(google_crc32c.value(name), body)
    return _HEAD.pack(ENTRY_MAGIC, len(body), crc) + name + body


#: Seqs a spool issues stay below this: every later sum and the wire's u64 hold them.
SEQ_LIMIT = 1 << 62


class Spool:
    """An open spool (one process at a time: the encoder)."""

    def __init__(self, folder: "str | PathLike[str]", max_bytes: int = 1 << 30, max_age_s: float = 3600.0) -> None:
        self.folder = Path(folder)
        self.max_bytes = int(max_bytes)
        self.max_age_s = float(max_age_s)
        self.segments: "list[_Segment]" = []       # oldest first; a seq with no entry is a gap
        self.acks: "dict[str, int]" = {}           # receiver id -> highest seq acknowledged
        self.counts = {"recovered": 0, "torn_tail_bytes": 0, "corrupt_entries": 0, "evicted": 0, "trimmed": 0}
        self._file: "IO[bytes] | None" = None
        self._spare: "IO[bytes] | None" = None     # next.spare, open for appending
        self._readers: "OrderedDict[Path, IO[bytes]]" = OrderedDict()  # least recently read first
        self._folder_fd = None
        self._uncommitted = 0
        self._acks_changed = False
        self._roll = False                  # the next append starts a new segment (after a write error)
        self.problems: "list[str]" = []     # what was wrong with the files found, moved aside (the encoder logs it)
        self.next_seq = self.durable_seq = 0
        self.opened_seq = 0                 # next_seq when it opened: later seqs were issued by this opening
        # Segments roll over well before the byte bound: only whole segments are
        # trimmed, so one segment must never be the whole spool.
        self._segment_bytes = max(1, min(64 << 20, self.max_bytes // 8))

    # ------------------------------------------------------------------ opening
    @classmethod
    def open(cls, folder: "str | PathLike[str]", max_bytes: int = 1 << 30, max_age_s: float = 3600.0) -> "Spool":
        spool = cls(folder, max_bytes, max_age_s)
        spool._open()
        return spool

    def _open(self):
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            epoch_file = self.folder / "epoch"
            if epoch_file.exists():
                text = epoch_file.read_text().strip()
                if len(text) != 16 or any(ch not in "0123456789abcdef" for ch in text):
                    raise SpoolError(f"spool {self.folder}: its epoch file is not 16 hex digits")
                self.epoch = int(text, 16)
            else:
                self.epoch = secrets.randbits(63)
                write_atomically(epoch_file, f"{self.epoch:016x}\n")
            self.acks = self._read_acks(self.folder / "acks.json")
            names = []
            for path in sorted(p for p in self.folder.iterdir() if p.suffix == ".seg"):
                if not (path.stem.isdigit() and int(path.stem) < SEQ_LIMIT):
                    # A seq no spool issues (a 25-digit name): believed, it made every later seq overflow.
                    os.replace(path, path.with_name(path.name + ".bad"))
                    self.problems.append(f"spool {self.folder}: {path.name} is not a segment name: moved aside to "
                                         f"{path.name}.bad (its records are not sent)")
                else:
                    names.append(path)
            for index, path in enumerate(names):
                self._recover(path, int(path.stem), last=index == len(names) - 1)
            self._folder_fd = os.open(self.folder, os.O_RDONLY)
            self._arm_spare()
        except OSError as exc:
            if isinstance(exc, SpoolError):
                raise
            raise SpoolError(f"spool {self.folder}: {exc.strerror or exc}") from None
        # Never reuse a seq a receiver may have seen: past every entry, every segment
        # name and every acknowledgement (a damaged last entry may have been delivered).
        self.next_seq = max([s.last_seq + 1 for s in self.segments] + [s.first_seq for s in self.segments]
                            + [a + 1 for a in self.acks.values()] + [0])
        self.durable_seq = self.opened_seq = self.next_seq

    def _read_acks(self, path):
        """The acknowledgements in ``acks.json``; one that is not whole numbers of seqs
        (Infinity, 1e30, 2^64) is moved aside and reported, and the receivers say where
        they are in their hellos."""
        if not path.exists():
            return {}
        try:
            acks = json.loads(path.read_text())
            if not isinstance(acks, dict) or not all(isinstance(v, int) and not isinstance(v, bool)
                                                     and -1 <= v < SEQ_LIMIT for v in acks.values()):
                raise ValueError("not a map of receiver names to seqs")
            return {str(k): v for k, v in acks.items()}
        except ValueError as exc:
            os.replace(path, path.with_name("acks.json.bad"))
            self.problems.append(f"spool {self.folder}: acks.json: {exc}: moved aside to acks.json.bad; receivers "
                                 "say where they are when they connect")
            return {}

    def _recover(self, path, first_seq, last):
        data = path.read_bytes()
        # Its age read once off the wall clock, kept on the monotonic one: a clock that
        # steps later (an NTP correction of days) ages nothing.
        age_s = max(0.0, time.time() - path.stat().st_mtime)
        segment = _Segment(path, first_seq, written_s=time.monotonic() - age_s)
        offset, expected = 0, first_seq
        while offset < len(data):
            entry = self._parse(data, offset)
            if entry is None:
                resume = self._resync(data, offset + 1)
                if resume is not None:          # damage with intact entries after it
                    self.counts["corrupt_entries"] += 1
                    offset = resume
                    continue
                if last and self._runs_past_end(data, offset):
                    self.counts["torn_tail_bytes"] += len(data) - offset    # a crash mid-write
                else:
                    self.counts["corrupt_entries"] += 1
                data = data[:offset]            # nothing intact follows: cut it off
                with open(path, "r+b") as f:
                    f.truncate(offset)
                    os.fsync(f.fileno())
                break
            epoch, seq, size = entry
            if epoch == self.epoch and seq >= expected:
                segment.entries[seq] = (offset, size)
                expected = seq + 1
                self.counts["recovered"] += 1
            else:
                self.counts["corrupt_entries"] += 1     # a foreign or out-of-order entry: skipped
            offset += _HEAD.size + _NAME.size + size
        segment.size = len(data)
        self.segments.append(segment)

    def _parse(self, data, offset):
        """(epoch, seq, body size) of an intact entry at ``offset``, else None."""
        end_head = offset + _HEAD.size + _NAME.size
        if end_head > len(data):
            return None
        magic, size, crc = _HEAD.unpack_from(data, offset)
        if magic != ENTRY_MAGIC or size > MAX_ENTRY_BYTES or end_head + size > len(data):
            return None
        name = data[offset + _HEAD.size:end_head]
        if google_crc32c.extend(google_crc32c.value(name), data[end_head:end_head + size]) != crc:
            return None
        epoch, seq = _NAME.unpack(name)
        return epoch, seq, size

    def _runs_past_end(self, data, offset):
        """True when the entry at ``offset`` is cut short by the end of the data."""
        if offset + _HEAD.size > len(data):
            return True
        magic, size, _ = _HEAD.unpack_from(data, offset)
        return magic == ENTRY_MAGIC and offset + _HEAD.size + _NAME.size + size > len(data)

    def _resync(self, data, start):
        """Offset of the next intact entry after damage, or None."""
        position = data.find(ENTRY_MAGIC, start)
        while position >= 0:
            if self._parse(data, position) is not None:
                return position
            position = data.find(ENTRY_MAGIC, position + 1)
        return None

    # ------------------------------------------------------------------ writing
    @property
    def stored_bytes(self) -> int:
        return sum(s.size for s in self.segments)

    def full(self) -> bool:
        return self.stored_bytes >= self.max_bytes

    def append(self, body: bytes) -> int:
        """Write one entry (not yet durable: see :meth:`commit`); return its seq."""
        if len(body) > MAX_ENTRY_BYTES:
            raise ValueError(f"a spool entry holds at most {MAX_ENTRY_BYTES} bytes, got {len(body)}")
        segment = self.segments[-1] if self.segments else None
        if (segment is None or self._roll or len(segment.entries) >= SEGMENT_ENTRIES
                or segment.size >= self._segment_bytes):
            segment = self._new_segment()
        seq = self.next_seq
        entry = _entry_bytes(self.epoch, seq, body)
        try:
            if self._file is None:
                self._file = open(segment.path, "a+b")       # read too: sending it needs no descriptor
            self._file.write(entry)
        except OSError as exc:
            # A full disk or a lost mount: this record is not stored (its seq is not
            # used), and the next goes to a new segment, since this one may end in part
            # of an entry.
            self._give_up_file()
            raise SpoolError(f"spool {segment.path}: {exc.strerror or exc}: record not stored") from None
        segment.entries[seq] = (segment.size, len(body))
        segment.size += len(entry)
        segment.written_s = time.monotonic()
        self.next_seq += 1
        self._uncommitted += 1
        return seq

    def _give_up_file(self):
        """Forget the open segment file after a write error: the next append starts a
        segment of its own."""
        if self._file is not None:
            try:
                self._file.close()
            except OSError:
                pass
            self._file = None
        self._roll = True

    def _new_segment(self):
        self.commit()
        path = self.folder / f"{self.next_seq:020d}.seg"
        try:
            if self._spare is None:
                self._arm_spare()
            os.replace(self.folder / SPARE_NAME, path)     # renaming takes no descriptor
            self._sync_folder()
        except OSError as exc:
            if self._spare is not None and not (self.folder / SPARE_NAME).exists():
                self._spare.close()                         # gone from the folder: open another next time
                self._spare = None
            raise SpoolError(f"spool {path}: {exc.strerror or exc}: record not stored") from None
        self._close_file()
        self._file, self._spare, self._roll = self._spare, None, False
        segment = _Segment(path, self.next_seq, written_s=time.monotonic())
        self.segments.append(segment)
        try:
            self._arm_spare()
        except OSError:
            pass                                # no descriptor now: the next rollover tries again
        return segment

    def _arm_spare(self):
        """Open the next segment (empty) now, so rolling over needs no descriptor."""
        if self._spare is None:
            self._spare = open(self.folder / SPARE_NAME, "a+b")      # appends land at the end after reads
            self._spare.truncate(0)

    def _sync_folder(self):
        if self._folder_fd is None:
            _fsync_folder(self.folder)
        else:
            os.fsync(self._folder_fd)

    def commit(self) -> int:
        """Make every appended entry durable (fsync); return how many were committed.
        ``durable_seq`` is then the first seq not yet stored: only seqs below it may
        be sent."""
        committed, self._uncommitted = self._uncommitted, 0
        if self._file is not None and committed:
            try:
                self._file.flush()
                os.fsync(self._file.fileno())
            except OSError as exc:
                # After a failed fsync the page cache cannot be trusted: the batch is
                # taken out of the index, so receivers are told of it as a gap.
                segment = self.segments[-1]
                for seq in range(self.next_seq - committed, self.next_seq):
                    segment.entries.pop(seq, None)
                path = self._file.name
                self._give_up_file()
                self.durable_seq = self.next_seq
                raise SpoolError(f"spool {path}: {exc.strerror or exc}: {committed} records not stored "
                                 f"(sent as a gap)") from None
        self.durable_seq = self.next_seq
        return committed

    def _close_file(self):
        if self._file is not None:
            self.commit()
            self._file.close()
            self._file = None

    def close(self) -> None:
        self._close_file()
        self._save_acks()
        for file in [self._spare, *self._readers.values()]:
            if file is not None:
                file.close()
        self._spare, self._readers = None, OrderedDict()
        if self._folder_fd is not None:
            os.close(self._folder_fd)
            self._folder_fd = None

    # ------------------------------------------------------------------ reading
    def next_stored(self, seq: int) -> "int | None":
        """The smallest stored seq >= ``seq``, or None: the seqs before it are a gap."""
        for segment in self.segments:
            if segment.entries and segment.last_seq >= seq:
                for candidate in range(max(seq, segment.first_seq), segment.last_seq + 1):
                    if candidate in segment.entries:
                        return candidate
        return None

    def read(self, seq: int) -> "bytes | None":
        """The body of entry ``seq``; None when it has none (damaged, evicted, trimmed)."""
        for segment in reversed(self.segments):
            if segment.first_seq <= seq:
                place = segment.entries.get(seq)
                if place is None:
                    return None
                writing = self._file is not None and segment is self.segments[-1]
                offset, size = place
                try:
                    reader = self._file if writing and self._file is not None else self._reader(segment.path)
                    reader.seek(offset + _HEAD.size + _NAME.size)
                    return reader.read(size)
                except OSError as exc:           # no descriptor left (a connection flood), a lost disk
                    raise SpoolError(f"spool {segment.path}: {exc.strerror or exc}: record {seq} not read "
                                     "now") from None
        return None

    def _reader(self, path):
        reader = self._readers.pop(path, None)
        if reader is None:
            reader = open(path, "rb")
            if len(self._readers) >= READERS:
                self._readers.popitem(last=False)[1].close()
        self._readers[path] = reader
        return reader

    # ------------------------------------------------------------------ acks and trimming
    def acknowledge(self, receiver: str, seq: int) -> None:
        """Record that ``receiver`` has every entry up to ``seq``."""
        if seq > self.acks.get(receiver, -1):
            self.acks[receiver] = min(seq, self.next_seq - 1)
            self._acks_changed = True

    def forget(self, receiver: str) -> None:
        """Keep nothing more for ``receiver`` (it expired)."""
        if self.acks.pop(receiver, None) is not None:
            self._acks_changed = True

    def _save_acks(self):
        self._acks_changed = False
        try:
            write_atomically(self.folder / "acks.json", json.dumps(self.acks))
        except OSError:
            pass                            # receivers restate their position when they connect

    def trim(self, now_s: "float | None" = None) -> int:
        """Delete segments every receiver has acknowledged, and segments older than
        max_age_s (their unacknowledged entries counted as evicted); never the open one.
        Ages are on the monotonic clock (``now_s``: a ``time.monotonic()`` reading)."""
        now_s = time.monotonic() if now_s is None else now_s
        acked_by_all = min(self.acks.values()) if self.acks else -1
        removed = 0
        while len(self.segments) > 1:
            oldest = self.segments[0]
            expired = now_s - oldest.written_s > self.max_age_s
            if oldest.last_seq > acked_by_all and not expired:
                break
            self.counts["evicted"] += sum(1 for seq in oldest.entries if seq > acked_by_all)
            self.counts["trimmed"] += len(oldest.entries)
            try:
                oldest.path.unlink(missing_ok=True)
            except OSError as exc:
                raise SpoolError(f"spool {oldest.path}: {exc.strerror or exc}: not trimmed") from None
            reader = self._readers.pop(oldest.path, None)
            if reader is not None:
                reader.close()
            self.segments.pop(0)
            removed += 1
        if removed:
            try:
                self._sync_folder()
            except OSError as exc:
                raise SpoolError(f"spool {self.folder}: {exc.strerror or exc}: trimmed, not yet durable") from None
        if removed or self._acks_changed:        # so a crash forgets at most one trim interval of acks
            self._save_acks()
        return removed


def write_atomically(path: "str | PathLike[str]", text: str) -> None:
    """Replace ``path`` with ``text``: written beside it, fsynced, renamed, the folder fsynced."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_folder(path.parent)


def _fsync_folder(folder):
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
