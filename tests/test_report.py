"""`surfpatch report`: numbers equal `surfpatch eval`, every promised figure is real."""

import json
import re
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from support import EXAMPLES

pytest.importorskip("matplotlib")

FRAME = EXAMPLES / "azure_kinect_room0_depth_mm.png"
TIMINGS = ("encode_ms", "decode_ms", "densify_ms")


def fusion_rows():
    """A fusion result as benchmarks/fusion.py writes it: two scenes, raw and two bounds."""
    rows = []
    for scene, chamfer in (("face", 0.33), ("room", 6.9)):
        for bound, kb in ((None, 614.4), (1.0, 2.3), (5.0, 1.2)):
            rows.append({"scene": scene, "input": "raw frames" if bound is None else f"compact {bound:g} mm",
                         "bound_mm": bound, "bits_per_frame": 8e3 * kb, "chamfer_mm": chamfer * (1 + (bound or 0) / 10),
                         "f_score_2mm": 0.97, "f_score_5mm": 0.999 - (bound or 0) / 1000, "accuracy_mean_mm": chamfer,
                         "completeness_mean_mm": chamfer, "integrate_ms": 5.0, "blocks": 10})
    return rows


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    from surfpatch.report import run_report
    out = tmp_path_factory.mktemp("report")
    missing = out / "missing.png"
    fusion = out / "fusion.json"
    fusion.write_text(json.dumps(fusion_rows()))
    results = run_report([FRAME, missing], out, qualities=(20, 50, 100), transforms=("dct", "dwt"), densify_m=1,
                         methods=("laplace", "cubic", "directional"), progress=False, fusion=fusion)
    return out, results, missing


def test_numbers_equal_surfpatch_eval(report):
    out, results, _ = report
    saved = json.loads((out / "results.json").read_text())
    assert len(saved["rows"]) == 2 * 3 * 4
    for transform, q, m, method in (("dct", 50, 0, None), ("dwt", 20, 1, "cubic"), ("dct", 100, 1, "laplace"),
                                    ("dwt", 50, 1, "directional")):
        args = [sys.executable, "-m", "surfpatch", "eval", str(FRAME), "--transform", transform, "--q", str(q),
                "--densify", str(m), "--json"] + (["--method", method] if method else [])
        expected = json.loads(subprocess.run(args, capture_output=True, text=True, check=True).stdout)
        row = next(r for r in saved["rows"] if r["transform"] == transform and r["q"] == q and r["densify"] == m
                   and r["method"] == method)
        for key, value in expected.items():
            if key not in TIMINGS + ("input",):
                assert row[key] == value, key


def test_every_promised_figure_is_a_real_png(report):
    out, _, _ = report
    names = ["rmse_vs_q.png", "rate_vs_q.png", "rate_distortion.png", "fusion.png"] + [
        f"error_azure_kinect_room0_depth_mm_{t}_q{q}.png" for t in ("dct", "dwt") for q in (100, 50)]
    for name in names:
        pixels = np.asarray(Image.open(out / name).convert("L"), dtype=float)
        assert pixels.shape[0] > 200 and pixels.shape[1] > 400, name
        assert pixels.var() > 50, f"{name} looks blank"


def test_index_references_only_files_that_exist(report):
    out, _, missing = report
    page = (out / "index.html").read_text()
    targets = re.findall(r"(?:src|href)='([^']+)'", page)
    assert "rmse_vs_q.png" in targets and "results.json" in targets
    assert all((out / target).is_file() for target in targets)
    assert "http" not in page                          # nothing from the network
    assert str(missing) in page                        # the failure is shown


def test_unreadable_input_is_reported_and_skipped(report):
    _, results, missing = report
    assert [f["input"] for f in results["failures"]] == [str(missing)]
    assert "no such file" in results["failures"][0]["error"]
    assert [d["name"] for d in results["inputs"]] == ["azure_kinect_room0_depth_mm"]


