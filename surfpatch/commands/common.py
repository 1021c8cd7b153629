"""What the subcommands share: argument types, option groups, and running a command
over several inputs.  Nothing here imports the numerics at import time."""

import argparse
import json
import sys
from pathlib import Path

from surfpatch.codec.names import ALIGNMENTS, METHODS, UNITS
from surfpatch.simulators.names import CAMERA_NAMES, POSE_SPEEDS, SCENE_NAMES, SENSOR_NAMES


class UsageError(Exception):
    """Bad input found by the command line itself (exit status 2)."""


def int_in(low, high, what):
    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} must be an integer, got {text!r}") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"{what} must be {low}..{high}, got {value}")
        return value
    return parse


def bind_endpoint(text):
    """A ZeroMQ endpoint to bind, checked as the daemons check theirs (a port past 65535
    wrapped round in libzmq)."""
    from surfpatch.daemon.endpoints import check_endpoint
    try:
        return check_endpoint(text, bind=True)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def float_in(what, low, high, low_open=True, high_open=True):
    """A parser for a number in an interval, with a one-line error naming it."""
    def parse(text):
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} must be a number, got {text!r}") from None
        above = value > low if low_open else value >= low
        below = value < high if high_open else value <= high
        if not (above and below):
            bounds = f"{'>' if low_open else '>='} {low:g}" + (f" and {'<' if high_open else '<='} {high:g}"
                                                               if high != float("inf") else "")
            raise argparse.ArgumentTypeError(f"{what} must be {bounds}, got {text}")
        return value
    return parse


def positive_float(what):
    return float_in(what, 0, float("inf"))


positive_mm = positive_float("a length in mm")


def pitch(text):
    parts = text.split(",")
    if len(parts) not in (1, 2):
        raise argparse.ArgumentTypeError(f"expected MM or ROW_MM,COL_MM, got {text!r}")
    values = [positive_mm(p) for p in parts]
    return (values[0], values[-1])


def list_of(parse, choices=None, what="value"):
    def parse_list(text):
        items = [item.strip() for item in text.split(",") if item.strip()]
        if not items:
            raise argparse.ArgumentTypeError(f"expected a comma-separated list of {what}s")
        if choices is not None:
            bad = [item for item in items if item not in choices]
            if bad:
                raise argparse.ArgumentTypeError(f"unknown {what} {bad[0]!r}: choose from {', '.join(choices)}")
            return items
        return [parse(item) for item in items]
    return parse_list


def frame_size(text):
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    if not (0 < width <= 8192 and 0 < height <= 8192):
        raise argparse.ArgumentTypeError(f"frame size must be 1..8192 pixels a side, got {text}")
    return width, height


def intrinsics(text):
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected FX,FY,CX,CY in pixels, got {text!r}") from None
    if len(values) != 4 or values[0] <= 0 or values[1] <= 0:
        raise argparse.ArgumentTypeError(f"expected FX,FY,CX,CY with FX, FY > 0, got {text!r}")
    return values


def add_input_options(parser):
    group = parser.add_argument_group("input geometry")
    group.add_argument("--plane-spacing", type=positive_mm, default=3.0, metavar="MM",
                       help="meshes: distance between the structured planes (rows) that are encoded "
                            "(default 3, the paper's face setting)")
    group.add_argument("--sample-spacing", type=positive_mm, default=0.25, metavar="MM",
                       help="meshes: distance between samples along a plane (default 0.25)")
    group.add_argument("--align", choices=ALIGNMENTS, default="pca",
                       help="meshes: rotate so the smallest extent is z (pca, default) or keep the "
                            "mesh's own axes (none)")
    group.add_argument("--pitch", type=pitch, default=None, metavar="MM[,MM]",
                       help="depth frames and arrays: row and column pitch in mm (default: from the "
                            "file, else 1)")
    group.add_argument("--units", choices=tuple(UNITS), default=None,
                       help="length unit of a mesh, range grid or .npy/.npz grid (default: mm, but m for a "
                            "Stanford range grid); depth frames are uint16 mm")
    add_camera_options(group)


