"""Endpoints checked once, wherever one is taken: libzmq takes a TCP port modulo 2^16,
so 0.6's encoder given tcp://127.0.0.1:70000 said "valid" and published on 4464."""

import pytest

from support import one_error, run, usage_error
from surfpatch.daemon.endpoints import check_endpoint


@pytest.mark.parametrize("endpoint, bind", [
    ("tcp://127.0.0.1:5555", False), ("tcp://localhost:1", False), ("tcp://scanner-01.lab:65535", False),
    ("tcp://[::1]:5555", False), ("tcp://eth0;192.168.1.2:5555", False), ("tcp://*:5555", True),
    ("tcp://127.0.0.1:*", True), ("tcp://127.0.0.1:0", True), ("tcp://eth0:5555", True),
    ("ipc:///run/surfpatch/records", False), ("ipc://@surfpatch", True), ("inproc://frames", True),
])
def test_the_endpoints_zeromq_takes_as_written_are_accepted(endpoint, bind):
    assert check_endpoint(endpoint, bind=bind) == endpoint


@pytest.mark.parametrize("endpoint, bind, message", [
    ("tcp://127.0.0.1:70000", True, "port '70000' is not 1..65535 (or * for any free port)"),
    ("tcp://127.0.0.1:99999", False, "port '99999' is not 1..65535"),
    ("tcp://127.0.0.1:65536", False, "port '65536' is not 1..65535"),
    ("tcp://127.0.0.1:-1", False, "port '-1' is not 1..65535"),
    ("tcp://127.0.0.1:0", False, "port '0' is not 1..65535"),
    ("tcp://127.0.0.1:*", False, "port * (any free port) is for binding"),
    ("tcp://*:5555", False, "* (every interface) is for binding"),
    ("tcp://127.0.0.1", False, "a tcp endpoint is tcp://HOST:PORT"),
    ("tcp://:5555", False, "a tcp endpoint is tcp://HOST:PORT"),
    ("tcp://::1:5555", False, "an IPv6 address goes in [ ]"),
    ("tcp://", False, "no address"),
    ("udp://127.0.0.1:5555", False, "the scheme 'udp' is not one of tcp, ipc, inproc"),
    ("127.0.0.1:5555", False, "is not a ZeroMQ endpoint"),
    ("ipc://" + "/x" * 60, True, "an ipc path holds at most 107 bytes, this one 120"),
])
def test_an_endpoint_zeromq_would_take_otherwise_is_refused_in_one_line(endpoint, bind, message):
    with pytest.raises(ValueError) as refused:
        check_endpoint(endpoint, bind=bind)
    assert message in str(refused.value) and "\n" not in str(refused.value)


@pytest.mark.parametrize("daemon, options, expect", [
    ("encoder", ["--ingest", "tcp://127.0.0.1:1", "--publish", "tcp://127.0.0.1:70000"],
     "publish (from --publish): tcp://127.0.0.1:70000: port '70000' is not 1..65535"),
    ("encoder", ["--ingest", "tcp://127.0.0.1:99999", "--publish", "tcp://127.0.0.1:*"],
     "ingest (from --ingest): tcp://127.0.0.1:99999: port '99999' is not 1..65535"),
    ("receiver", ["--connect", "tcp://*:5555"], "connect (from --connect): tcp://*:5555: * (every interface)"),
    ("receiver", ["--connect", "tcp://127.0.0.1:1", "--publish", "tcp://127.0.0.1:123456"], "port '123456'"),
])
def test_the_daemons_and_check_config_refuse_a_port_libzmq_would_wrap(capsys, daemon, options, expect):
    one_error(capsys, daemon, *options, "--check-config", expect=expect)


def test_a_port_libzmq_would_wrap_is_refused_from_toml_and_the_environment(capsys, tmp_path, monkeypatch):
    config = tmp_path / "encoder.toml"
    config.write_text('ingest = ["tcp://127.0.0.1:1"]\npublish = "tcp://127.0.0.1:70000"\n')
    one_error(capsys, "encoder", "--config", config, "--check-config",
              expect=f"publish (from {config}): tcp://127.0.0.1:70000: port '70000'")
    monkeypatch.setenv("SURFPATCH_PUBLISH", "tcp://127.0.0.1:99999")
    one_error(capsys, "encoder", "--ingest", "tcp://127.0.0.1:1", "--check-config",
              expect="publish (from SURFPATCH_PUBLISH): tcp://127.0.0.1:99999: port '99999'")


def test_replay_and_simulate_refuse_a_port_libzmq_would_wrap(capsys, tmp_path):
    usage_error(capsys, "replay", "frame.png", "--endpoint", "tcp://127.0.0.1:99999",
                expect="tcp://127.0.0.1:99999: port '99999' is not 1..65535")
    usage_error(capsys, "simulate", "--publish", "tcp://127.0.0.1:70000",
                expect="tcp://127.0.0.1:70000: port '70000' is not 1..65535")


def test_a_good_configuration_is_still_valid(capsys):
    status, lines = run(capsys, "encoder", "--ingest", "tcp://[::1]:5555", "--publish", "tcp://*:5556",
                        "--check-config")
    assert status == 0 and lines == ["encoder configuration is valid: compact max error 1 mm, effort fast"]
