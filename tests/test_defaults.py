"""Correct by default (issue 18): units, hostile headers, records the decoder cannot
identify, batch conversion, conflicting options, the demo's verdict and the help.

Most of these call ``surfpatch.cli.main`` in this process (the console script is
that function; tests/test_cli.py runs it as a subprocess), so they cost milliseconds.
"""

import argparse
import json
import re
import shutil
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

from support import EXAMPLES, REPO, one_error, run
from surfpatch.cli import build_parser, main
from surfpatch.codec import Grid, dumps, load_grid, load_record, save_record
from surfpatch.codec.compact import decode_compact, encode_compact

KINECT = EXAMPLES / "kinect_capture0001_depth_mm.png"
AZURE = EXAMPLES / "azure_kinect_room0_depth_mm.png"


# ------------------------------------------------------------------ units

def write_plane_obj(path, size, z=0.0):
    """A square of ``size`` (in the file's unit) split into 8 x 8 x 2 triangles."""
    n = 9
    xs = np.linspace(0, size, n)
    vertices = [f"v {x:.6f} {y:.6f} {z + 0.01 * size * np.sin(x / size * 3):.6f}" for y in xs for x in xs]
    faces = []
    for r in range(n - 1):
        for c in range(n - 1):
            a = r * n + c + 1
            faces += [f"f {a} {a + 1} {a + n}", f"f {a + 1} {a + n + 1} {a + n}"]
    path.write_text("\n".join(vertices + faces) + "\n")


def test_a_mesh_in_metres_is_refused_with_the_unit_suggested_and_encodes_with_units_m(tmp_path, capsys):
    mesh = tmp_path / "face_in_metres.obj"
    write_plane_obj(mesh, 0.2)                     # 20 cm across, written in metres
    one_error(capsys, "encode", mesh, "-o", tmp_path / "f.dct",
              expect=["face_in_metres.obj", "less than one plane spacing", "--units m"])
    assert not (tmp_path / "f.dct").exists()
    status, _ = run(capsys, "encode", mesh, "-o", tmp_path / "f.dct", "--units", "m")
    assert status == 0
    grid = load_record(tmp_path / "f.dct")
    assert grid.valid.sum() > 3000               # a 200 mm square at 3 x 0.25 mm


def test_an_array_in_metres_becomes_mm_with_units_m(tmp_path):
    z_m = load_grid(AZURE).z_mm / 1000.0
    np.save(tmp_path / "metres.npy", z_m)
    np.savez(tmp_path / "metres.npz", z_mm=z_m, k1_mm=0.002, k2_mm=0.002, origin_mm=[0.1, 0.2])
    assert np.allclose(load_grid(tmp_path / "metres.npy", units="m").z_mm, load_grid(AZURE).z_mm, equal_nan=True)
    grid = load_grid(tmp_path / "metres.npz", units="m")
    assert (grid.k1_mm, grid.k2_mm) == pytest.approx((2.0, 2.0))
    assert grid.origin_mm == pytest.approx((100.0, 200.0))
    assert np.allclose(grid.z_mm, load_grid(AZURE).z_mm, equal_nan=True)


def test_an_input_with_no_valid_sample_is_an_error_that_says_what_it_saw(tmp_path, capsys):
    np.save(tmp_path / "empty.npy", np.full((4, 5), np.nan))
    one_error(capsys, "encode", tmp_path / "empty.npy", "-o", tmp_path / "e.dct",
              expect=["empty.npy", "no valid sample in its 4 x 5 grid", "--units m"])
    from PIL import Image
    Image.fromarray(np.zeros((6, 7), np.uint16)).save(tmp_path / "black.png")
    one_error(capsys, "encode", tmp_path / "black.png", "-o", tmp_path / "b.spc", "--profile", "compact",
              expect=["black.png", "every pixel is 0"])
    one_error(capsys, "encode", KINECT, "-o", tmp_path / "k.dct", "--units", "m", expect="integer millimetres")


