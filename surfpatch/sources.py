"""Where frames come from: one front door for every command that reads them.

``open_source(inputs, options)`` looks at what a user named and returns the source
that reads it, so no command tells recordings from files itself::

    with open_source(["my.bag"], SourceOptions(depth_scale=1000.0)) as source:
        print(source.describe())                  # what it is, on one line
        for frame in source.frames():             # SourceFrame, in order
            grid = frame.load()                   # the Grid (SurfpatchError: this frame only)
            depth, fields = frame.wire()          # or as a scanner sends it
    source.skipped                                # {reason: count}: what could not be read

The kinds:

- :class:`FileSource`: depth frames (uint16 PNG/TIFF), grids (.npy/.npz), range grids
  and meshes, and folders of them (sorted by name; what a folder holds besides is
  named on stderr), each loaded as ``encode`` loads it (the options' camera, depth
  scale, pitch, units and mesh resampling).  A file that fails fails alone.
- :class:`RecordingSource`: one ROS 1 bag, ROS 2 bag folder or MCAP file's depth
  topic, each frame with the CameraInfo beside it and its header stamp; a message that
  cannot be read is skipped and counted, and a recording cut short gives the complete
  messages it holds (``damage`` says so in one line).
- :class:`SimulatorSource`: ``sim:SCENE``, frames the simulator renders (the demo's
  scanner), with the settings of ``options.simulator``; each frame's ``detail`` is the
  rendered frame, its ground truth included.

A new kind of source (an SDK camera, a live stream) is a class with ``claims(path)``,
``frames()``, ``describe()``, ``what``, ``stem``, ``count``, ``has_stamps``,
``takes_camera`` (whether ``--intrinsics`` may replace its camera), ``skipped``,
``damage`` and the context manager, registered with :func:`register_source`: ``encode``,
``replay`` and ``bench`` then read it (``tests/test_contract.py`` adds a toy one).  A
module of sources outside this one (:mod:`surfpatch.realsense`, or another package's)
is named under the ``surfpatch.sources`` entry point group and imported on first use.
"""

import sys
from dataclasses import dataclass
from pathlib import Path

from surfpatch.codec.names import INPUT_SUFFIXES

from .commands.common import UsageError, expand

__all__ = ["SourceOptions", "SourceFrame", "FileSource", "RecordingSource", "SimulatorSource", "open_source",
           "register_source", "is_stream"]


@dataclass(frozen=True)
class SourceOptions:
    """How frames are read (the commands' input options; None: the file's own)."""
    camera: "dict | None" = None                 # a Camera config (--intrinsics), for depth images
    depth_scale: "float | None" = None           # units per metre of 16-bit depth
    pitch_mm: "tuple | None" = None
    units: "str | None" = None
    plane_spacing_mm: float = 3.0                # meshes: resampling
    sample_spacing_mm: float = 0.25
    align: str = "pca"
    densify_m: int = 0                           # keep every (m+1)-th row: what eval encodes
    topic: "str | None" = None                   # recordings
    camera_info_topic: "str | None" = None
    world_frame: "str | None" = None             # recordings: the /tf frame poses are in
    allow_empty: bool = False                    # a frame with nothing in view is still a frame (replay)
    #: ``sim:SCENE``: build_simulator's settings (camera, sensor, size, pose, fps, seed,
    #: units) and ``frames``, how many to render.
    simulator: "dict | None" = None

    @classmethod
    def of(cls, args, **changes):
        """The options of parsed command-line ``args`` (what each command has of them)."""
        from surfpatch.camera_files import read_intrinsics
        intrinsics = getattr(args, "intrinsics", None)
        values = {"camera": read_intrinsics(intrinsics) if intrinsics else None,
                  **{field: getattr(args, name) for field, name in (
                      ("depth_scale", "depth_scale"), ("pitch_mm", "pitch"), ("units", "units"),
                      ("plane_spacing_mm", "plane_spacing"), ("sample_spacing_mm", "sample_spacing"),
                      ("align", "align"), ("topic", "topic"), ("camera_info_topic", "camera_info_topic"),
                      ("world_frame", "world_frame"))
                     if getattr(args, name, None) is not None}}
        return cls(**{**values, **changes})


