"""Daemon settings, declared as data.

Each daemon has one table of :class:`Setting` rows (name, type, default, validation,
help).  Values are layered, each layer overriding the one before::

    defaults  <  TOML file (--config FILE)  <  environment (SURFPATCH_<NAME>)  <  command line

A TOML file holds a flat table of the same names (``transform = "dct"``); the
environment spells them in upper case with dashes as underscores
(``SURFPATCH_METRICS_PORT=9101``); list settings take comma-separated values there.
Unknown names in a file are an error, so a typo is never silently ignored; so is a
setting the others make moot (``spool`` with ``delivery = "live"``, a setting's
``needs``), and the codec settings go through the same check as ``surfpatch encode``'s
options (:func:`surfpatch.codec.choose_codec`): what any layer sets must take effect.
"""

import argparse
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

try:
    import tomllib
except ModuleNotFoundError:           # Python 3.10: the same parser as a package
    import tomli as tomllib  # type: ignore[no-redef]

import tomli_w

from surfpatch.codec.names import METHODS
from surfpatch.codec.params import CODEC_PARAMS
from surfpatch.base import SurfpatchError

from .endpoints import check_endpoint
from .pool import WORKER_KINDS

__all__ = ["Setting", "Settings", "ConfigError", "ENCODER_SETTINGS", "RECEIVER_SETTINGS", "resolve", "add_arguments",
           "format_config"]


class ConfigError(SurfpatchError):
    """A bad setting: names the setting, the layer it came from and the problem."""


def _choice(*options):
    def check(value):
        if value not in options:
            raise ValueError(f"must be one of {', '.join(options)}")
    check.options = options              # shown in --help as {a,b}
    return check


def _between(low, high):
    def check(value):
        if not low <= value <= high:
            raise ValueError(f"must be {low}..{high}")
    return check


def _endpoints(value):
    """Endpoints to connect to (:mod:`.endpoints`)."""
    for endpoint in value:
        check_endpoint(endpoint)


def _endpoint(value):
    """An endpoint to bind."""
    if value is not None:
        check_endpoint(value, bind=True)


@dataclass(frozen=True)
class Setting:
    name: str
    type: type
    default: object
    help: str
    check: "Callable[[Any], object] | None" = None
    metavar: "str | None" = None
    reloadable: bool = False     # takes effect on SIGHUP
    #: ``(other setting, its values)``: this one applies only when the other has one
    #: of them (``None``: when the other is set at all); set otherwise, it is refused.
    needs: "tuple | None" = None

    @classmethod
    def of_codec(cls, name: str, default: Any = None, applies: str = "") -> "Setting":
        """The reloadable setting of codec parameter ``name``, from its declaration
        (:data:`surfpatch.codec.params.CODEC_PARAMS`): its type, check, metavar and help;
        ``default`` is the daemon's (None: the codec's), ``applies`` says to which profile."""
        param = CODEC_PARAMS[name]

        def check(value: Any) -> None:
            param.parse(value)
        check.options = param.choices  # type: ignore[attr-defined]
        return cls(name, param.type, param.default if default is None else default,
                   f"{applies}: {param.help}" if applies else param.help, check, param.metavar, reloadable=True)

    @property
    def env(self) -> str:
        return "SURFPATCH_" + self.name.upper().replace("-", "_")

    def convert(self, value: Any, layer: str) -> Any:
        try:
            value = self._typed(value)
            if self.check is not None and value is not None:
                self.check(value)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{self.name} (from {layer}): {exc}") from None
        return value

    def _typed(self, value):
        """``value`` (a TOML value, or text from the environment) as the setting's type."""
        if self.type is list:
            if isinstance(value, str):
                value = [v.strip() for v in value.split(",") if v.strip()]
            if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
                raise ValueError("must be a list of strings")
            return value
        if self.type is bool:
            if isinstance(value, bool):
                return value
            lowered = value.lower() if isinstance(value, str) else None
            if lowered not in ("1", "0", "true", "false", "yes", "no", "on", "off"):
                raise ValueError("must be true or false")
            return lowered in ("1", "true", "yes", "on")
        if value is None:
            return None
        if self.type in (int, float) and isinstance(value, bool):
            raise ValueError(f"must be a {self.type.__name__}")
        if self.type is int and isinstance(value, float) and not value.is_integer():
            raise ValueError(f"must be an integer, got {value!r}")      # q = 2.5 is not Q 2
        return self.type(value)


