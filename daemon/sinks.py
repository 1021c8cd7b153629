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

Every sink has the same metrics, by its ``name`` (:class:`Sinks` keeps them):
``surfpatch_receiver_sink_frames_total{sink}`` (frames it stored),
``surfpatch_receiver_sink_failures_total{sink,reason}`` and
``surfpatch_receiver_sink_write_seconds{sink}``.

A sink may also make a :class:`Scene` (fusion's surface, every ``--fuse-every`` frames)
and offer it with ``self.share_scene(make)``: when another sink ``shows_scenes`` (the
live view), ``make()`` is called once and each such sink's ``scene(scene)`` gets it;
when none does, the scene is never made.

A new sink is a :class:`Sink` subclass and a factory registered with
:func:`register_sink`: ``factory(settings, context)`` returns the sink when the
settings ask for it, else None (``tests/test_contract.py`` adds a toy one).  What is
not a sink: ``frames.jsonl``, the receiver's journal of every record (refused ones
too), which the reliable checkpoint rotates and fsyncs with the acknowledgements; and
``--out/quarantine``, where a record goes when a sink that ``quarantines`` fails it.
"""

import functools
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from os import PathLike
from typing import TYPE_CHECKING, Any

import numpy as np

from surfpatch.codec import Grid

from .outputs import LastGrids, SavedFiles
from .recorder import MAX_STAMP_NS
from .reconstruct import MAX_STREAMS
from .wire import Message

if TYPE_CHECKING:
    from prometheus_client import CollectorRegistry

__all__ = ["Frame", "Scene", "Sink", "Sinks", "SinkContext", "Outcomes", "FilesSink", "RecordingSink", "PublishSink",
           "frame_pose", "open_sinks", "register_sink", "METRIC_TYPES"]

#: A sink's failure to store a frame: (reason, one line), the reason one of the receiver's
#: ERROR_REASONS.
Failure = tuple[str, str]

#: --save types written from the camera's rays (its points).
METRIC_TYPES = frozenset({"pcd", "points", "ply", "obj"})


@dataclass
class Frame:
    """A reconstructed frame: the record's message, its grid, and the frame message
    ``--publish`` sends (packed by the worker; None when nothing publishes)."""
    message: Message
    grid: Grid
    published: "list[Any] | None" = None


@dataclass(frozen=True)
class Scene:
    """A fused surface: ``vertices_m`` (N, 3) float32 metres in the world frame
    ``frame_id``, ``triangles`` (T, 3) uint32 into them, and the capture time of the
    newest frame in it."""
    vertices_m: "np.ndarray"
    triangles: "np.ndarray"
    stamp_ns: int
    frame_id: str = "world"


def frame_pose(frame: Frame) -> "np.ndarray | None":
    """A frame's camera-to-world pose (4 x 4, mm), if its record has one: its grid's
    (a compact record's ``pose=``), else the wire header's (where the encoder puts the
    frame's); None when neither is there."""
    if not np.array_equal(frame.grid.pose, np.eye(4)):
        return np.asarray(frame.grid.pose, dtype=np.float64)
    if frame.message.header.get("pose") is not None:
        return np.reshape(np.asarray(frame.message.header["pose"], dtype=np.float64), (4, 4))
    return None


class Sink:
    """One output of the receiver; see the module doc."""

    #: Its label in the metrics and the logs.
    name = "sink"
    #: Whether a failure keeps the record in --out/quarantine.
    quarantines = False
    needs_rays = False
    max_capture_ns: "int | None" = None
    #: Whether it takes the scenes other sinks make (:meth:`scene`).
    shows_scenes = False

    def write(self, frame: Frame) -> "list[Failure]":
        return []

    def finish(self) -> "list[Failure]":
        return []

    def close(self) -> None:
        pass

    def summary(self) -> "dict[str, Any]":
        """What the receiver's summary says of it (nothing: {})."""
        return {}

    def scene(self, scene: Scene) -> None:
        """A scene another sink made (module doc), for a sink that ``shows_scenes``."""

    def share_scene(self, make: "Callable[[], Scene]") -> None:
        """Offer the scene ``make()`` makes to the other sinks (:class:`Sinks` wires this
        up; alone, a sink has no one to show it to)."""


class Outcomes:
    """What a sink did with each frame, by outcome: ``counts`` for its summary and,
    given a registry, the counter ``name{outcome}`` (every outcome present at 0)."""

    def __init__(self, name: str, documentation: str, outcomes: "Iterable[str]",
                 registry: "CollectorRegistry | None" = None) -> None:
        from collections import Counter
        self.counts: "Counter[str]" = Counter({outcome: 0 for outcome in outcomes})
        self.metric = None
        if registry is not None:
            from .metrics import reason_counter
            self.metric = reason_counter(name, documentation, self.counts, registry, label="outcome")

    def add(self, outcome: str) -> None:
        self.counts[outcome] += 1
        if self.metric is not None:
            self.metric.labels(outcome).inc()


class FilesSink(Sink):
    """``--save`` files in ``--out`` (the last ``--keep-last`` of a sensor kept), and
    with ``--save-last`` each sensor's last frame again at a clean stop."""

    name = "files"
    quarantines = True

    def __init__(self, out: "str | PathLike[str]", types: "Iterable[str]", keep_last: int = 0, save_last: bool = False,
                 progress: "Callable[[], object] | None" = None) -> None:
        self.types = list(types)
        self.files = SavedFiles(out, keep_last, progress=progress)
        self.last = LastGrids(MAX_STREAMS) if save_last else None
        self.needs_rays = bool(METRIC_TYPES & set(self.types))

    def _write(self, message: Message, grid: Grid, types: "Iterable[str]") -> "list[Failure]":
        return [("save_failed", f"--save {ext}: {exc}") for ext, exc in self.files.write(message, grid, types)]

    def write(self, frame: Frame) -> "list[Failure]":
        if self.last is not None:
            self.last.keep(frame.message, frame.grid)
        return self._write(frame.message, frame.grid, self.types) if self.types else []

    def finish(self) -> "list[Failure]":
        if self.last is None:
            return []
        return [failure for message, grid in self.last.values()
                for failure in self._write(message, grid, self.types or ["ply"])]


class RecordingSink(Sink):
    """``--record``: the frames into a new MCAP file (:mod:`.recorder`)."""

    name = "recording"
    max_capture_ns = MAX_STAMP_NS              # a ROS 2 stamp's int32 seconds

    def __init__(self, path: "str | PathLike[str]", encoding: str, points: bool,
                 report: "Callable[[str], object] | None") -> None:
        from .recorder import McapRecorder
        self.recorder = McapRecorder(path, encoding, points, report)
        self.needs_rays = bool(points)

    def write(self, frame: Frame) -> "list[Failure]":
        message = frame.message
        try:
            self.recorder.write(message.sensor, message.seq, message.capture_ns, frame.grid)
        except OSError as exc:               # a full disk: counted, and the frame still goes on
            return [("record_failed", f"--record: {exc.strerror or exc}")]
        return []

    def close(self) -> None:
        self.recorder.close()                # the MCAP summary and index


class PublishSink(Sink):
    """``--publish``: each frame's message on the receiver's PUB socket; ``socket()``
    gives the socket of the moment (a revoked CURVE key rebinds it)."""

    name = "publish"

    def __init__(self, socket: "Callable[[], Any]") -> None:
        self.socket = socket

    def write(self, frame: Frame) -> "list[Failure]":
        self.socket().send_multipart(frame.published, copy=False)
        return []


@dataclass(frozen=True)
class SinkContext:
    """What the receiver lends its sinks: ``publisher()`` (its PUB socket of the
    moment), ``report(line)`` (a warning in its log), ``progress()`` (the watchdog's
    tick, for long work on the loop) and ``registry`` (its metrics, for a sink's own)."""
    publisher: "Callable[[], Any]"
    report: "Callable[[str], object]"
    progress: "Callable[[], object]"
    registry: "CollectorRegistry | None" = None


#: What :func:`register_sink` takes: the sink ``settings`` ask for, or None.
SinkFactory = Callable[["Mapping[str, Any]", SinkContext], "Sink | None"]

_FACTORIES: "list[SinkFactory]" = []
#: The entry point group of sink modules outside this one (``--fuse`` is
#: :mod:`.fusion`); each registers its factories when imported, on the first open.
SINK_ENTRY_POINTS = "surfpatch.sinks"


def _factories() -> "list[SinkFactory]":
    from surfpatch.base import load_entry_points
    load_entry_points(SINK_ENTRY_POINTS)     # a sink that cannot load fails the receiver's start: it was asked for
    return _FACTORIES


def register_sink(factory: SinkFactory) -> SinkFactory:
    """Register ``factory(settings, context)``, which returns the sink the receiver's
    settings ask for or None; sinks are written in the order they were registered."""
    _FACTORIES.append(factory)
    return factory


@register_sink
def _files(s: "Mapping[str, Any]", context: SinkContext) -> "Sink | None":
    if s["out"] and (s["save"] or s["save-last"]):
        return FilesSink(s["out"], s["save"], s["keep-last"], s["save-last"], context.progress)
    return None


@register_sink
def _recording(s: "Mapping[str, Any]", context: SinkContext) -> "Sink | None":
    return RecordingSink(s["record"], s["record-encoding"], s["record-points"], context.report) if s["record"] else None


@register_sink
def _publish(s: "Mapping[str, Any]", context: SinkContext) -> "Sink | None":
    return PublishSink(context.publisher) if s["publish"] else None


def open_sinks(settings: "Mapping[str, Any]", context: SinkContext,
               registry: "CollectorRegistry | None" = None) -> "Sinks":
    """The :class:`Sinks` ``settings`` ask for, in registration order: files, the MCAP
    recording, the PUB socket, then any registered since; their metrics in ``registry``."""
    sinks: "list[Sink]" = []
    try:
        for factory in _factories():
            sink = factory(settings, context)
            if sink is not None:
                sinks.append(sink)
    except BaseException:
        for sink in sinks:                       # what opened before the failure is closed again
            sink.close()
        raise
    return Sinks(sinks, registry)


class Sinks:
    """The receiver's sinks, each written in turn with its metrics kept (module doc)."""

    def __init__(self, sinks: "Iterable[Sink]", registry: "CollectorRegistry | None" = None) -> None:
        self.sinks = list(sinks)
        for sink in self.sinks:
            sink.share_scene = functools.partial(self._share_scene, sink)     # type: ignore[method-assign]
        self.needs_rays = any(sink.needs_rays for sink in self.sinks)
        self.max_capture_ns = min((k.max_capture_ns for k in self.sinks if k.max_capture_ns), default=None)
        self.frames: Any = None
        self.failures: Any = None
        self.seconds: Any = None
        if registry is not None:
            from prometheus_client import Counter, Histogram
            self.frames = Counter("surfpatch_receiver_sink_frames", "frames each sink stored", ["sink"],
                                  registry=registry)
            self.failures = Counter("surfpatch_receiver_sink_failures", "frames a sink could not store, by reason",
                                    ["sink", "reason"], registry=registry)
            self.seconds = Histogram("surfpatch_receiver_sink_write_seconds", "time each sink takes with a frame",
                                     ["sink"], buckets=(0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.5),
                                     registry=registry)
            for sink in self.sinks:
                self.frames.labels(sink.name)
                self.seconds.labels(sink.name)

    def __iter__(self) -> "Iterator[Sink]":
        return iter(self.sinks)

    def __len__(self) -> int:
        return len(self.sinks)

    def write(self, frame: Frame) -> "list[tuple[Sink, list[Failure]]]":
        """``[(sink, failures)]``: the frame to every sink, in order, timed and counted."""
        results: "list[tuple[Sink, list[Failure]]]" = []
        for sink in self.sinks:
            started = time.perf_counter()
            failures = sink.write(frame)
            results.append((sink, self._counted(sink, failures, time.perf_counter() - started)))
        return results

    def finish(self) -> "list[tuple[Sink, list[Failure]]]":
        return [(sink, self._counted(sink, sink.finish())) for sink in self.sinks]

    def _share_scene(self, source: Sink, make: "Callable[[], Scene]") -> None:
        showing = [sink for sink in self.sinks if sink is not source and sink.shows_scenes]
        if showing:                               # else the scene (a decimation, say) is never made
            scene = make()
            for sink in showing:
                sink.scene(scene)

    def summary(self) -> "dict[str, Any]":
        """``{sink name: its summary}`` of the sinks that have one."""
        return {sink.name: said for sink in self.sinks if (said := sink.summary())}

    def _counted(self, sink: "Sink", failures: "list[Failure]", seconds: "float | None" = None) -> "list[Failure]":
        if self.frames is not None:
            for reason, _ in failures:
                self.failures.labels(sink.name, reason).inc()
            if seconds is not None:
                self.seconds.labels(sink.name).observe(seconds)
                if not failures:
                    self.frames.labels(sink.name).inc()
        return failures