def add_camera_options(group):
    """A depth image's camera and depth scale (`encode`, `eval` and `replay` alike)."""
    group.add_argument("--intrinsics", default=None, metavar="FX,FY,CX,CY|FILE",
                       help="16-bit depth images: the pinhole camera, in pixels or as a file (Open3D "
                            "PinholeCameraIntrinsic .json, ROS camera_info .yaml: plumb_bob, rational_polynomial "
                            "or equidistant distortion); default: the frame's sidecar <frame>.json 'intrinsics' "
                            "(what simulate writes), else none (a height field).  For a recording it replaces "
                            "the recorded CameraInfo")
    group.add_argument("--depth-scale", type=positive_float("a depth scale (units per metre)"), default=None,
                       metavar="S", help="16-bit depth images and 16UC1/mono16 recordings: units per metre "
                                         "(default: the camera's, a RealSense bag's Depth Units, else 1000, mm; "
                                         "TUM 5000, RealSense D405 10000)")


def add_recording_options(parser):
    """Which topics of a recording (a ROS bag, a ROS 2 bag folder, an .mcap file)."""
    group = parser.add_argument_group("recordings (ROS 1/2 bags, MCAP)")
    group.add_argument("--topic", default=None, metavar="TOPIC",
                       help="the depth image topic (default: the recording's only depth topic)")
    group.add_argument("--camera-info-topic", default=None, metavar="TOPIC",
                       help="the CameraInfo topic (default: camera_info beside the image topic)")
    group.add_argument("--world-frame", default=None, metavar="FRAME",
                       help="with /tf in the recording: the frame each frame's camera pose is in (default: the "
                            "root of the transform tree, map or odom usually)")
    return group


def add_codec_option(group, name, default=None, shown=None, also="", applies=""):
    """``--NAME``, made from the codec's declaration of the setting
    (:data:`surfpatch.codec.params.CODEC_PARAMS`): its type, check, metavar and help are
    the same in every command and in the encoder daemon.  ``default`` is the value the
    command sets (None: left to the codec's rule, :func:`~surfpatch.codec.choose_codec`),
    ``shown`` the default the help states (else the declared one), ``also`` what this
    command adds to the help and ``applies`` to which profile it applies."""
    from surfpatch.codec.params import CODEC_PARAMS
    param = CODEC_PARAMS[name]
    shown = param.default if shown is None else shown
    text = (f"{applies}: " if applies else "") + param.help + (f"; {also}" if also else "") + (f" (default {shown})" if shown is not None else "")
    group.add_argument(f"--{name}", type=None if param.choices else codec_value(name), choices=param.choices,
                       default=default, metavar=param.metavar, help=text.replace("%", "%%"))


