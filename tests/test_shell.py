"""Shell conventions, in this process: stdin that is no record or frame, a cloud
without a camera, progress on a terminal (the console-script round trips through real
pipes are in test_cli.py)."""

import sys

from support import EXAMPLES, one_error, run

KINECT = EXAMPLES / "kinect_capture0001_depth_mm.png"


def test_stdin_that_is_no_record_or_frame_and_a_paper_record_without_its_transform_are_one_line(tmp_path, capsys,
                                                                                                  monkeypatch):
    import io
    paper = tmp_path / "k.dct"
    assert run(capsys, "encode", KINECT, "--q", "20", "-o", paper)[0] == 0
    for data, args, expect in (
            (b"", ("decode", "-", "-o", tmp_path / "o.npz"), "<stdin>: empty input, not a record"),
            (paper.read_bytes(), ("decode", "-", "-o", tmp_path / "o.npz"), "cannot tell the transform: pass "
                                                                           "--transform"),
            (b"hello", ("encode", "-", "-o", tmp_path / "o.spc"), "stdin: not a depth frame or grid"),
            (KINECT.read_bytes(), ("encode", "-", KINECT, "-o", tmp_path / "o"), "stdin holds one frame or grid")):
        monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(data)))
        one_error(capsys, *args, expect=expect)
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(paper.read_bytes())))
    assert run(capsys, "decode", "-", "--transform", "dct", "-o", tmp_path / "o.npz")[0] == 0


def test_a_point_cloud_without_a_camera_says_what_its_x_and_y_are(tmp_path, capsys):
    """0.6 wrote a pixel-index relief in 'metres' without a word."""
    record = tmp_path / "k.spc"
    assert run(capsys, "encode", KINECT, "--profile", "compact", "-o", record)[0] == 0
    status, lines = run(capsys, "decode", record, "-o", tmp_path / "k.pcd")
    assert status == 0 and lines[0].startswith(f"surfpatch: warning: {record}: no camera in the record: the cloud's "
                                               "x and y come from the grid's pitch (1 x 1 mm a sample)")
    assert run(capsys, "encode", KINECT, "--profile", "compact", "--intrinsics", "525,525,319.5,239.5", "-o",
               record)[0] == 0
    status, lines = run(capsys, "decode", record, "-o", tmp_path / "k.pcd")
    assert status == 0 and not any("warning" in line for line in lines)


def test_progress_is_drawn_on_a_terminal_only_and_cleared_for_the_summary():
    import io

    from surfpatch.commands.common import Progress

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    for stream, drawn in ((Terminal(), True), (io.StringIO(), False)):
        progress = Progress("encoding /camera/depth", 3, stream=stream, interval_s=0.0)
        for _ in range(3):
            progress.step()
        progress.close()
        expected = "\rencoding /camera/depth: 1/3\rencoding /camera/depth: 2/3\rencoding /camera/depth: 3/3\r\x1b[K"
        assert stream.getvalue() == (expected if drawn else "")