@dataclass
class SourceFrame:
    """One frame of a source: ``name`` (a file's path, or ``RECORDING#NNNNNN``),
    ``index`` (its place in the source), and how to read it."""
    name: str
    index: int
    _load: object
    _wire: object
    capture_ns: "int | None" = None              # a recording's header stamp
    detail: object = None                        # what the source knows besides (a rendered frame's truth)

    def load(self):
        """Its :class:`~surfpatch.codec.Grid` (SurfpatchError for this frame alone)."""
        return self._load()

    def wire(self):
        """(depth array, wire header fields): the frame as a scanner sends it."""
        return self._wire()


class FileSource:
    """Files and folders of frames, grids or meshes (see the module doc)."""

    kind = "files"
    has_stamps = False                           # no capture times: sent at a rate
    takes_camera = True
    damage = None                                # a file that cannot be read is its own error

    def __init__(self, paths, options, suffixes=INPUT_SUFFIXES, what="inputs", alone=True):
        if alone and (options.topic or options.camera_info_topic or options.world_frame):
            # (with recordings beside it, they are theirs)
            raise UsageError("--topic, --camera-info-topic and --world-frame are for a recording (a ROS bag or "
                             "MCAP), and no input is one")
        self.options = options
        self.files, self.several = expand(paths, suffixes, what)
        self.count = len(self.files)             # frames it holds (None: not known before reading)
        self.skipped = {}

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def describe(self):
        return f"{len(self.files)} file{'s' if len(self.files) != 1 else ''}"

    def load(self, path):
        from surfpatch.codec import load_dense
        o = self.options
        return load_dense(path, o.densify_m, o.plane_spacing_mm, o.sample_spacing_mm, pitch_mm=o.pitch_mm,
                          align=o.align, units=o.units, camera=o.camera, depth_scale=o.depth_scale,
                          allow_empty=o.allow_empty)

    def frames(self):
        from surfpatch.daemon.grids import grid_frame
        for index, path in enumerate(self.files):
            yield SourceFrame(str(path), index, lambda path=path: self.load(path),
                              lambda path=path: grid_frame(self.load(path)))


_STREAMS: list = []
#: The entry point group of source modules: each registers its kinds when imported
#: (surfpatch's own RealSense source is one; another package can add its camera).
SOURCE_ENTRY_POINTS = "surfpatch.sources"


def _stream_kinds():
    """The registered kinds, the entry points' modules imported on first use (their
    SDKs load later still, when a camera is opened).  One that fails to import is
    named in one line and left out: a broken plugin must not take the built-in sources
    with it."""
    from surfpatch.base import load_entry_points
    load_entry_points(SOURCE_ENTRY_POINTS, lambda entry, exc: print(
        f"surfpatch: warning: source {entry.name} ({entry.value}) did not load: {exc}", file=sys.stderr))
    return _STREAMS


def register_source(cls):
    """Register a stream source (a class decorator): ``cls.claims(path)`` says whether
    it reads ``path``, and ``cls(path, options)`` opens it.  :func:`open_source` asks
    each registered kind before taking the inputs as files, those named by a
    ``PREFIX`` (``sim:``, ``realsense:``) first, so ``realsense:rec.db3`` is the SDK's
    and ``rec.db3`` the recording reader's."""
    if cls not in _STREAMS:
        _STREAMS.append(cls)
        _STREAMS.sort(key=lambda kind: not hasattr(kind, "PREFIX"))
    return cls


