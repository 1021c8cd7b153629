"""One check of the codec options for every front door (issue 28, item 3): an option the
chosen coding would ignore is refused by `encode`, the encoder daemon (its command line,
TOML file, environment, `--check-config` and reload) and the demo alike, and a setting
the others make moot (`spool` with live delivery) is refused by the daemons' tables."""

import itertools

import numpy as np
import pytest

from support import REPO, one_error, run
from surfpatch.daemon import config as cfg
from surfpatch.daemon.encoder import check_settings
from surfpatch.base import SurfpatchError

OPTIONS = {"transform": "dwt", "q": "50", "precision": "3", "max-error": "1", "relative-error": "0.01",
           "effort": "max"}
DAEMON = ["encoder", "--ingest", "tcp://127.0.0.1:5555", "--publish", "tcp://127.0.0.1:5556"]


def _flags(names):
    return [word for name in names for word in (f"--{name}", OPTIONS[name])]


def _reason(line):
    """What a refusal says about the options, without the front door's prefix."""
    return line.split("codec settings: ")[-1].removeprefix("surfpatch: error: ")


@pytest.mark.parametrize("profile", ["paper", "compact"])
def test_encode_and_the_encoder_daemon_accept_and_refuse_the_same_options(tmp_path, capsys, profile):
    frame = tmp_path / "frame.npy"
    np.save(frame, np.arange(64, dtype=np.float64).reshape(8, 8) + 500)
    refused = 0
    for size in range(len(OPTIONS) + 1):
        for names in itertools.combinations(OPTIONS, size):
            given = ["--profile", profile, *_flags(names)]
            encode_status, encode_lines = run(capsys, "encode", frame, "-o", tmp_path / "out.rec", *given)
            daemon_status, daemon_lines = run(capsys, *DAEMON, *given, "--check-config")
            assert encode_status == daemon_status, (names, encode_lines, daemon_lines)
            if encode_status:
                refused += 1
                assert encode_status == 2 and len(encode_lines) == len(daemon_lines) == 1
                assert _reason(encode_lines[0]) == _reason(daemon_lines[0]), names
            else:
                assert daemon_lines[0].startswith("encoder configuration is valid: ")
    # paper: the 56 of 64 subsets holding a bound option; compact: the 24 without
    # --transform holding --q or --precision, and the 28 with it holding a bound option.
    assert refused == {"paper": 56, "compact": 24 + 28}[profile]


def test_the_daemon_names_the_layer_an_ignored_option_came_from(tmp_path, monkeypatch):
    toml = tmp_path / "encoder.toml"
    toml.write_text('profile = "paper"\neffort = "max"\nmax-error = 2.0\n')
    settings = cfg.resolve(cfg.ENCODER_SETTINGS, {"config": str(toml), "ingest": ["tcp://a:1"],
                                                  "publish": "tcp://*:2"}, environ={})
    with pytest.raises(SurfpatchError) as caught:
        check_settings(settings)
    assert str(caught.value) == (f"encoder: codec settings: max-error (from {toml}) and effort (from {toml}) need "
                                 "--profile compact: the paper profile keeps its Q rule")
    settings = cfg.resolve(cfg.ENCODER_SETTINGS, {"ingest": ["tcp://a:1"], "publish": "tcp://*:2"},
                           environ={"SURFPATCH_Q": "50"})
    with pytest.raises(SurfpatchError, match=r"q \(from SURFPATCH_Q\) goes with --transform"):
        check_settings(settings)
    # A default is not a choice: the defaults of both profiles' options never conflict.
    assert check_settings(cfg.resolve(cfg.ENCODER_SETTINGS, {"ingest": ["tcp://a:1"], "publish": "tcp://*:2"},
                                      environ={})) == "compact max error 1 mm, effort fast"
    assert check_settings(cfg.resolve(cfg.ENCODER_SETTINGS, {"ingest": ["tcp://a:1"], "publish": "tcp://*:2",
                                                             "profile": "paper"}, environ={})) == "dct Q=20"


def test_compact_with_a_transform_is_the_same_record_kind_everywhere(capsys):
    status, lines = run(capsys, *DAEMON, "--transform", "dwt", "--q", "50", "--check-config")
    assert status == 0 and lines == ["encoder configuration is valid: compact dwt Q=50"]