_RELIABLE = ("delivery", ("reliable",))
_FUSE = ("fuse", None)
_LIVE = (("live-view", "live-view-mcap"), None)

_COMMON = [
    Setting("config", str, None, "TOML file of settings (flat table of these names)", metavar="FILE"),
    Setting("metrics-port", int, 0, "serve Prometheus metrics on 127.0.0.1:PORT (0: off)", _between(0, 65535),
            metavar="PORT"),
    Setting("metrics-host", str, "127.0.0.1", "address the metrics endpoint binds"),
    Setting("log-format", str, "plain", "log lines as plain text or JSON lines", _choice("plain", "json")),
    Setting("log-level", str, "info", "log level", _choice("debug", "info", "warning", "error")),
    Setting("linger-ms", int, 1000, "how long close() may wait to flush messages (bounded shutdown)",
            _between(0, 60000), metavar="MS"),
    Setting("drain-s", float, 3.0, "on SIGTERM, how long to wait for in-flight work", _between(0, 60), metavar="S"),
]

ENCODER_SETTINGS = [
    Setting("ingest", list, [], "endpoint(s) of scanners to connect to (repeat, or comma-separated)", _endpoints,
            metavar="ENDPOINT"),
    Setting("ingest-mode", str, "sub", "sub: subscribe to a publishing scanner (drops are counted); "
            "pull: lossless back-pressure from a pushing scanner", _choice("sub", "pull")),
    Setting("publish", str, None, "endpoint to bind for records (PUB; ROUTER with --delivery reliable)", _endpoint,
            metavar="ENDPOINT"),
    Setting("delivery", str, "live", "live: PUB/SUB, a slow or absent receiver loses records (counted as its "
            "sequence gaps); reliable: spooled to --spool, acknowledged, resent, every record delivered once",
            _choice("live", "reliable")),
    Setting("spool", str, None, "reliable: the spool folder (the unit's StateDirectory)", metavar="DIR",
            needs=_RELIABLE),
    Setting("curve-secret", str, None, "CurveZMQ: this encoder's secret key file (0600; 'credential:NAME' reads "
            "systemd's $CREDENTIALS_DIRECTORY/NAME); makes --publish a CURVE server", metavar="FILE"),
    Setting("curve-clients", str, None, "CurveZMQ: folder of the receivers' public keys (*.key) allowed to "
            "connect; reread on SIGHUP, and a removed key loses its open session", metavar="DIR",
            reloadable=True),
    Setting("ingest-server-key", str, None, "CurveZMQ: the scanners' public key file: ingest connects as a CURVE "
            "client (with --curve-secret)", metavar="FILE"),
    Setting("allow-unauthenticated", bool, False, "reliable without CURVE: any peer that reaches --publish may "
            "claim a receiver's name and acknowledge its records; say so to run that way (a trusted network)",
            needs=_RELIABLE),
    Setting("receivers", list, [], "reliable: receiver names the spool keeps records for until they come, however "
            "long they are away; any other receiver expires after --receiver-ttl-s of silence", metavar="NAME",
            needs=_RELIABLE),
    Setting("receiver-ttl-s", float, 3600.0, "reliable: an undeclared receiver silent this long is forgotten (the "
            "spool stops keeping records for it)", _between(1, 10 ** 9), metavar="S", needs=_RELIABLE),
    Setting("max-unacked", int, 4096, "reliable: records in flight to all receivers together (each gets its credit "
            "within an equal share)", _between(1, 10 ** 6), metavar="N", needs=_RELIABLE),
    Setting("spool-max-mb", int, 1024, "reliable: spool size bound; when full, PULL ingest pushes back and SUB "
            "ingest drops frames (counted as spool_full)", _between(1, 10 ** 7), metavar="MIB", needs=_RELIABLE),
    Setting("spool-max-age-s", float, 86400.0, "reliable: records older than this are evicted even if not "
            "acknowledged (counted; receivers get a gap)", _between(1, 10 ** 9), metavar="S", needs=_RELIABLE),
    # Default compact at 1 mm: on the demo's frames its records are 11x smaller than the
    # paper profile's at Q = 20, every sample within 1 mm (the paper profile's RMSE is
    # 14 mm) with the mask exact, and the encoder sustains 240 fps against the paper
    # profile's 50 (results/compact_bench.md, results/pipeline.md, results/daemon.md).
    Setting("profile", str, "compact", "codec profile: compact (error-bounded, entropy-coded, still ASCII) or "
            "paper (the paper's Tables 1-3 text, with --transform and --q)", _choice("paper", "compact"),
            reloadable=True),
    # The codec's settings are its declarations (surfpatch.codec.params), as the command
    # line's options are: the same type, check and help.  Default 1 mm, where a codec
    # built without a bound is lossless.
    Setting.of_codec("max-error", 1.0, "compact"),
    Setting.of_codec("relative-error", None, "compact"),
    # Default fast: max learns each frame's contexts, 4 to 8 times fast's encode time
    # (results/effort_targets.md: 10-18 ms a frame), which leaves a 30 fps stream on two
    # worker threads little headroom; its records are 2.9-14.9 % smaller (13 real frames).
    Setting.of_codec("effort", None, "compact"),
    Setting.of_codec("key-interval", None, "compact"),
    Setting.of_codec("transform", None, "paper, or compact with a transform"),
    # Default 20: the highest paper-profile Q that sustains 30 fps of 640 x 480 frames on two
    # cores with headroom (results/pipeline_paper_q*.md: 50 fps at Q = 20, 30 at Q = 50 with
    # none to spare, 25 at Q = 100).
    Setting.of_codec("q", 20, "paper, or compact with a transform"),
    Setting.of_codec("precision", None, "paper, or compact with a transform"),
    Setting("workers", int, 2, "encoders working at once (threads or processes, see worker-kind)", _between(1, 64),
            metavar="N"),
    # Threads by default: a frame is handed over by reference and the kernels release
    # the GIL (results/pipeline.md compares the two kinds on the same frames).
    Setting("worker-kind", str, "threads", "threads: in this process, frames passed by reference; processes: "
            "each worker a process of its own (a native crash takes down only that worker)",
            _choice(*WORKER_KINDS)),
    # Default 300: a first start with an empty numba cache compiles the kernels, 30 s on
    # an idle 2-core machine and three times that with both cores busy (a fixed 60 s
    # failed there); the units' TimeoutStartSec is above it.
    Setting("start-timeout-s", float, 300.0, "how long the workers may take to start (to load, or on a first "
            "start compile, the codec's kernels) before the encoder gives up", _between(1, 3600), metavar="S"),
    Setting("max-inflight", int, 8, "frames in the workers at once; beyond it SUB ingest drops (counted) "
            "and PULL ingest pushes back", _between(1, 10000), metavar="N"),
    Setting("wait-subscribers", int, 0, "start ingesting only when N receivers have subscribed", _between(0, 1000),
            metavar="N"),
    Setting("max-message-mb", int, 64, "largest ingest message in MiB; a peer that sends more loses its link "
            "(counted as link_dropped, and connected again)", _between(1, 1024), metavar="MIB"),
    Setting("max-samples", int, 1 << 23, "largest frame in samples (8.4 M: 4096 x 2048); a larger one is refused "
            "as oversize.  At this size any uint16 frame makes a compact record under --max-record-mb",
            _between(1, 1 << 24), metavar="N"),
    Setting("max-record-mb", int, 32, "largest record published in MiB (the receivers' default --max-message-mb); "
            "a larger one is refused and counted as record_too_large", _between(1, 1024), metavar="MIB"),
    Setting("queue", int, 16, "frames queued per ingest socket (ZeroMQ RCVHWM): with max-message-mb, the bound "
            "on ingest memory; SUB drops beyond it show up as sequence gaps", _between(1, 100000), metavar="N"),
    Setting("task-timeout-s", float, 10.0, "a frame with no result from the workers by then is counted as "
            "encode_timeout (a worker died)", _between(0.1, 3600), metavar="S"),
    *_COMMON,
]

