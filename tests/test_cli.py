"""The `surfpatch` console script, run as a user runs it."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from support import EXAMPLES
from surfpatch.bench import PEERS
from surfpatch.codec import dumps, load_grid

FRAME = EXAMPLES / "azure_kinect_room0_depth_mm.png"


def surfpatch(*args, cwd=None):
    exe = shutil.which("surfpatch", path=str(Path(sys.executable).parent)) or "surfpatch"
    return subprocess.run([exe, *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=300)


@pytest.mark.parametrize("command", [[], ["encode"], ["decode"], ["eval"]])
def test_help_on_every_subcommand(command):
    result = surfpatch(*command, "--help")
    assert result.returncode == 0 and "usage: surfpatch" in result.stdout


def test_encode_writes_the_record_and_its_sidecar(tmp_path):
    record = tmp_path / "room.dwt"
    result = surfpatch("encode", FRAME, "-o", record, "--transform", "dwt", "--q", "40")
    assert result.returncode == 0, result.stderr
    assert record.read_text() == dumps(load_grid(FRAME), "dwt", 40)
    sidecar = json.loads(Path(str(record) + ".json").read_text())
    assert sidecar["codec"] == {"id": "surfpatch.paper.v1", "transform": "dwt", "q": 40, "precision": 4}
    assert str(record) in result.stderr


@pytest.mark.parametrize("suffix", [".npy", ".png", ".ply", ".obj", ".npz", ".xyz"])
def test_decode_to_every_output_type(tmp_path, suffix):
    record = tmp_path / "room.dct"
    assert surfpatch("encode", FRAME, "-o", record, "--q", "100").returncode == 0
    out = tmp_path / f"out{suffix}"
    result = surfpatch("decode", record, "-o", out)
    assert result.returncode == 0, result.stderr
    assert out.stat().st_size > 0
    if suffix in (".npy", ".png", ".npz"):
        original = load_grid(FRAME)
        decoded = load_grid(out)
        valid = original.valid
        assert np.max(np.abs(decoded.z_mm[valid] - original.z_mm[valid])) < (0.5 + 1e-3 if suffix == ".png" else 1e-3)


def test_decode_densify_and_transform_from_suffix(tmp_path):
    record = tmp_path / "room.dft"
    assert surfpatch("encode", FRAME, "-o", record, "--transform", "dft").returncode == 0
    Path(str(record) + ".json").unlink()          # the suffix alone names the transform
    out = tmp_path / "dense.npy"
    result = surfpatch("decode", record, "-o", out, "--densify", "3", "--method", "cubic")
    assert result.returncode == 0, result.stderr
    assert np.load(out).shape == ((288 - 1) * 4 + 1, 320)


def test_eval_json_has_the_promised_keys():
    result = surfpatch("eval", FRAME, "--transform", "dct", "--q", "50", "--densify", "3", "--json")
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout)
    for key in ("bytes", "valid_points", "rmse_mm", "max_abs_mm", "dense_rmse_mm", "dense_max_abs_mm",
                "rate_vs_obj", "rate_vs_xyz", "encode_ms", "decode_ms", "densify_ms"):
        assert key in figures, key
    assert figures["rows"] == 72 and figures["dense_rows"] == 285 and figures["q"] == 50
    assert 0 < figures["rate_vs_xyz"] < figures["rate_vs_obj"] < 1


def test_eval_human_output():
    result = surfpatch("eval", FRAME, "--q", "100")
    assert result.returncode == 0 and "rmse_mm" in result.stdout and "{" not in result.stdout


def _assert_clean_error(result, *fragments):
    assert result.returncode == 2, (result.returncode, result.stderr)
    lines = result.stderr.strip().split("\n")
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    for fragment in fragments:
        assert fragment in lines[0]


def test_bad_inputs_exit_2_with_one_line(tmp_path):
    _assert_clean_error(surfpatch("encode", tmp_path / "nope.png", "-o", tmp_path / "x.dct"), "nope.png", "no such file")
    (tmp_path / "junk.png").write_bytes(b"not a png")
    _assert_clean_error(surfpatch("eval", tmp_path / "junk.png"), "junk.png", "cannot read")
    (tmp_path / "bad.dct").write_text("1 1 2 2 50\n1 2 3.0\n")
    _assert_clean_error(surfpatch("decode", tmp_path / "bad.dct", "-o", tmp_path / "o.npy"), "bad.dct: header declares D1=2",
                        "1 data lines")
    (tmp_path / "bin.dct").write_bytes(b"\xff\xfe")
    _assert_clean_error(surfpatch("decode", tmp_path / "bin.dct", "-o", tmp_path / "o.npy"), "not ASCII")
    (tmp_path / "r.rec").write_text("1 1 1 1 100\n1 1 5.0\n")
    _assert_clean_error(surfpatch("decode", tmp_path / "r.rec", "-o", tmp_path / "o.npy"), "cannot tell the transform")
    _assert_clean_error(surfpatch("decode", tmp_path / "r.rec", "-o", tmp_path / "o.jpg", "--transform", "dct"),
                        "unsupported output type")
    _assert_clean_error(surfpatch("encode", FRAME, "-o", tmp_path / "missing-dir" / "x.dct"), "missing-dir")


@pytest.mark.parametrize("args", [["--q", "0"], ["--q", "abc"], ["--transform", "fft"], ["--pitch", "-1"],
                                  ["--precision", "40"]])
def test_bad_options_exit_2(args):
    result = surfpatch("eval", FRAME, *args)
    assert result.returncode == 2 and "Traceback" not in result.stderr


def test_simulate_writes_frames_that_encode(tmp_path):
    result = surfpatch("simulate", "--scene", "face", "--camera", "ortho", "--size", "80x100", "--pitch", "2",
                       "--sensor", "tof", "--frames", "3", "--seed", "5", "--out", tmp_path / "frames")
    assert result.returncode == 0, result.stderr
    frames = sorted((tmp_path / "frames").glob("frame_*.png"))
    assert [f.name for f in frames] == ["frame_000000.png", "frame_000001.png", "frame_000002.png"]
    record = tmp_path / "f.dct"
    assert surfpatch("encode", frames[0], "-o", record).returncode == 0
    assert record.read_text().startswith("2.0 2.0 100 80 100\n")      # pitch from the sidecar


def test_simulate_describe_compares_with_a_real_frame():
    result = surfpatch("simulate", "--size", "160x120", "--intrinsics", "131.25,131.25,79.5,59.5", "--describe",
                       "--compare", EXAMPLES / "kinect_capture0001_depth_mm.png")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["sensor"]["model"] == "structured-light"
    for side in ("simulated", "real"):
        assert {"fraction_invalid", "distinct_values", "flat_patch_sigma_mm"} <= set(report[side])
    assert report["real"]["distinct_values"] == 120


@pytest.mark.parametrize("args, fragment", [
    (["--scene", "castle", "--out", "x"], "unknown scene 'castle'"),
    (["--scene", "missing.obj", "--out", "x"], "missing.obj: no such mesh file"),
    (["--size", "0x480", "--out", "x"], "frame size"),
    (["--fps", "0", "--out", "x"], "--fps must be > 0"),
    (["--fps", "-5", "--out", "x"], "--fps must be > 0"),
    (["--frames", "10"], "give --out DIR, --publish ENDPOINT or --describe"),
    (["--publish", "nonsense://here", "--frames", "1"], "nonsense://here"),
])
def test_simulate_bad_arguments(tmp_path, args, fragment):
    result = surfpatch("simulate", *args, cwd=tmp_path)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert fragment in result.stderr


def test_simulate_unreadable_mesh(tmp_path):
    (tmp_path / "bad.obj").write_text("nothing here\n")
    result = surfpatch("simulate", "--scene", tmp_path / "bad.obj", "--out", tmp_path / "o")
    _assert_clean_error(result, "bad.obj", "not a triangle mesh")


def subscribe_to_publisher(args, endpoint, topic, count):
    """Run a publishing `surfpatch` command; return (messages a SUB received, returncode,
    stdout, stderr)."""
    import zmq

    from surfpatch.daemon.wire import unpack
    exe = shutil.which("surfpatch", path=str(Path(sys.executable).parent))
    process = subprocess.Popen([exe, *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    context = zmq.Context()
    subscriber = context.socket(zmq.SUB)
    subscriber.setsockopt(zmq.LINGER, 0)
    subscriber.setsockopt(zmq.SUBSCRIBE, topic)
    subscriber.connect(endpoint)
    received = []
    try:
        while len(received) < count and subscriber.poll(20_000):
            received.append(unpack(subscriber.recv_multipart()))
        out, err = process.communicate(timeout=60)
    finally:
        process.kill()
        subscriber.close()
        context.destroy(linger=0)
    return received, process.returncode, out, err


def test_simulate_publishes_live(tmp_path):
    endpoint = f"ipc://{tmp_path / 'sim.ipc'}"
    received, status, out, err = subscribe_to_publisher(
        ["simulate", "--scene", "terrain", "--size", "32x24", "--intrinsics", "26,26,15.5,11.5", "--sensor", "ideal",
         "--frames", "12", "--fps", "100", "--publish", endpoint], endpoint, b"frame.sim0", 12)
    assert [m.seq for m in received] == list(range(12))
    assert status == 0, err
    summary = json.loads(out)
    assert summary["frames_sent"] == 12 and summary["frames_late"] >= 0


def test_demo_runs_the_whole_pipeline(tmp_path):
    result = surfpatch("demo", "--frames", "12", "--fps", "10", "--size", "160x120", "--out", tmp_path / "demo",
                       "--json")
    assert result.stdout.strip(), result.stderr[-3000:]        # a summary, whatever became of the frames
    summary = json.loads(result.stdout)
    for key in ("frames_sent", "frames_encoded", "frames_reconstructed", "frames_dropped", "errors",
                "bytes_per_frame", "ratio_vs_raw", "ratio_vs_obj", "rmse_mm", "latency_p50_ms", "latency_p99_ms"):
        assert key in summary, key
    # A loaded machine may make a daemon drop a frame (the encoder's inflight bound, a
    # timeout): every loss must be counted by its reason, and only a loss fails the demo.
    lost = summary["frames_dropped"]
    assert summary["frames_sent"] == 12 and summary["errors"] == 0 and summary["dropped_before_encoder"] == 0
    assert summary["frames_encoded"] + sum(summary["encoder_drops"].values()) == 12
    assert summary["frames_reconstructed"] + sum(summary["receiver_drops"].values()) == summary["frames_encoded"]
    assert summary["frames_reconstructed"] == 12 - lost >= 6
    assert result.returncode == (1 if lost else 0), result.stderr[-3000:]
    assert summary["exit_status"] == {"encoder": 0, "receiver": 0}
    assert summary["settings"]["max_error_mm"] == 1.0      # the encoder daemon's default codec
    assert 0 < summary["rmse_mm"] < 100 and summary["ratio_vs_obj"] > 1
    # The camera came back with every grid, and the points err about as the depths do
    # (each ray is at most 1.3 times its depth here, off axis).
    assert summary["frames_without_their_camera"] == 0
    assert summary["rmse_mm"] / 1000 <= summary["rmse_m"] <= 1.3 * summary["rmse_mm"] / 1000
    assert len(list((tmp_path / "demo").glob("sim0_*.ply"))) == 1        # the last reconstruction's mesh


def test_replay_publishes_recorded_frames(tmp_path):
    from surfpatch.daemon.wire import frame_array
    endpoint = f"ipc://{tmp_path / 'replay.ipc'}"
    frames = [EXAMPLES / "azure_kinect_room0_depth_mm.png", EXAMPLES / "kinect_capture0001_depth_mm.png"]
    received, status, out, err = subscribe_to_publisher(
        ["replay", *frames, "--endpoint", endpoint, "--fps", "20", "--sensor", "rec"], endpoint, b"frame.rec", 2)
    assert status == 0, err
    assert [m.seq for m in received] == [0, 1]
    from PIL import Image
    np.testing.assert_array_equal(frame_array(received[1]), np.asarray(Image.open(frames[1])))


def test_replay_takes_a_folder_with_intrinsics_and_depth_scale_as_encode_does(tmp_path):
    """0.6's replay took no folder and no camera for PNG frames, so a receiver's .pcd of a
    replayed PNG was a pixel-index relief."""
    from PIL import Image

    from surfpatch.daemon.wire import frame_array
    frames = tmp_path / "frames"
    frames.mkdir()
    depth = np.asarray(Image.open(EXAMPLES / "kinect_capture0001_depth_mm.png"))
    for name in ("b.png", "a.png"):                  # sent in name order
        shutil.copy(EXAMPLES / "kinect_capture0001_depth_mm.png", frames / name)
    endpoint = f"ipc://{tmp_path / 'replay.ipc'}"
    received, status, out, err = subscribe_to_publisher(
        ["replay", frames, "--endpoint", endpoint, "--sensor", "rec", "--intrinsics", "525,525,319.5,239.5",
         "--depth-scale", "5000"], endpoint, b"frame.rec", 2)
    assert status == 0, err
    assert [m.seq for m in received] == [0, 1]
    for message in received:
        camera = message.camera.get_config()
        assert (camera["fx"], camera["cx"], camera["width"], camera["height"]) == (525.0, 319.5, 640, 480)
        # 5000 units per metre: each value is 0.2 mm, so the frame comes in at a fifth of its values.
        np.testing.assert_allclose(frame_array(message)[depth > 0], depth[depth > 0] / 5, rtol=1e-6)
    result = surfpatch("replay", frames, "--endpoint", endpoint, "--fps", "10", "--realtime")
    _assert_clean_error(result, "--fps and --realtime")


def test_replay_refuses_an_unreadable_file_before_sending(tmp_path):
    (tmp_path / "bad.png").write_bytes(b"nope")
    result = surfpatch("replay", tmp_path / "bad.png", "--endpoint", "tcp://127.0.0.1:*")
    _assert_clean_error(result, "bad.png", "cannot read")


def test_eval_of_a_grid_without_valid_samples_is_valid_json(tmp_path):
    """Only row 1 is valid, and --densify 1 encodes rows 0 and 2: nothing to measure,
    so the figures are null, never NaN in the JSON."""
    z = np.full((3, 4), np.nan)
    z[1] = 500.0
    np.save(tmp_path / "empty.npy", z)
    result = surfpatch("eval", tmp_path / "empty.npy", "--densify", "1", "--json")
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout, parse_constant=lambda name: pytest.fail(f"{name} in JSON"))
    assert figures["valid_points"] == 0 and figures["rmse_mm"] is None and figures["rate_vs_obj"] is None


# ------------------------------------------------------------------ compact profile

KINECT = EXAMPLES / "kinect_capture0001_depth_mm.png"


def test_compact_encode_and_decode(tmp_path):
    from surfpatch.codec.compact import decode_compact, encode_compact
    record = tmp_path / "frame.spc"
    result = surfpatch("encode", KINECT, "-o", record, "--profile", "compact", "--max-error", "1",
                       "--relative-error", "0.0025")
    assert result.returncode == 0, result.stderr
    assert "compact max error 1 mm, relative 0.0025" in result.stderr
    grid = load_grid(KINECT)
    assert record.read_text() == encode_compact(grid, 1.0, 0.0025)
    assert json.loads(Path(str(record) + ".json").read_text())["codec"]["id"] == "surfpatch.compact.v3"
    out = tmp_path / "frame.npy"
    result = surfpatch("decode", record, "-o", out)      # a compact record describes itself
    assert result.returncode == 0, result.stderr
    np.testing.assert_array_equal(np.load(out), decode_compact(record.read_text()).z_mm)
    result = surfpatch("encode", KINECT, "-o", tmp_path / "t.spc", "--profile", "compact", "--transform", "dct",
                       "--q", "30")
    assert result.returncode == 0 and "compact dct Q=30" in result.stderr


def test_compact_errors_exit_2_with_one_line(tmp_path):
    _assert_clean_error(surfpatch("encode", KINECT, "-o", tmp_path / "x", "--max-error", "1"),
                        "needs --profile compact")
    np.save(tmp_path / "frac.npy", np.array([[1.25, 2.5], [3.0, np.nan]]))
    _assert_clean_error(surfpatch("encode", tmp_path / "frac.npy", "-o", tmp_path / "x", "--profile", "compact"),
                        "integer-mm")
    result = surfpatch("encode", KINECT, "-o", tmp_path / "x", "--profile", "compact", "--relative-error", "1.5")
    assert result.returncode == 2 and result.stderr.strip().split("\n")[-1].endswith(
        "error: argument --relative-error: must be in [0, 1), got '1.5'")
    surfpatch("encode", KINECT, "-o", tmp_path / "ok.spc", "--profile", "compact")
    text = (tmp_path / "ok.spc").read_text()
    (tmp_path / "cut.spc").write_text(text[:len(text) // 2] + "\n")
    _assert_clean_error(surfpatch("decode", tmp_path / "cut.spc", "-o", tmp_path / "o.npy"), "cut.spc",
                        "truncated")
    (tmp_path / "flip.spc").write_text(text[:-10] + ("0" if text[-10] != "0" else "1") + text[-9:])
    _assert_clean_error(surfpatch("decode", tmp_path / "flip.spc", "-o", tmp_path / "o.npy"), "flip.spc",
                        "corrupted")


def test_bench_measures_every_codec_and_writes_the_plot(tmp_path):
    pytest.importorskip("imagecodecs")
    crop = tmp_path / "crop1.npy"            # crop1, crop2: one scene's consecutive frames
    grid = load_grid(KINECT)
    np.save(crop, grid.z_mm[100:228, 200:360])
    np.save(tmp_path / "crop2.npy", grid.z_mm[101:229, 200:360])
    result = surfpatch("bench", crop, tmp_path / "crop2.npy", "--max-error", "0,2", "--json",
                       "--plot", tmp_path / "bench.png")
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout)
    runs = [r for r in report["runs"] if "bytes" in r]
    codecs = {r["codec"] for r in runs}
    assert {"compact", "compact-max", "compact-temporal", "paper-dct", "compact-dct", "jpegls", "lerc", "sz3", "zfp", "png",
            "png-1", "zstd", "rvl", "jpegxl-1", "jpegxl-2", "jpegxl-3", "jpegxl-7"} <= codecs
    # Peers are measured, not assumed: what JPEG XL and RVL gave back is within the bound
    # they were run at, with the mask exact.
    for r in runs:
        if r["codec"].startswith(("jpegxl", "rvl", "png")):
            assert r["max_error_mm"] <= r["bound_mm"] and r["mask_exact"], r
    for r in runs:
        if r["codec"].startswith("compact") and r["bound_mm"] is not None:
            bound = max(r["bound_mm"], r.get("relative_error", 0) * 4000)
            assert r["max_error_mm"] <= bound and r["mask_exact"]
    lossless = [r for r in runs if r["codec"] in ("compact", "compact-max") and r["setting"] == "e=0"]
    assert len(lossless) == 4 and all(r["max_error_mm"] == 0 for r in lossless)
    assert [t["max_error_mm"] for t in report["bar"]] == [0, 2, 0, 2]
    for t in report["bar"]:
        fast = [r for r in runs if r["file"] == t["file"] and r["codec"] in PEERS
                and r["max_error_mm"] <= t["max_error_mm"] and r["encode_ms"] <= t["fast_encode_ms"]]
        assert t["fast_peer_bytes"] == min(r["bytes"] for r in fast)
        assert t["compact_wins_fast"] == (t["compact_bytes"] <= t["fast_peer_bytes"])
    assert (tmp_path / "bench.png").stat().st_size > 10_000
    np.testing.assert_array_equal(np.load(tmp_path / "crop2.npy"), grid.z_mm[101:229, 200:360])   # inputs untouched
    result = surfpatch("bench", crop, "--no-peers", "--no-temporal")
    assert result.returncode == 0 and "compact" in result.stdout and "jpegls" not in result.stdout
    _assert_clean_error(surfpatch("bench", tmp_path / "missing.png"), "missing.png", "no such file")



def test_simulate_warns_of_a_scene_it_cannot_see_and_writes_strict_json(tmp_path):
    """0.6: a mesh in metres rendered 100 % invalid frames without a word, and --describe
    printed NaN, which strict JSON parsers refuse."""
    scene = tmp_path / "plane_m.obj"
    scene.write_text("v -0.25 -0.25 0\nv 0.25 -0.25 0\nv 0.25 0.25 0\nv -0.25 0.25 0\nf 1 2 3\nf 1 3 4\n")
    result = surfpatch("simulate", "--scene", scene, "--size", "160x120", "--intrinsics", "131.25,131.25,79.5,59.5",
                       "--describe")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout, parse_constant=lambda name: pytest.fail(f"{name} in --describe's JSON"))
    assert report["simulated"]["fraction_invalid"] == 1.0 and report["simulated"]["flat_patch_sigma_mm"] is None
    assert result.stderr.splitlines() == [
        "simulate: warning: frame 0 of the scene plane_m has no valid depth: the scene lies 2.121-2.121 mm away, "
        "outside the sensor's 450-4000 mm: a mesh in metres? give --units m"]
    result = surfpatch("simulate", "--scene", scene, "--units", "m", "--size", "160x120", "--intrinsics",
                       "131.25,131.25,79.5,59.5", "--describe")
    assert result.returncode == 0 and result.stderr == "", result.stderr
    assert json.loads(result.stdout)["simulated"]["fraction_invalid"] < 0.99          # 2.12 m away: seen
    # The demo refuses a scene it cannot see, before it makes --out (0.6: a TypeError after
    # streaming 150 empty frames).
    result = surfpatch("demo", "--scene", scene, "--size", "160x120", "--frames", "3", "--out", tmp_path / "demo")
    last = result.stderr.strip().splitlines()[-1]
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert last.startswith("surfpatch: error: frame 0 of the scene plane_m has no valid depth") and "--units m" in last
    assert not (tmp_path / "demo").exists()
    _assert_clean_error(surfpatch("simulate", "--units", "m", "--describe"), "--units is for a mesh file")


# ------------------------------------------------------------------ shell conventions
def _surfpatch(*args, stdin=b""):
    return subprocess.run([sys.executable, "-m", "surfpatch", *map(str, args)], input=stdin, capture_output=True,
                          timeout=300)


@pytest.mark.processes
def test_dash_is_stdin_and_stdout_and_gives_the_same_bytes_as_files(tmp_path):
    """0.6 wrote files named '-' and '-.json', and read a file named '-'."""
    camera = ["--intrinsics", "525,525,319.5,239.5"]
    assert _surfpatch("encode", KINECT, "--profile", "compact", *camera, "-o", tmp_path / "k.spc").returncode == 0
    assert _surfpatch("decode", tmp_path / "k.spc", "-o", tmp_path / "k.pcd").returncode == 0
    encoded = _surfpatch("encode", "-", "--profile", "compact", *camera, "-o", "-", stdin=KINECT.read_bytes())
    assert encoded.returncode == 0 and encoded.stdout == (tmp_path / "k.spc").read_bytes(), encoded.stderr
    decoded = _surfpatch("decode", "-", "-o", "-", "--format", "pcd", stdin=encoded.stdout)
    assert decoded.returncode == 0 and decoded.stdout == (tmp_path / "k.pcd").read_bytes(), decoded.stderr
    assert not list(Path.cwd().glob("-*")) and sorted(p.name for p in tmp_path.iterdir()) == [
        "k.pcd", "k.spc", "k.spc.json"]
    # The reader of a pipe stops early: quiet, with a shell's status for SIGPIPE.
    head = subprocess.run(f"{sys.executable} -m surfpatch decode {tmp_path / 'k.spc'} -o - --format xyz | head -c 10",
                          shell=True, capture_output=True, timeout=300, executable="/bin/bash")
    assert len(head.stdout) == 10 and b"error" not in head.stderr, head.stderr