def codec_value(name):
    """An argparse type for codec setting ``name``: its declaration's check."""
    from surfpatch.codec.params import CODEC_PARAMS
    param = CODEC_PARAMS[name]

    def parse(text):
        try:
            return param.parse(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    return parse


def add_codec_options(parser, compact=False):
    """The paper profile's options; ``compact``: also with --profile compact, where a
    transform codes its coefficients (the command's defaults are then the codec's rule)."""
    group = parser.add_argument_group("codec (paper profile)")
    add_codec_option(group, "transform", None if compact else "dct", also="with --profile compact, codes that "
                     "transform's coefficients instead of bounding the error" if compact else "")
    add_codec_option(group, "q", None if compact else 100)
    add_codec_option(group, "precision")


def add_scanner_options(parser):
    """The simulated scanner's options (`surfpatch simulate` and `surfpatch demo`)."""
    group = parser.add_argument_group("simulated scanner")
    group.add_argument("--scene", default="tabletop", metavar="{" + ",".join(SCENE_NAMES) + ",FILE}",
                       help="built-in scene or a mesh file (OBJ, PLY, STL, OFF); default tabletop")
    group.add_argument("--units", choices=tuple(UNITS), default=None,
                       help="a mesh file scene's length unit (default mm; m scales it by 1000)")
    group.add_argument("--camera", choices=CAMERA_NAMES, default="pinhole",
                       help="pinhole (z-depth per pixel) or ortho (a regular x-y grid in mm); default pinhole")
    group.add_argument("--size", type=frame_size, default=(640, 480), metavar="WxH",
                       help="frame size (default 640x480)")
    group.add_argument("--pose", choices=tuple(POSE_SPEEDS), default="fixed",
                       help="camera/object motion over time (default fixed)")
    group.add_argument("--sensor", choices=SENSOR_NAMES, default="structured-light",
                       help="sensor noise model (default structured-light, Kinect-like)")
    group.add_argument("--seed", type=int_in(0, 2 ** 63 - 1, "--seed"), default=0, metavar="S",
                       help="noise seed: the same seed gives the same frames (default 0)")
    return group


def add_densify_options(parser):
    group = parser.add_argument_group("densification (section 2.5)")
    group.add_argument("--densify", type=int_in(0, 64, "--densify"), default=0, metavar="M",
                       help="insert M new rows between adjacent planes (default 0: none; the paper uses 3)")
    group.add_argument("--method", choices=METHODS, default="laplace",
                       help="laplace: the paper's Laplace fill; cubic: its proposed 4-plane cubic; "
                            "directional: follows edges that cross a gap at a slant, the lowest error in 71 of 81 "
                            "real cases (results/densifiers.md), for 8-9 times Laplace's time (default laplace)")


def json_safe(figures):
    """NaN (no valid sample to measure) becomes null: JSON has no NaN."""
    return {k: None if isinstance(v, float) and v != v else v for k, v in figures.items()}


def expand(paths, suffixes, what):
    """The files ``paths`` name, a folder standing for its files with ``suffixes``
    (sorted; not recursive); and whether the user named more than one file."""
    files, several = [], len(paths) > 1
    for path in map(Path, paths):
        if path.is_dir():
            entries = sorted(path.iterdir())
            found = [p for p in entries if p.is_file() and p.suffix.lower() in suffixes]
            if not found:
                raise UsageError(f"{path}: a folder with no {what} ({', '.join(suffixes)})")
            taken = {p.name for p in found} | {f"{p.name}.json" for p in found}   # sidecars travel with their files
            left_out = [p.name + ("/" if p.is_dir() else "") for p in entries if p.name not in taken]
            if left_out:                             # said, so a frame in a sub-folder is not lost unseen
                shown = ", ".join(left_out[:5]) + (f" and {len(left_out) - 5} more" if len(left_out) > 5 else "")
                print(f"{path}: {len(found)} {what}; left out {len(left_out)} other entries (sub-folders are not "
                      f"read): {shown}", file=sys.stderr)
            files.extend(found)
            several = True
        else:
            files.append(path)
    return files, several


class Progress:
    """``WHAT: N/TOTAL`` on stderr, rewritten in place at most every ``interval_s``,
    when stderr is a terminal; a log or a pipe gets nothing from it (each command's
    own summary line says what was done)."""

    def __init__(self, what, total=None, stream=None, interval_s=0.5):
        import time
        self.what, self.total, self.stream = what, total, stream or sys.stderr
        self.interval_s, self.count, self._clock = interval_s, 0, time.monotonic
        self.shown, self._last = self.stream.isatty(), -interval_s
        self._drawn = False

    def step(self):
        self.count += 1
        now = self._clock()
        if self.shown and now - self._last >= self.interval_s:
            of = f"/{self.total}" if self.total else ""
            self.stream.write(f"\r{self.what}: {self.count}{of}")
            self.stream.flush()
            self._last, self._drawn = now, True

    def close(self):
        if self._drawn:
            self.stream.write("\r\x1b[K")           # the line cleared for the summary that follows
            self.stream.flush()


#: ``-`` for a file on the command line: stdin as an input, stdout as an output.
STDIO = "-"
#: The most a pipe is read for one input (a float64 .npz of the largest frame is 134 MB).
MAX_STDIN_BYTES = 512 << 20
#: What an input on stdin is, by its first bytes.
_STDIN_KINDS = ((b"\x89PNG", ".png"), (b"II*\x00", ".tif"), (b"MM\x00*", ".tif"), (b"\x93NUMPY", ".npy"),
                (b"PK\x03\x04", ".npz"))


def read_stdin(limit=MAX_STDIN_BYTES):
    """Everything on stdin, at most ``limit`` bytes (UsageError past it)."""
    data = sys.stdin.buffer.read(limit + 1)
    if len(data) > limit:
        raise UsageError(f"stdin: more than the {limit >> 20} MiB one input may be")
    return data


def stdin_as_file(folder):
    """stdin's frame or grid as a file in ``folder``, named by what its bytes are."""
    data = read_stdin()
    suffix = next((suffix for magic, suffix in _STDIN_KINDS if data.startswith(magic)), None)
    if suffix is None:
        raise UsageError("stdin: not a depth frame or grid (PNG, TIFF, .npy or .npz)" if data else "stdin: empty")
    path = Path(folder) / f"stdin{suffix}"
    path.write_bytes(data)
    return path


def write_to_stdout(write, suffix):
    """Run ``write(path)`` on a scratch file with ``suffix`` (the writers choose their
    format by it), then copy that file to stdout."""
    import shutil
    import tempfile
    with tempfile.TemporaryDirectory(prefix="surfpatch-") as scratch:
        path = Path(scratch) / f"stdout{suffix}"
        write(path)
        with open(path, "rb") as written:
            shutil.copyfileobj(written, sys.stdout.buffer)
        sys.stdout.buffer.flush()


def targets(files, several, output, name_of):
    """(input, output path) pairs: ``output`` itself for one input, else a file in the
    folder ``output`` named by ``name_of(input)``.  Refuses to write over an input."""
    output = Path(output)
    if several or output.is_dir():
        if output.exists() and not output.is_dir():
            raise UsageError(f"-o {output}: several inputs need a folder, and this is a file")
        output.mkdir(parents=True, exist_ok=True)
        pairs = [(path, output / name_of(path)) for path in files]
    else:
        pairs = [(files[0], output)]
    inputs = {p.resolve() for p in files}
    for _, target in pairs:
        if target.resolve() in inputs or Path(f"{target}.json").resolve() in inputs:
            raise UsageError(f"-o {target}: that is one of the inputs; it would be overwritten")
    names = [target.resolve() for _, target in pairs]
    if len(set(names)) != len(names):
        raise UsageError(f"-o {output}: two inputs have the same name, so their outputs would collide")
    return pairs


def each(pairs, work):
    """Run ``work(input, output)`` on every pair.  One pair: its error stops the
    command (status 2).  Several: a failure is reported on its line and the rest
    go on; the status is 2 when any failed."""
    from surfpatch.base import SurfpatchError
    if len(pairs) == 1:
        work(*pairs[0])
        return 0
    failed = 0
    for source, target in pairs:
        try:
            work(source, target)
        except (SurfpatchError, UsageError) as exc:
            failed += 1
            print(f"surfpatch: error: {exc}", file=sys.stderr)
    if failed:
        print(f"surfpatch: {failed} of {len(pairs)} inputs failed", file=sys.stderr)
    return 2 if failed else 0


def add_publish_mode(parser):
    """``--mode pub|push``: how a source offers its frames to encoders."""
    parser.add_argument("--mode", choices=("pub", "push"), default="pub",
                        help="pub (default): bind XPUB for encoders with --ingest-mode sub, and wait for a "
                             "subscriber; push: bind PUSH for --ingest-mode pull, losing nothing: each frame "
                             "waits until an encoder takes it (--wait seconds at most)")


def publish_to(endpoint, send, mode="pub", wait_s=10.0):
    """Bind an XPUB (or PUSH) socket on ``endpoint``, run ``send(socket)``, print its summary."""
    import zmq

    from surfpatch.codec import InputError
    from surfpatch.daemon.replay import open_publisher
    context = zmq.Context()
    try:
        socket = open_publisher(context, endpoint, mode, wait_s)
        peer = "a subscriber" if mode == "pub" else "an encoder to pull"
        print(f"publishing ({mode}) on {socket.last_endpoint.decode()}, waiting for {peer}", file=sys.stderr)
        summary = send(socket)
    except zmq.ZMQError as exc:
        raise InputError(f"{endpoint}: {exc}") from None
    except TimeoutError as exc:
        raise InputError(str(exc)) from None
    finally:
        # Bounded, whatever is still open; a PUSH socket has delivered its queue on close.
        context.destroy(linger=2000)
    print(json.dumps(summary))