def test_infinite_samples_in_a_float_array_are_an_error(tmp_path, capsys):
    z = np.full((3, 3), 500.0)
    z[1, 1] = np.inf
    np.save(tmp_path / "inf.npy", z)
    one_error(capsys, "encode", tmp_path / "inf.npy", "-o", tmp_path / "i.dct",
              expect=["inf.npy", "1 samples are infinite", "NaN"])


# ------------------------------------------------------------------ hostile image headers

def png_header_only(path, width, height):
    """A PNG whose IHDR declares width x height (16-bit grey) and holds no pixels."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    ihdr = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b""))


@pytest.mark.parametrize("side, expect", [(100000, "more than"), (10000, "10000 x 10000 exceeds the limit")])
def test_a_png_header_declaring_a_huge_frame_is_one_line(tmp_path, capsys, side, expect):
    png_header_only(tmp_path / "bomb.png", side, side)
    line = one_error(capsys, "encode", tmp_path / "bomb.png", "-o", tmp_path / "b.dct", expect=["bomb.png", expect])
    assert "site-packages" not in line


# ------------------------------------------------------------------ records decode cannot identify

def test_decode_says_what_a_file_is_when_it_is_not_a_record(tmp_path, capsys):
    retired = "surfpatch-compact/1 mode=bound shape=1x1 k1=1.0 k2=1.0 bytes=0 crc32=00000000\n\n"
    (tmp_path / "old.spc").write_text(retired)
    one_error(capsys, "decode", tmp_path / "old.spc", "-o", tmp_path / "o.npz",
              expect=["old.spc", "surfpatch-compact/1 is the format of surfpatch 0.1", "re-encode"])
    (tmp_path / "new.spc").write_text(retired.replace("/1", "/7"))
    one_error(capsys, "decode", tmp_path / "new.spc", "-o", tmp_path / "o.npz",
              expect="surfpatch-compact/7 is not a compact format this version reads")
    (tmp_path / "empty.spc").write_text("")
    one_error(capsys, "decode", tmp_path / "empty.spc", "-o", tmp_path / "o.npz", expect="empty file, not a record")
    (tmp_path / "notes.png").write_text("hello\n")
    one_error(capsys, "decode", tmp_path / "notes.png", "-o", tmp_path / "o.npz",
              expect=["notes.png", "not a surfpatch record", "'hello'"])
    one_error(capsys, "decode", KINECT, "-o", tmp_path / "o.npz", expect="a PNG image, not a record")


def test_decode_checks_the_sidecar_against_the_record(tmp_path, capsys):
    grid = load_grid(AZURE)
    from surfpatch.codec import CompactCodec, PaperCodec
    save_record(tmp_path / "c.spc", encode_compact(grid, 1.0), CompactCodec(1.0))
    one_error(capsys, "decode", tmp_path / "c.spc", "-o", tmp_path / "o.npz", "--transform", "dct",
              expect="a compact record names its own settings")
    save_record(tmp_path / "p.rec", dumps(grid, "dwt", 50), CompactCodec(1.0))
    one_error(capsys, "decode", tmp_path / "p.rec", "-o", tmp_path / "o.npz",
              expect="describes a surfpatch.compact.v3 record, but this is a paper one")
    save_record(tmp_path / "p.rec", dumps(grid, "dwt", 50), PaperCodec("dwt", 50))
    one_error(capsys, "decode", tmp_path / "p.rec", "-o", tmp_path / "o.npz", "--transform", "dct",
              expect="--transform dct contradicts its sidecar (dwt)")
    assert run(capsys, "decode", tmp_path / "p.rec", "-o", tmp_path / "o.npz")[0] == 0


def test_save_record_and_load_record_round_trip_with_the_pose(tmp_path):
    from surfpatch.codec import PaperCodec
    pose = np.eye(4)
    pose[:3, 3] = (1.0, 2.0, 3.0)
    grid = Grid(load_grid(AZURE).z_mm, 1.5, 2.5, (10.0, -4.0), pose)
    codec = PaperCodec("dct", 100)
    save_record(tmp_path / "x.anything", codec.encode(grid), codec, origin_mm=grid.origin_mm, pose=grid.pose)
    back = load_record(tmp_path / "x.anything")
    assert back.origin_mm == (10.0, -4.0) and np.array_equal(back.pose, pose)
    assert np.nanmax(np.abs(back.z_mm - grid.z_mm)[grid.valid]) < 1e-3


# ------------------------------------------------------------------ text channels

def test_compact_records_survive_crlf_and_trailing_blank_lines():
    grid = load_grid(AZURE)
    text = encode_compact(grid, 1.0)
    expected = decode_compact(text).z_mm
    for changed in (text + "\n", text + "\n\n  \n", text.replace("\n", "\r\n"), text.rstrip("\n")):
        assert np.array_equal(decode_compact(changed).z_mm, expected, equal_nan=True)
    with pytest.raises(Exception, match="truncated or padded"):       # within a line every byte counts
        decode_compact(text.rstrip("\n")[:-1] + "\r\n")


def test_paper_records_survive_a_trailing_blank_line_and_crlf():
    from surfpatch.codec import loads
    text = dumps(load_grid(AZURE), "dct", 30)
    expected, _ = loads(text, "dct")
    for changed in (text + "\n", text.replace("\n", "\r\n") + "\r\n"):
        assert np.array_equal(loads(changed, "dct")[0].z_mm, expected.z_mm, equal_nan=True)


# ------------------------------------------------------------------ batches and overwrites

def test_encode_refuses_to_overwrite_its_input(tmp_path, capsys):
    frame = tmp_path / "mine.png"
    frame.write_bytes(KINECT.read_bytes())
    one_error(capsys, "encode", frame, "-o", frame, expect=["mine.png", "one of the inputs"])
    one_error(capsys, "decode", frame, "-o", frame, expect="one of the inputs")
    assert frame.read_bytes() == KINECT.read_bytes()


def test_encode_and_decode_a_folder_in_one_call_reporting_the_bad_file(tmp_path, capsys):
    frames = tmp_path / "frames"
    frames.mkdir()
    for name in ("a.png", "b.png"):
        (frames / name).write_bytes(AZURE.read_bytes())
    (frames / "bad.npy").write_text("not an array")
    status, lines = run(capsys, "encode", frames, "-o", tmp_path / "records", "--profile", "compact",
                        "--max-error", "1")
    assert status == 2
    assert [line for line in lines if line.startswith("surfpatch: error")] == [
        f"surfpatch: error: {frames / 'bad.npy'}: not a NumPy .npy file (no \\x93NUMPY magic)"]
    assert lines[-1] == "surfpatch: 1 of 3 inputs failed"
    assert sorted(p.name for p in (tmp_path / "records").iterdir()) == ["a.spc", "a.spc.json", "b.spc", "b.spc.json"]
    status, lines = run(capsys, "decode", tmp_path / "records", "-o", tmp_path / "out", "--format", "png")
    assert status == 0 and len(lines) == 2
    original = load_grid(AZURE)
    for name in ("a.png", "b.png"):
        decoded = load_grid(tmp_path / "out" / name)
        assert np.array_equal(decoded.valid, original.valid)
        assert np.abs(decoded.z_mm - original.z_mm)[original.valid].max() <= 1


def test_several_inputs_need_a_folder_output(tmp_path, capsys):
    (tmp_path / "file.txt").write_text("x")
    one_error(capsys, "encode", KINECT, AZURE, "-o", tmp_path / "file.txt", expect="need a folder")


# ------------------------------------------------------------------ conflicting options

@pytest.mark.parametrize("options, expect", [
    (["--profile", "compact", "--q", "50"], "--q goes with --transform"),
    (["--profile", "compact", "--q", "50", "--precision", "3"], "--q and --precision go with --transform"),
    (["--profile", "compact", "--transform", "dwt", "--max-error", "2"], "--max-error does not apply with --transform"),
    (["--max-error", "1"], "--max-error needs --profile compact"),
    (["--relative-error", "0.01"], "--relative-error needs --profile compact"),
    (["--effort", "max", "--max-error", "1"], "--max-error and --effort need --profile compact"),
    (["--profile", "compact", "--transform", "dct", "--effort", "max"], "--effort does not apply with --transform"),
])
def test_conflicting_options_are_refused_not_ignored(tmp_path, capsys, options, expect):
    one_error(capsys, "encode", AZURE, "-o", tmp_path / "x.rec", *options, expect=expect)
    assert not (tmp_path / "x.rec").exists()


def test_the_effort_goes_in_the_record_and_decoding_needs_no_option(tmp_path, capsys):
    sizes = {}
    for effort in ("fast", "max"):
        record = tmp_path / f"{effort}.spc"
        assert run(capsys, "encode", KINECT, "-o", record, "--profile", "compact", "--max-error", "1",
                   "--effort", effort)[0] == 0
        assert f"effort={effort}" in record.read_text().split("\n")[0].split()
        assert run(capsys, "decode", record, "-o", tmp_path / f"{effort}.npy")[0] == 0
        decoded, original = np.load(tmp_path / f"{effort}.npy"), load_grid(KINECT).z_mm
        assert np.array_equal(np.isnan(decoded), np.isnan(original))
        assert np.nanmax(np.abs(decoded - original)) <= 1
        sizes[effort] = record.stat().st_size
    assert sizes["max"] < 0.98 * sizes["fast"]                # measured 0.97 on this frame


def test_compact_transform_mode_still_takes_q(tmp_path, capsys):
    assert run(capsys, "encode", AZURE, "-o", tmp_path / "x.spc", "--profile", "compact", "--transform", "dct",
               "--q", "50")[0] == 0
    assert {"mode=dct", "q=50"} <= set((tmp_path / "x.spc").read_text().split("\n")[0].split())


# ------------------------------------------------------------------ bench, daemons' config

def test_bench_keeps_the_depth_frames_when_another_input_fails(tmp_path, capsys):
    np.save(tmp_path / "fractional.npy", load_grid(AZURE).z_mm + 0.25)
    status = main(["bench", str(AZURE), str(tmp_path / "fractional.npy"), str(tmp_path / "missing.npy"),
                   "--no-peers", "--no-temporal", "--max-error", "0,1", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert status == 0
    failed = [r for r in out["runs"] if "error" in r]
    assert {(Path(r["file"]).name, r["codec"], r["setting"]) for r in failed} == {
        ("fractional.npy", "compact", "e=0"), ("fractional.npy", "compact-max", "e=0"), ("missing.npy", "-", "-")}
    assert "missing.npy: no such file" in next(r["error"] for r in failed if r["codec"] == "-")
    assert [t["file"] for t in out["bar"]] == [str(AZURE)] * 2 + [str(tmp_path / "fractional.npy")]


@pytest.mark.parametrize("daemon, options, expect", [
    ("encoder", [], "no --ingest endpoint"),
    ("encoder", ["--ingest", "tcp://127.0.0.1:1"], "no --publish endpoint"),
    ("encoder", ["--ingest", "tcp://127.0.0.1:1", "--publish", "tcp://127.0.0.1:2", "--delivery", "reliable"],
     "needs --spool"),
    ("encoder", ["--ingest", "tcp://127.0.0.1:1", "--publish", "tcp://127.0.0.1:2", "--delivery", "reliable",
                 "--spool", "s"], "without CURVE lets any peer claim a receiver"),
    ("receiver", ["--connect", "tcp://127.0.0.1:1", "--delivery", "reliable", "--name", "a b"], "--name 'a b'"),
    ("receiver", ["--connect", "tcp://127.0.0.1:1", "--save", "bmp", "--out", "x"], "--save bmp"),
    ("receiver", [], "no --connect endpoint"),
])
def test_check_config_refuses_what_the_daemon_would_refuse(capsys, daemon, options, expect):
    one_error(capsys, daemon, *options, "--check-config", expect=expect)


def test_check_config_accepts_a_startable_configuration(capsys):
    status, lines = run(capsys, "encoder", "--ingest", "tcp://127.0.0.1:1", "--publish", "tcp://127.0.0.1:2",
                        "--check-config")
    assert status == 0 and lines == ["encoder configuration is valid: compact max error 1 mm, effort fast"]


# ------------------------------------------------------------------ the demo's verdict

def summary(**changes):
    base = {"fps": 30.0, "frames_sent": 150, "frames_reconstructed": 150, "frames_dropped": 0,
            "dropped_before_encoder": 0, "dropped_by_encoder": 0, "dropped_after_encoder": 0, "encoder_drops": {},
            "errors": 0, "rmse_mm": 0.5, "latency_p99_ms": 40.0, "receiver_cpu_ms_per_frame": 12.0,
            "encoder_cpu_ms_per_frame": 20.0, "exit_status": {"encoder": 0, "receiver": 0},
            "settings": {"densify": 0, "workers": 2}, "output": "demo-output"}
    return {**base, **changes}


def test_a_clean_demo_passes_quietly():
    from surfpatch.demo import demo_verdict
    assert demo_verdict(summary()) == (0, None, [])


def test_a_demo_that_lost_frames_says_where():
    from surfpatch.demo import demo_verdict
    status, line, _ = demo_verdict(summary(frames_reconstructed=145, frames_dropped=5, dropped_by_encoder=3,
                                           dropped_after_encoder=2, encoder_drops={"behind": 3}))
    assert status == 1
    assert line == "demo failed: 5 of 150 frames lost (3 by the encoder, 2 after it; encoder drops {'behind': 3})"


def test_a_receiver_that_cannot_keep_up_is_warned_about():
    from surfpatch.demo import demo_verdict
    status, line, warnings = demo_verdict(summary(receiver_cpu_ms_per_frame=178.0, latency_p99_ms=4000.0,
                                                  rmse_mm=None, settings={"densify": 3, "workers": 2}))
    assert status == 0 and line is None
    assert warnings[0].startswith("the receiver needs 178 ms of CPU a frame, more than the 33.3 ms")
    assert "--densify" in warnings[0] and "rmse_mm is null" in warnings[1]
    # Nothing came back at all: no latency to quote (0.6: a TypeError formatting None).
    status, line, warnings = demo_verdict(summary(receiver_cpu_ms_per_frame=178.0, latency_p99_ms=None,
                                                  settings={"densify": 0, "workers": 2}))
    assert warnings[0].endswith("it cannot keep up, and latency grows")


# ------------------------------------------------------------------ help

def _subparsers(parser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield name, sub
                yield from ((f"{name} {n}", s) for n, s in _subparsers(sub))


def test_every_option_and_positional_has_help():
    missing = [f"{name}: {'/'.join(action.option_strings) or action.dest}"
               for name, sub in _subparsers(build_parser()) for action in sub._actions
               if not isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)) and not action.help]
    assert missing == []


def test_eval_help_has_no_compact_options():
    help_text = dict(_subparsers(build_parser()))["eval"].format_help()
    assert "--profile" not in help_text and "--max-error" not in help_text


def _choices(command, option):
    sub = dict(_subparsers(build_parser()))[command]
    return next(tuple(a.choices) for a in sub._actions if option in a.option_strings)


def test_the_clis_choices_are_the_implementations_names():
    """The options are built from codec/names.py and simulators/names.py (so that
    --help loads no numerics); the code that implements each choice has the same."""
    from surfpatch.codec import METHODS, PROFILES, TRANSFORMS
    from surfpatch.codec.loaders import OUTPUT_SUFFIXES, UNITS
    from surfpatch.codec.mesh import ALIGNMENTS
    from surfpatch.simulators import POSES, SENSORS
    from surfpatch.simulators.scenes import BUILTIN_SCENES
    assert _choices("encode", "--transform") == TRANSFORMS and _choices("eval", "--method") == METHODS
    assert _choices("encode", "--profile") == tuple(PROFILES) and _choices("encode", "--units") == tuple(UNITS)
    assert _choices("encode", "--align") == ALIGNMENTS
    assert _choices("decode", "--format") == tuple(s[1:] for s in OUTPUT_SUFFIXES)
    assert _choices("simulate", "--pose") == tuple(POSES) and _choices("demo", "--sensor") == tuple(SENSORS)
    assert "{" + ",".join(BUILTIN_SCENES) + ",FILE}" in dict(_subparsers(build_parser()))["simulate"].format_help()


def test_daemon_choices_show_in_help():
    subs = dict(_subparsers(build_parser()))
    assert "{live,reliable}" in subs["encoder"].format_help()
    assert "{debug,info,warning,error}" in subs["receiver"].format_help()


@pytest.mark.parametrize("flag", ["--help", "--version"])
def test_help_and_version_import_nothing_heavy(flag):
    code = ("import sys\nfrom surfpatch.cli import main\ntry:\n    main([%r])\nexcept SystemExit:\n    pass\n"
            "print(sorted(m for m in ('numpy', 'scipy', 'zmq', 'numba', 'open3d', 'matplotlib') if m in sys.modules))"
            % flag)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "[]"


def test_run_without_arguments_prints_only_its_usage():
    result = subprocess.run(["bash", str(REPO / "run")], capture_output=True, text=True)
    assert result.returncode == 2
    assert result.stdout.startswith("Set-up and entry points") and "set -euo" not in result.stdout


def test_replay_reports_the_rate_it_achieved_over_n_minus_1_intervals():
    """5 frames at 20 fps span 4 periods (0.2 s): 20 fps, not 5 / 0.2 = 25."""
    import zmq
    from surfpatch.daemon.replay import open_publisher, publish_stream
    context = zmq.Context()
    try:
        publisher = open_publisher(context, "tcp://127.0.0.1:*")
        subscriber = context.socket(zmq.SUB)
        subscriber.setsockopt(zmq.SUBSCRIBE, b"")
        subscriber.connect(publisher.getsockopt(zmq.LAST_ENDPOINT).decode())
        frames = [(np.full((4, 5), 500, np.uint16), {"pitch_mm": (1.0, 1.0)})] * 5
        result = publish_stream(publisher, frames, 20.0, wait_s=10, progress=False)
        subscriber.close(linger=0)
    finally:
        context.destroy(linger=0)
    assert result["frames_sent"] == 5 and 17.0 < result["achieved_fps"] <= 20.0


def test_eval_shows_a_dash_where_a_figure_does_not_apply(capsys):
    status = main(["eval", str(AZURE), "--q", "50"])
    out = capsys.readouterr().out
    assert status == 0 and "None" not in out
    assert re.search(r"^method +-$", out, re.M)


def test_pitch_applies_to_frames_and_arrays_not_to_a_meshs_planes(tmp_path):
    """A mesh's row and column pitch are its plane and sample spacing: --pitch, an
    option for depth frames and arrays, must not relabel them."""
    mesh = tmp_path / "plane.obj"
    write_plane_obj(mesh, 200)
    grid = load_grid(mesh, pitch_mm=(5.0, 5.0), plane_spacing_mm=3.0, sample_spacing_mm=0.25)
    assert (grid.k1_mm, grid.k2_mm) == (3.0, 0.25)
    assert (load_grid(AZURE, pitch_mm=(5.0, 4.0)).k1_mm, load_grid(AZURE, pitch_mm=(5.0, 4.0)).k2_mm) == (5.0, 4.0)


# ------------------------------------------------------------------ config as TOML

@pytest.mark.parametrize("hostile", ['C:\\spool "main"', "a\\b", 'quote " inside', "tab\tand\nnewline", "ünïcode"])
def test_print_config_is_toml_that_reads_back_as_the_same_settings(tmp_path, hostile):
    tomllib = pytest.importorskip("tomllib" if sys.version_info >= (3, 11) else "tomli")

    from surfpatch.daemon.config import ENCODER_SETTINGS, format_config, resolve
    endpoint = f"ipc:///tmp/{hostile}"                   # a list of strings, quoted the same way
    values = resolve(ENCODER_SETTINGS, {"spool": hostile, "delivery": "reliable",
                                        "ingest": ["tcp://127.0.0.1:5555", endpoint]}, environ={})
    text = format_config(ENCODER_SETTINGS, values)
    parsed = tomllib.loads(text)
    assert parsed["spool"] == hostile and parsed["ingest"] == ["tcp://127.0.0.1:5555", endpoint]
    (tmp_path / "encoder.toml").write_text(text)
    again = resolve(ENCODER_SETTINGS, {"config": str(tmp_path / "encoder.toml")}, environ={})
    assert {k: v for k, v in again.items() if k != "config"} == {k: v for k, v in values.items() if k != "config"}
    # What was set reads back as set; the defaults are comments, so nothing moot is set.
    assert set(again.given) == {"spool", "delivery", "ingest"} and 'q = 20  # default' in text


def test_the_spool_checksum_is_crc32c_as_before():
    """google-crc32c gives the crc32c package's values (the standard check value, and
    chaining), so a spool written by 0.2 reads."""
    import google_crc32c
    assert google_crc32c.value(b"123456789") == 0xE3069283
    assert google_crc32c.extend(google_crc32c.value(b"name"), b"body") == google_crc32c.value(b"namebody")


@pytest.mark.parametrize("line, hint", [
    ("max_error = 2", "unknown setting 'max_error': did you mean 'max-error'? (settings are spelt with dashes"),
    ("metrics-prot = 9100", "unknown setting 'metrics-prot': did you mean 'metrics-port'?"),
    ("colour = 'blue'", "unknown setting 'colour'"),
])
def test_an_unknown_toml_setting_names_the_one_it_was_likely_meant_to_be(capsys, tmp_path, line, hint):
    """0.6: "unknown setting 'max_error'", with no hint that settings are spelt max-error."""
    config = tmp_path / "encoder.toml"
    config.write_text(line + "\n")
    error = one_error(capsys, "encoder", "--config", config, "--check-config", expect=hint)
    assert line.startswith("colour") == ("did you mean" not in error)


def test_a_folder_input_says_what_it_left_out(tmp_path, capsys):
    """0.6 skipped a folder's sub-folders and other files without a word: a frame in a
    sub-folder was lost unseen.  Sidecars beside their files are not 'left out'."""
    frames = tmp_path / "frames"
    (frames / "older").mkdir(parents=True)
    shutil.copy(EXAMPLES / "kinect_capture0001_depth_mm.png", frames / "a.png")
    shutil.copy(EXAMPLES / "kinect_capture0001_depth_mm.png", frames / "older" / "b.png")
    (frames / "notes.txt").write_text("calibration on Tuesday")
    status, lines = run(capsys, "encode", frames, "-o", tmp_path / "records")
    assert status == 0
    assert f"{frames}: 1 inputs; left out 2 other entries (sub-folders are not read): notes.txt, older/" in lines
    status, lines = run(capsys, "decode", tmp_path / "records", "-o", tmp_path / "decoded", "--format", "npy")
    assert status == 0 and not any("left out" in line for line in lines)         # each record's .json is its own


# ------------------------------------------------------------------ bench: results first, plot after

def _bench_crop(tmp_path):
    crop = tmp_path / "crop.npy"
    np.save(crop, load_grid(KINECT).z_mm[100:164, 200:264])
    return crop


def test_bench_refuses_a_plot_it_cannot_write_before_it_runs(tmp_path, capsys, monkeypatch):
    crop = _bench_crop(tmp_path)
    one_error(capsys, "bench", crop, "--no-peers", "--no-temporal", "--plot", tmp_path / "missing" / "b.png",
              expect=["missing", "does not exist"])
    monkeypatch.setitem(sys.modules, "matplotlib", None)          # a core install: no matplotlib
    one_error(capsys, "bench", crop, "--no-peers", "--no-temporal", "--plot", tmp_path / "b.png",
              expect="pip install 'surfpatch[report]'")
    one_error(capsys, "bench", crop, "--topic", "/depth", expect="--topic: for a recording")


def test_a_plot_that_fails_after_the_run_loses_no_result(tmp_path, capsys):
    crop = _bench_crop(tmp_path)
    (tmp_path / "taken.png").mkdir()                              # the plot is named as a folder: savefig fails
    status = main(["bench", str(crop), "--no-peers", "--no-temporal", "--max-error", "0,1", "--json",
                   "--plot", str(tmp_path / "taken.png")])
    out, err = capsys.readouterr()
    assert status == 3
    report = json.loads(out)                                      # every result is out, before the plot
    assert [t["max_error_mm"] for t in report["bar"]] == [0, 1]
    assert {r["codec"] for r in report["runs"]} >= {"compact", "compact-max", "paper-dct"}
    warning = [line for line in err.splitlines() if line.startswith("surfpatch: warning: --plot")]
    assert len(warning) == 1 and "not written" in warning[0]


def test_bench_without_peers_claims_no_comparison(tmp_path, capsys):
    crop = _bench_crop(tmp_path)
    assert main(["bench", str(crop), "--no-peers", "--no-temporal", "--max-error", "1", "--json"]) == 0
    out, err = capsys.readouterr()
    (entry,) = json.loads(out)["bar"]
    assert entry["best_peer"] is None and entry["compact_wins"] is None and entry["compact_wins_fast"] is None
    assert "surfpatch: note: no peer codec ran (--no-peers), so compact is compared with nothing" in err
    assert main(["bench", str(crop), "--no-peers", "--no-temporal", "--max-error", "1"]) == 0
    bar_line = capsys.readouterr().out.strip().splitlines()[-1]
    assert bar_line.split("|")[1].split() == bar_line.split("|")[2].split() == ["-"] * 4   # no "yes" against "-"


def test_a_mesh_read_in_the_wrong_unit_is_named_both_ways(tmp_path, capsys):
    """0.6 told a mesh in mm read with --units m to "use larger spacings"."""
    pytest.importorskip("open3d")
    plane_mm = tmp_path / "plane_mm.obj"          # 300 mm square, in mm
    plane_mm.write_text("v 0 0 0\nv 300 0 1\nv 300 300 2\nv 0 300 1\nf 1 2 3\nf 1 3 4\n")
    one_error(capsys, "encode", plane_mm, "-o", tmp_path / "x.dct", "--units", "m", "--align", "none",
              expect=["plane_mm.obj: the mesh spans 3e+05 x 3e+05 mm (read as m)",
                      "if its lengths are in millimetres, drop --units m; else use larger spacings"])
    plane_m = tmp_path / "plane_m.obj"            # the same plane in metres
    plane_m.write_text("v 0 0 0\nv 0.3 0 0.001\nv 0.3 0.3 0.002\nv 0 0.3 0.001\nf 1 2 3\nf 1 3 4\n")
    one_error(capsys, "encode", plane_m, "-o", tmp_path / "x.dct",
              expect="if its lengths are in metres, give --units m")
    assert run(capsys, "encode", plane_m, "-o", tmp_path / "x.dct", "--units", "m")[0] == 0


def test_every_codec_in_the_bench_plot_has_its_own_colour():
    """0.6's bench.png drew 17 codecs in matplotlib's 10 default colours."""
    matplotlib = pytest.importorskip("matplotlib")
    from surfpatch.bench import PEERS, codec_styles
    codecs = ["compact", "compact-max", "paper-dct", "compact-dct", *PEERS]
    styles = codec_styles(codecs, matplotlib.colormaps["tab20"].colors)
    assert len(codecs) == 16 and len(set(styles.values())) == len(codecs)    # all but compact-temporal, not drawn
    assert len({colour for colour, _ in styles.values()}) == len(codecs)       # by colour alone, too
