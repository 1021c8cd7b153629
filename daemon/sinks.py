"""The receiver's sinks: where each reconstructed frame goes, in a sensor's order.

A sink is one output (the ``--save`` files, the ``--record`` MCAP, the ``--publish``
socket, and whatever comes next: fusion, a live view).  The receiver builds the sinks
its settings ask for (:func:`open_sinks`) and, on its loop, hands each reconstructed
frame to every one in turn::

    failures = sink.write(frame)          # [(reason, one line), ...]: [] when stored

A sink never raises for a frame it could not store (a full disk, a grid too large for
a type): it returns the failure, which the receiver counts under the reason, logs,
and, for a sink that ``quarantines``, answers by keeping the record in
``--out/quarantine``; the other sinks still get the frame.  Anything else a sink
raises is that record's failure (counted as ``internal``), never the daemon's: the
receiver runs every record under one guard.  ``finish()`` runs at a clean stop (its
failures counted the same way) and ``close()`` last, always.

A sink says what it needs of the workers: ``needs_rays`` (a camera's rays, worked
out off the loop) and ``max_capture_ns`` (the latest capture stamp it can store; a
later one is refused on arrival, before any work).
"""

from dataclasses import dataclass

from .outputs import LastGrids, SavedFiles
from .recorder import MAX_STAMP_NS
from .reconstruct import MAX_STREAMS

__all__ = ["Frame", "Sink", "FilesSink", "RecordingSink", "PublishSink", "open_sinks", "METRIC_TYPES"]

#: --save types written from the camera's rays (its points).
METRIC_TYPES = frozenset({"pcd", "points", "ply", "obj"})


@dataclass
class Frame:
    """A reconstructed frame: the record's message, its grid, and the frame message
    ``--publish`` sends (packed by the worker; None when nothing publishes)."""
    message: object
    grid: object
    published: "list | None" = None


class Sink:
    """One output of the receiver; see the module doc."""

    #: Whether a failure keeps the record in --out/quarantine.
    quarantines = False
    needs_rays = False
    max_capture_ns: "int | None" = None

    def write(self, frame):
        return []

    def finish(self):
        return []

    def close(self):
        pass


class FilesSink(Sink):
    """``--save`` files in ``--out`` (the last ``--keep-last`` of a sensor kept), and
    with ``--save-last`` each sensor's last frame again at a clean stop."""

    quarantines = True

    def __init__(self, out, types, keep_last=0, save_last=False, progress=None):
        self.types = list(types)
        self.files = SavedFiles(out, keep_last, progress=progress)
        self.last = LastGrids(MAX_STREAMS) if save_last else None
        self.needs_rays = bool(METRIC_TYPES & set(self.types))

    def _write(self, message, grid, types):
        return [("save_failed", f"--save {ext}: {exc}") for ext, exc in self.files.write(message, grid, types)]

    def write(self, frame):
        if self.last is not None:
            self.last.keep(frame.message, frame.grid)
        return self._write(frame.message, frame.grid, self.types) if self.types else []

    def finish(self):
        if self.last is None:
            return []
        return [failure for message, grid in self.last.values()
                for failure in self._write(message, grid, self.types or ["ply"])]


class RecordingSink(Sink):
    """``--record``: the frames into a new MCAP file (:mod:`.recorder`)."""

    max_capture_ns = MAX_STAMP_NS              # a ROS 2 stamp's int32 seconds

    def __init__(self, path, encoding, points, report):
        from .recorder import McapRecorder
        self.recorder = McapRecorder(path, encoding, points, report)
        self.needs_rays = bool(points)

    def write(self, frame):
        message = frame.message
        try:
            self.recorder.write(message.sensor, message.seq, message.capture_ns, frame.grid)
        except OSError as exc:               # a full disk: counted, and the frame still goes on
            return [("record_failed", f"--record: {exc.strerror or exc}")]
        return []

    def close(self):
        self.recorder.close()                # the MCAP summary and index


class PublishSink(Sink):
    """``--publish``: each frame's message on the receiver's PUB socket; ``socket()``
    gives the socket of the moment (a revoked CURVE key rebinds it)."""

    def __init__(self, socket):
        self.socket = socket

    def write(self, frame):
        self.socket().send_multipart(frame.published, copy=False)
        return []


def open_sinks(settings, publisher, report, progress):
    """The sinks ``settings`` ask for, in the order they are written: files, the MCAP
    recording, the PUB socket (``publisher()`` gives it)."""
    s, sinks = settings, []
    if s["out"] and (s["save"] or s["save-last"]):
        sinks.append(FilesSink(s["out"], s["save"], s["keep-last"], s["save-last"], progress))
    if s["record"]:
        sinks.append(RecordingSink(s["record"], s["record-encoding"], s["record-points"], report))
    if s["publish"]:
        sinks.append(PublishSink(publisher))
    return sinks