RECEIVER_SETTINGS = [
    Setting("connect", list, [], "encoder endpoint(s) to subscribe to", _endpoints, metavar="ENDPOINT"),
    Setting("delivery", str, "live", "live: SUB; reliable: DEALER to the encoder's ROUTER, acknowledged, "
            "deduplicated (position kept in --out/position.json)", _choice("live", "reliable")),
    Setting("name", str, None, "reliable: this receiver's id at the encoder (default: the host name); a "
            "restarted receiver with the same name resumes where it was", metavar="ID", needs=_RELIABLE),
    Setting("credit", int, 64, "reliable: records in flight beyond the last acknowledgement", _between(1, 1024),
            metavar="N", needs=_RELIABLE),
    Setting("curve-secret", str, None, "CurveZMQ: this receiver's secret key file (0600; 'credential:NAME' reads "
            "systemd's $CREDENTIALS_DIRECTORY/NAME)", metavar="FILE"),
    Setting("curve-server-key", str, None, "CurveZMQ: the encoder's public key file; with --curve-secret, "
            "--connect speaks CURVE", metavar="FILE"),
    Setting("publish-clients", str, None, "CurveZMQ: folder of the consumers' public keys allowed on --publish "
            "(a CURVE server with this receiver's --curve-secret); reread on SIGHUP", metavar="DIR",
            reloadable=True),
    Setting("out", str, None, "folder for frames.jsonl and per-frame files", metavar="DIR"),
    Setting("save", list, [], "per-frame files to write into --out: any of npy, png, ply, obj (meshes in mm), "
            "pcd (organised cloud in metres), points (a .ply point cloud in metres)", None,
            metavar="EXT"),
    Setting("record", str, None, "write the reconstructed frames into this new MCAP file (sensor_msgs Image, "
            "CameraInfo, optionally PointCloud2, ROS 2): Foxglove, ros2 bag and rosbags open it.  Never written "
            "over: if FILE exists (a restart), FILE's stem.1.mcap (.2, ...) beside it", metavar="FILE"),
    Setting("record-encoding", str, "32FC1", "--record images: 32FC1 (metres, NaN invalid) or 16UC1 (mm, 0 invalid)",
            _choice("32FC1", "16UC1"), needs=("record", None)),
    Setting("record-points", bool, False, "--record also a PointCloud2 of each frame (x y z metres, organised)",
            needs=("record", None)),
    Setting("save-last", bool, False, "at shutdown, write each sensor's last reconstruction into --out "
            "(as every --save type, or ply)"),
    Setting("keep-last", int, 0, "keep only the files of the last N frames per sensor (0: keep all)",
            _between(0, 10 ** 9), metavar="N", needs=("save", None)),
    Setting("fuse", str, None, "fuse every frame with a camera into one surface: tsdf, a TSDF volume (Open3D, the "
            "mesh extra), its mesh in --fuse-out", _choice("tsdf")),
    Setting("voxel-mm", float, 8.0, "--fuse: the volume's voxel size in mm", _between(0.1, 1000.0), metavar="MM",
            needs=_FUSE),
    Setting("fuse-out", str, None, "--fuse: the fused mesh (.ply, mm, in the poses' world frame; a point cloud "
            "beside it), written atomically every --fuse-every fused frames and at a clean stop (default: "
            "--out/scene.ply)", metavar="FILE", needs=_FUSE),
    Setting("fuse-every", int, 30, "--fuse: write the mesh every N fused frames (0: only at a clean stop)",
            _between(0, 10 ** 9), metavar="N", needs=_FUSE),
    Setting("fuse-poses", str, "record", "--fuse: each frame's camera-to-world pose: record (the record's pose; "
            "none: a camera that does not move) or a TUM trajectory file (timestamp tx ty tz qx qy qz qw, matched "
            "to the capture times)", metavar="record|FILE", needs=_FUSE),
    Setting("fuse-pose-tolerance-ms", float, 20.0, "--fuse-poses FILE: the farthest a pose's stamp may be from "
            "its frame's", _between(0.0, 10000.0), metavar="MS", needs=_FUSE),
    Setting("fuse-max-blocks", int, 8192, "--fuse: the most voxel blocks (16^3 voxels, 32 KiB each: 8192 is "
            "256 MiB); a frame that needs more is not fused (over_budget)", _between(1, 1 << 20), metavar="N",
            needs=_FUSE),
    Setting("fuse-depth-max-m", float, 5.0, "--fuse: depth beyond this is not fused", _between(0.01, 100.0),
            metavar="M", needs=_FUSE),
    Setting("live-view", int, None, "serve the reconstructed frames to Foxglove (foxglove-sdk, the live extra) on "
            "ws://--live-view-host:PORT: each sensor's points and depth, its pose and the fused scene (0: any free "
            "port)", _between(0, 65535),
            metavar="PORT"),
    Setting("live-view-mcap", str, None, "write what the live view shows (points, depth, camera poses, the fused "
            "scene) into FILE, an MCAP in Foxglove's schemas (foxglove-sdk's own writer), with or without --live-view",
            metavar="FILE"),
    Setting("live-view-host", str, "127.0.0.1", "--live-view: the address to serve on", metavar="HOST",
            needs=("live-view", None)),
    Setting("live-view-fps", float, 10.0, "--live-view: at most this many frames a sensor a second (the others "
            "are counted, not sent)", _between(0.01, 1000.0), metavar="F", needs=_LIVE),
    Setting("live-view-stride", int, 2, "--live-view: every Nth pixel each way in the point clouds",
            _between(1, 64), metavar="N", needs=_LIVE),
    Setting("densify", int, 0, "new rows between adjacent planes", _between(0, 64), metavar="M", reloadable=True),
    Setting("method", str, "laplace", "densification method: laplace (the paper's), cubic, or directional (lower "
            "error on most real frames, 8-9 times Laplace's CPU: 20 fps of 640 x 480 at --densify 3 on 2 cores)",
            _choice(*METHODS), reloadable=True),
    Setting("publish", str, None, "endpoint to bind for reconstructed grids (PUB, frame.<sensor>)", _endpoint,
            metavar="ENDPOINT"),
    Setting("wait-subscribers", int, 0, "with --publish: start receiving only when N consumers have subscribed",
            _between(0, 1000), metavar="N", needs=("publish", None)),
    Setting("max-message-mb", int, 32, "largest record in MiB (told to a reliable encoder, which sends a gap "
            "instead of a larger one); a live link that carries more is dropped, counted and connected again",
            _between(1, 1024), metavar="MIB"),
    Setting("max-samples", int, 1 << 24, "the most samples a record may decode to, densified (with --densify): "
            "a larger one is refused before decoding (over_budget), which bounds a record's memory and time",
            _between(1, 1 << 26), metavar="N"),
    Setting("quarantine-max-mb", int, 256, "records a sink could not store are kept in --out/quarantine, the "
            "newest within this many MiB", _between(0, 10 ** 6), metavar="MIB"),
    Setting("workers", int, 2, "threads decoding and densifying at once (a sensor's frames still come out in "
            "order)", _between(1, 64), metavar="N"),
    # Default 64: two seconds of frames at 30 fps wait before a live receiver drops the
    # oldest, and a flood ends with at most 64 records to catch up on (results/receiver.md).
    Setting("queue", int, 64, "records waiting for a worker (and ZeroMQ's RCVHWM); live: beyond it the oldest "
            "is dropped and counted as behind, so new frames keep flowing.  With max-message-mb, the bound on "
            "memory", _between(1, 100000), metavar="N"),
    *_COMMON,
]