@pytest.mark.parametrize("table, given, expect", [
    (cfg.ENCODER_SETTINGS, {"spool": "/tmp/s"}, "--spool applies only with --delivery reliable"),
    (cfg.ENCODER_SETTINGS, {"receivers": ["rx1"]}, "--receivers applies only with --delivery reliable"),
    (cfg.RECEIVER_SETTINGS, {"name": "rx1"}, "--name applies only with --delivery reliable"),
    (cfg.RECEIVER_SETTINGS, {"credit": 8}, "--credit applies only with --delivery reliable"),
    (cfg.RECEIVER_SETTINGS, {"record-encoding": "16UC1"}, "--record-encoding applies only with --record"),
    (cfg.RECEIVER_SETTINGS, {"keep-last": 3, "out": "/tmp"}, "--keep-last applies only with --save"),
    (cfg.RECEIVER_SETTINGS, {"wait-subscribers": 1}, "--wait-subscribers applies only with --publish"),
])
def test_a_setting_the_others_make_moot_is_refused(table, given, expect):
    with pytest.raises(cfg.ConfigError, match=expect):
        cfg.resolve(table, given, environ={})
    other, allowed = next(s.needs for s in table if s.name in given and s.needs)
    fixed = {**given, other: allowed[0] if allowed else ("x" if other == "record" else
                                                          ["ply"] if other == "save" else "tcp://*:1")}
    cfg.resolve(table, fixed, environ={})              # what it needs given: accepted


def test_a_setting_two_others_use_needs_one_of_them(tmp_path):
    """--live-view-fps and -stride shape both the server and the --live-view-mcap file."""
    with pytest.raises(cfg.ConfigError, match="--live-view-fps applies only with --live-view or --live-view-mcap"):
        cfg.resolve(cfg.RECEIVER_SETTINGS, {"live-view-fps": 5.0}, environ={})
    for given in ({"live-view": 0}, {"live-view-mcap": str(tmp_path / "x.mcap")}):
        assert cfg.resolve(cfg.RECEIVER_SETTINGS, {"live-view-fps": 5.0, **given}, environ={})["live-view-fps"] == 5.0
    with pytest.raises(cfg.ConfigError, match="--live-view-host applies only with --live-view,"):
        cfg.resolve(cfg.RECEIVER_SETTINGS, {"live-view-host": "0.0.0.0", "live-view-mcap": "x.mcap"}, environ={})
    # Port 0 (any free port) is a live view: what needs one is taken with it.
    assert cfg.resolve(cfg.RECEIVER_SETTINGS, {"live-view": 0, "live-view-host": "0.0.0.0"},
                       environ={})["live-view-host"] == "0.0.0.0"


def test_a_moot_setting_in_a_file_names_the_file(tmp_path):
    toml = tmp_path / "receiver.toml"
    toml.write_text('credit = 8\n')
    with pytest.raises(cfg.ConfigError, match=rf"credit \(from {tmp_path}.*\) applies only with --delivery reliable"):
        cfg.resolve(cfg.RECEIVER_SETTINGS, {"config": str(toml)}, environ={})
    assert cfg.resolve(cfg.RECEIVER_SETTINGS, {"config": str(toml)}, environ={"SURFPATCH_DELIVERY": "reliable"})


@pytest.mark.parametrize("options, expect", [
    (["--q", "50"], "--q goes with --transform"),
    (["--profile", "paper", "--max-error", "2"], "--max-error needs --profile compact"),
    (["--transform", "dct", "--key-interval", "5"], "--key-interval does not apply with --transform"),
])
def test_the_demo_refuses_what_the_encoder_would_ignore_before_it_renders(tmp_path, capsys, options, expect):
    one_error(capsys, "demo", "--frames", "2", "--out", tmp_path / "demo", *options, expect=expect)
    assert not (tmp_path / "demo").exists()


def test_the_shipped_configs_set_nothing_that_is_ignored():
    for name, table in (("encoder", cfg.ENCODER_SETTINGS), ("receiver", cfg.RECEIVER_SETTINGS)):
        cfg.resolve(table, {"config": str(REPO / "systemd" / f"{name}.toml")}, environ={})


def test_a_mistyped_environment_setting_is_refused_with_the_nearest_name():
    with pytest.raises(cfg.ConfigError, match="environment SURFPATCH_MAX_EROR: no such setting: did you mean "
                                              "SURFPATCH_MAX_ERROR?"):
        cfg.resolve(cfg.ENCODER_SETTINGS, {}, environ={"SURFPATCH_MAX_EROR": "2"})
    with pytest.raises(cfg.ConfigError, match="environment SURFPATCH_NOTHING_LIKE_IT: no such setting$"):
        cfg.resolve(cfg.ENCODER_SETTINGS, {}, environ={"SURFPATCH_NOTHING_LIKE_IT": "1"})
    # One environment may serve both daemons: the receiver's setting is no typo to the encoder.
    assert cfg.resolve(cfg.ENCODER_SETTINGS, {}, environ={"SURFPATCH_DENSIFY": "3", "SURFPATCH_DEBUG": "1"})


# ------------------------------------------------------------------ parameters declared once (issue 29)

def _trial_values(param):
    """Text a user might give for ``param``: its edges, just past them, and nonsense."""
    if param.choices:
        return [*param.choices, "bogus", param.choices[0].upper()]
    low, high = param.low, param.high
    values = [low, high, low - 1, high + 1, (low + high) / 2, 0, -0.5, "nan", "inf", "x", "", "1e400"]
    if param.type is int:
        values += [low + 0.5, "2.5"]
    if param.zero_allowed:
        values += [low / 10, low * 10, "1e-300"]
    return [v if isinstance(v, str) else repr(v) for v in values]