def test_report_cli(tmp_path):
    run = lambda *inputs: subprocess.run([sys.executable, "-m", "surfpatch", "report", *map(str, inputs), "--out",
                                          str(tmp_path / "r"), "--q", "50", "--transforms", "dct", "--densify", "0"],
                                         capture_output=True, text=True)
    ok = run(FRAME, tmp_path / "nope.obj")
    assert ok.returncode == 0 and "1 failed" in ok.stderr and "Traceback" not in ok.stderr
    assert (tmp_path / "r" / "rmse_vs_q.png").is_file()
    nothing = run(tmp_path / "nope.obj")
    assert nothing.returncode == 2
    bad = subprocess.run([sys.executable, "-m", "surfpatch", "report", str(FRAME), "--out", str(tmp_path / "x"),
                          "--transforms", "fft"], capture_output=True, text=True)
    assert bad.returncode == 2 and "unknown transform 'fft'" in bad.stderr


def test_rate_distortion_runs_are_the_bench_runs(report):
    from surfpatch.bench import run_bench
    _, results, _ = report
    runs = results["rate_distortion"]
    codecs = {r["codec"] for r in runs}
    assert {"compact", "paper-dct", "compact-dct"} <= codecs
    if results["rate_distortion_peers"]:
        assert {"jpegls", "lerc", "sz3", "zfp", "png", "zstd"} <= codecs
    again = {(r["codec"], r["setting"]): r["bytes"] for r in run_bench([str(FRAME)], temporal=False, peers=False)}
    for r in runs:
        if (r["codec"], r["setting"]) in again:
            assert r["bytes"] == again[(r["codec"], r["setting"])]
    compact = [r for r in runs if r["codec"] == "compact"]
    assert all(r["max_error_mm"] <= max(r["bound_mm"], r["relative_error"] * 16000) for r in compact)


def test_progress_counts_the_runs_that_ran_not_those_of_skipped_inputs(tmp_path, capsys):
    from surfpatch.report import run_report
    results = run_report([tmp_path / "missing.png", FRAME], tmp_path / "out", qualities=(50, 100),
                         transforms=("dct",), densify_m=0, methods=("laplace",), bench=False)
    counts = re.findall(r"report: (\d+)/(\d+) runs", capsys.readouterr().err)
    assert counts[-1] == (str(len(results["rows"])), str(len(results["rows"]))) == ("2", "2")


def test_the_fusion_curve_and_its_table_are_the_file_s_numbers(report):
    out, results, _ = report
    saved = json.loads((out / "results.json").read_text())
    assert saved["fusion"] == fusion_rows()
    page = (out / "index.html").read_text()
    assert "<img src='fusion.png'" in page
    # Each row's cells, as the table prints them: F5 against the raw frames' of its scene.
    for cells in (("face", "compact 5 mm", "1.2", "0.49", "0.9700", "0.9940", "-0.50%"),
                  ("room", "raw frames", "614.4", "6.90", "0.9700", "0.9990", "+0.00%")):
        assert "<tr>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>" in page


@pytest.mark.parametrize("content, message", [
    ("[]", "not a list of rows"), ("{nope", "not JSON"), ('[{"scene": "a"}]', "row 0 has no input, bound_mm"),
    (json.dumps([{**fusion_rows()[1], "chamfer_mm": "x"}]), "row 0 has a figure that is not a finite number"),
    (json.dumps([{**fusion_rows()[0], "scene": ["a"]}]), "row 0's scene and input are not names"),
    (json.dumps(fusion_rows()[1:3]), "scene 'face' needs exactly one raw-frames row")])
def test_a_fusion_file_that_is_not_one_is_refused_before_the_sweep(tmp_path, content, message):
    from surfpatch.codec import SurfpatchError
    from surfpatch.report import run_report
    (tmp_path / "fusion.json").write_text(content)
    with pytest.raises(SurfpatchError, match=re.escape(message)) as caught:
        run_report([FRAME], tmp_path / "out", qualities=(50,), transforms=("dct",), densify_m=0, methods=("laplace",),
                   progress=False, bench=False, fusion=tmp_path / "fusion.json")
    assert str(caught.value).startswith(f"--fusion {tmp_path / 'fusion.json'}: ") and "\n" not in str(caught.value)
    assert not (tmp_path / "out" / "results.json").exists()