def add_arguments(parser: "argparse.ArgumentParser | argparse._ArgumentGroup", table: "list[Setting]") -> None:
    """argparse options for every setting of ``table``; unset options stay None."""
    for setting in table:
        flag = f"--{setting.name}"
        options = getattr(setting.check, "options", None)
        metavar = setting.metavar or ("{" + ",".join(options) + "}" if options else None)
        kwargs: "dict[str, Any]" = {"dest": setting.name.replace("-", "_"), "default": None, "metavar": metavar,
                  "help": f"{setting.help} (default: {format_value(setting.default)}; env {setting.env})"
                  .replace("%", "%%")}
        if setting.type is list:
            parser.add_argument(flag, action="append", **kwargs)
        elif setting.type is bool:
            kwargs.pop("metavar")
            parser.add_argument(flag, action="store_true", **kwargs)
        else:
            parser.add_argument(flag, **kwargs)


def format_value(value):
    if isinstance(value, list):
        return ",".join(value) if value else "none"
    return "none" if value is None else str(value)


def _file_layer(config_path, by_name):
    """The settings of a TOML file, converted; unknown names are an error."""
    try:
        with open(config_path, "rb") as f:
            data = tomllib.load(f)
    except OSError as exc:
        raise ConfigError(f"config {config_path}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config {config_path}: not valid TOML ({exc})") from None
    values = {}
    for name, value in data.items():
        if name not in by_name or name == "config":
            raise ConfigError(f"config {config_path}: unknown setting {name!r}{_nearest(name, by_name)}")
        values[name] = by_name[name].convert(value, config_path)
    return values