#: The commands whose options are codec settings (``decode --transform`` names a record's,
#: and bench's --max-error is a list, each item checked by the declaration).
CODEC_COMMANDS = ("encode", "eval", "demo")


def _encode_action(option):
    import argparse

    from surfpatch.cli import build_parser
    parser = build_parser()
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices
    return {name: next(a for a in sub._actions if option in a.option_strings)
            for name, sub in commands.items()
            if name in CODEC_COMMANDS and any(option in a.option_strings for a in sub._actions)}


def _accepts(call, value):
    import argparse
    try:
        call(value)
    except (ValueError, TypeError, argparse.ArgumentTypeError, cfg.ConfigError):
        return False
    return True


def test_every_front_door_takes_a_codec_setting_from_its_one_declaration():
    """One declaration of each codec setting (codec/params.py): every command that has
    the option, the encoder daemon's setting (TOML and environment alike), the codecs'
    constructors and the numcodecs and zarr configs accept exactly the same values, and
    the command line's and the daemon's help say what the declaration says."""
    from surfpatch.arrays import STORE_SETTINGS, store_settings
    from surfpatch.codec import CompactCodec, PaperCodec
    from surfpatch.codec.params import CODEC_PARAMS
    settings = {s.name: s for s in cfg.ENCODER_SETTINGS}
    codec_of = {"transform": lambda v: PaperCodec(transform=v), "q": lambda v: PaperCodec(q=v),
                "precision": lambda v: PaperCodec(precision=v), "max-error": lambda v: CompactCodec(max_error_mm=v),
                "relative-error": lambda v: CompactCodec(relative_error=v), "effort": lambda v: CompactCodec(effort=v)}
    checked = 0
    for name, param in CODEC_PARAMS.items():
        actions = _encode_action(f"--{name}")
        assert actions, name
        for command, action in actions.items():
            assert action.help.replace("%%", "%").count(param.help) == 1, (command, name)
            assert action.choices == param.choices and action.metavar == param.metavar, (command, name)
        assert param.help in settings[name].help and settings[name].type is param.type
        for text in _trial_values(param):
            expected = _accepts(param.parse, text)
            for command, action in actions.items():
                parse = action.type or (lambda v: None if v in action.choices else int("choice"))
                assert _accepts(parse, text) == expected, (command, name, text)
            assert _accepts(lambda v: settings[name].convert(v, "env"), text) == expected, (name, text)
            if text in ("", "x"):
                continue
            # A codec and a store take numbers, not text: they agree with the declaration's
            # check of the number (6.0 is a precision; the text "6.0" is not).
            value = text if param.choices else float(text)
            expected = _accepts(param.parse, value)
            if name in codec_of:
                assert _accepts(codec_of[name], value) == expected, (name, text)
            if param.key in STORE_SETTINGS:
                assert _accepts(lambda v: store_settings("store", **{param.key: v}), value) == expected
            checked += 1
    assert checked == 68          # 9 choices and 59 numbers over the seven settings ("" and "x" apart)


def test_the_demo_states_the_encoder_daemons_defaults():
    defaults = {s.name: s.default for s in cfg.ENCODER_SETTINGS}
    for name, action in _encode_action("--q").items() | _encode_action("--max-error").items():
        if name == "demo":
            option = action.option_strings[0][2:]
            assert action.help.endswith(f"(default {defaults[option]})"), (option, action.help)


def test_the_stores_configs_are_the_declared_settings():
    import dataclasses

    from surfpatch.arrays import STORE_SETTINGS
    pytest.importorskip("numcodecs")
    from surfpatch.storage import SurfpatchCompact
    config = SurfpatchCompact(max_error=2).get_config()
    assert config == {"id": "surfpatch_compact", "max_error": 2.0, "relative_error": 0.0, "effort": "fast",
                      "dtype": "<u2"}
    with pytest.raises(TypeError, match="surfpatch_compact has no setting 'max_error_mm'"):
        SurfpatchCompact(max_error_mm=1)
    pytest.importorskip("zarr", reason="zarr 3 needs Python 3.11 or later")
    from surfpatch.zarr3 import CompactArrayCodec
    assert tuple(f.name for f in dataclasses.fields(CompactArrayCodec)) == STORE_SETTINGS
    assert CompactArrayCodec(max_error=2).to_dict()["configuration"] == {"max_error": 2.0, "relative_error": 0.0,
                                                                         "effort": "fast"}
    with pytest.raises(ValueError, match=r"surfpatch.compact max_error must be 0 \(lossless\) or 1e-06..1e\+06 mm"):
        CompactArrayCodec(max_error=1e-9)