@register_source
class RecordingSource:
    """One recording's depth topic (see the module doc)."""

    kind = "recording"
    has_stamps = True                            # each frame's header stamp
    takes_camera = True                          # --intrinsics replaces its CameraInfo

    @classmethod
    def claims(cls, path):
        from surfpatch.bags import is_recording
        return is_recording(path)

    def __init__(self, path, options):
        from surfpatch.bags import DepthRecording
        self.path, self.options = Path(path), options
        self.recording = DepthRecording(path, options.topic, options.camera_info_topic, options.depth_scale,
                                        options.camera, options.world_frame)
        self.count = None
        self.stem = self.path.stem               # what its frames' outputs are named after

    def __enter__(self):
        self.recording.__enter__()               # the topics found before anything is read
        return self

    def __exit__(self, *exc):
        return self.recording.__exit__(*exc)

    @property
    def skipped(self):
        return self.recording.skipped.reasons

    @property
    def what(self):
        """What its frames are, in a message: the recording's topic."""
        return self.recording.topic

    @property
    def damage(self):
        """One line on a recording read without its index (cut short, say), else None."""
        recording = self.recording
        if recording.damage is None:
            return None
        return (f"{self.path} is damaged ({recording.damage}): read the {recording.messages_read} complete "
                "messages it holds")

    def describe(self):
        recording = self.recording
        camera = "--intrinsics" if self.options.camera is not None else recording.camera_topic or "nowhere (none)"
        scale = f", {recording.depth_scale:g} units a metre from {recording.depth_units_topic}" \
            if recording.depth_units_topic else ""
        poses = f", poses from {' and '.join(recording.tf_topics)}" if recording.tf_topics else ""
        return f"{self.path}: {recording.topic}, camera from {camera}{scale}{poses}"

    def frames(self):
        for index, frame in enumerate(self.recording.frames()):
            yield SourceFrame(f"{self.path}#{index:06d}", index, lambda frame=frame: frame.grid(self.options.pitch_mm),
                              lambda frame=frame: (frame.depth_mm, frame.wire_fields()), frame.capture_ns)


@register_source
class SimulatorSource:
    """``sim:SCENE``: frames rendered by the simulator (see the module doc), each when it
    is reached; frame 0 with nothing in view is refused, saying why."""

    kind = "simulator"
    has_stamps = False                           # sent at a rate, stamped when sent
    takes_camera = False                         # its camera is the scene's
    damage = None
    PREFIX = "sim:"
    #: Frames rendered when the options do not say how many.
    FRAMES = 30

    @classmethod
    def claims(cls, path):
        return str(path).startswith(cls.PREFIX)

    def __init__(self, path, options):
        from surfpatch.simulators import build_simulator
        settings = dict(options.simulator or {})
        self.count = int(settings.pop("frames", self.FRAMES))
        self.stem = str(path)[len(self.PREFIX):] or "tabletop"
        self.what = f"the simulator's {self.stem}"
        self.options, self.skipped = options, {}
        self.simulator = build_simulator(self.stem, **settings)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def describe(self):
        camera = self.simulator.camera
        return f"{self.count} simulated frames of {self.stem} ({camera.kind} {camera.width}x{camera.height})"

    def frames(self):
        from surfpatch.base import InputError
        from surfpatch.codec import Grid
        from surfpatch.simulators import simulated_wire
        for index in range(self.count):
            rendered = self.simulator.render(index)
            why = self.simulator.why_empty(rendered) if index == 0 and not self.options.allow_empty else None
            if why:
                raise InputError(why)
            depth, fields = simulated_wire(rendered, self.simulator.camera)
            yield SourceFrame(f"{self.PREFIX}{self.stem}#{index:06d}", index,
                              lambda depth=depth, fields=fields: Grid.of_frame(depth, *fields["pitch_mm"],
                                                                                camera=fields.get("camera")),
                              lambda depth=depth, fields=fields: (depth, fields), detail=rendered)


def is_stream(path):
    """Whether a registered stream source (a recording, a camera) reads ``path``."""
    return any(kind.claims(path) for kind in _stream_kinds())


def open_source(inputs, options, *, command="this command", suffixes=INPUT_SUFFIXES, what="inputs", alone=True):
    """The source of what ``inputs`` name: one recording, or files and folders.
    UsageError (one line) for what cannot be read together; ``alone=False`` when
    recordings are read beside these inputs (a recording's options are then theirs)."""
    for kind in _stream_kinds():
        streams = [path for path in inputs if kind.claims(path)]
        if not streams:
            continue
        if len(inputs) != 1:
            raise UsageError(f"{command} takes one {kind.kind} at a time"
                             + (" (a ROS bag, a ROS 2 bag folder or an .mcap file)" if kind is RecordingSource else ""))
        if options.camera is not None and not kind.takes_camera:
            raise UsageError(f"a {kind.kind}'s camera is its own; --intrinsics is for depth images and recordings")
        return kind(streams[0], options)
    return FileSource(inputs, options, suffixes, what, alone)