def _nearest(name, by_name):
    """A hint at the setting a mistyped name meant ('' when none is near)."""
    import difflib
    known = [n for n in by_name if n != "config"]
    spelt = str(name).replace("_", "-").lower()
    if spelt in known:
        return f": did you mean {spelt!r}? (settings are spelt with dashes, as on the command line)"
    close = difflib.get_close_matches(spelt, known, n=1, cutoff=0.7)
    return f": did you mean {close[0]!r}?" if close else ""


#: SURFPATCH_* variables that are not settings: the command line's and the run script's.
OTHER_VARIABLES = ("SURFPATCH_CONFIG", "SURFPATCH_DEBUG", "SURFPATCH_VENV")


def _check_environment(table, environ):
    """A SURFPATCH_* variable no daemon has is a typo (a setting of the other daemon is
    not: one environment may serve both); refused with the nearest name."""
    import difflib
    known = {s.env for s in ENCODER_SETTINGS + RECEIVER_SETTINGS} | set(OTHER_VARIABLES)
    for variable in sorted(environ):
        if variable.startswith("SURFPATCH_") and variable not in known:
            names = {s.env[len("SURFPATCH_"):]: s.env for s in table}      # compared without the prefix
            close = difflib.get_close_matches(variable[len("SURFPATCH_"):], names, n=1, cutoff=0.7)
            raise ConfigError(f"environment {variable}: no such setting" + (f": did you mean {names[close[0]]}?"
                                                                            if close else ""))


def _cli_layer(cli, by_name):
    values = {}
    for name, value in cli.items():
        if value is not None and name in by_name:
            if by_name[name].type is list:
                value = [v.strip() for item in value for v in item.split(",") if v.strip()]
            values[name] = by_name[name].convert(value, f"--{name}")
    return values


class Settings(dict):
    """Resolved settings, by name; ``given`` names the layer each explicitly set one
    came from (``--q``, the TOML file's path, ``SURFPATCH_Q``), for the checks that
    refuse a setting that would be ignored."""

    def __init__(self, values: "dict[str, Any]", given: "dict[str, str] | None" = None) -> None:
        super().__init__(values)
        self.given = dict(given or {})

    def spell(self, name: str) -> str:
        """How a message names setting ``name``: as its layer spells it."""
        layer = self.given.get(name, f"--{name}")
        return layer if layer == f"--{name}" else f"{name} (from {layer})"


def resolve(table: "list[Setting]", cli: "dict[str, Any] | None" = None,
            environ: "Mapping[str, str] | None" = None) -> Settings:
    """:class:`Settings`: defaults < TOML file < environment < command line; a setting
    set where its ``needs`` do not hold is a ConfigError."""
    cli = cli or {}
    environ = os.environ if environ is None else environ
    by_name = {s.name: s for s in table}
    values = {s.name: s.default for s in table}
    given = {}
    config_path = cli.get("config") or environ.get("SURFPATCH_CONFIG")
    if config_path:
        layer = _file_layer(config_path, by_name)
        values.update(layer)
        given.update(dict.fromkeys(layer, config_path))
    _check_environment(table, environ)
    for s in table:
        if s.env in environ and s.name != "config":
            values[s.name] = s.convert(environ[s.env], s.env)
            given[s.name] = s.env
    layer = _cli_layer(cli, by_name)
    values.update(layer)
    given.update({name: f"--{name}" for name in layer if name != "config"})
    values["config"] = config_path
    settings = Settings(values, given)
    _check_needs(table, settings)
    return settings


def _check_needs(table, settings):
    """Refuse a setting given without what it needs: ``needs = (other, allowed)``, where
    ``other`` is one setting or a tuple of them (any one will do) and ``allowed`` the
    values it must have (None: any value that is set)."""
    for setting in table:
        if setting.needs is None or setting.name not in settings.given:
            continue
        other, allowed = setting.needs
        others = other if isinstance(other, tuple) else (other,)
        if allowed is None:
            met = any(_is_set(settings[name]) for name in others)
            wanted = " or ".join(f"--{name}" for name in others)
        else:
            met = any(settings[name] in allowed for name in others)
            wanted = " or ".join(f"--{name} {' or '.join(allowed)}" for name in others)
        if not met:
            raise ConfigError(f"{settings.spell(setting.name)} applies only with {wanted}, and would be ignored "
                              f"here: drop it, or add {wanted}")


def _is_set(value):
    """Whether a setting is on: given a value, True, or a non-empty list or text (0 is
    a value: ``--live-view 0`` serves on any free port)."""
    return value is not None and value is not False and not (isinstance(value, (str, list)) and not value)


def format_config(table: "list[Setting]", values: Settings) -> str:
    """The resolved settings as TOML (what --print-config shows).  Settings left at
    their defaults are comments: read back, the file sets what was set, and nothing a
    profile or delivery mode would ignore (``q`` with compact, ``spool`` with live)."""
    lines = []
    for setting in table:
        value = values[setting.name]
        if setting.name == "config" or value is None:
            lines.append(f"# {setting.name} = (unset)  # {setting.help}")
            continue
        # tomli-w quotes and escapes (a Windows path, a quote in a name): the output
        # always reads back with tomllib as the same value.
        text = tomli_w.dumps({setting.name: value}).rstrip("\n")
        lines.append(text if setting.name in values.given else "\n".join(f"# {line}" for line in text.split("\n"))
                     + "  # default")
    return "\n".join(lines) + "\n"


def cli_values(args, table):
    """The command-line layer from parsed argparse args."""
    return {s.name: getattr(args, s.name.replace("-", "_"), None) for s in table}
