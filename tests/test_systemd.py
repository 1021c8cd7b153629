"""The systemd units: they verify, and their exposure stays low."""

import os
import re
import shutil
import signal
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from support import REPO, tear_down

ANALYZE = shutil.which("systemd-analyze")
pytestmark = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze not installed (Debian package systemd)")
UNITS = ["surfpatch-encoder.service", "surfpatch-receiver.service"]


def _local_copy(tmp_path, name):
    """The unit as shipped, with ExecStart pointed at this checkout's console script
    (verify checks that the executable exists)."""
    script = Path(sys.executable).parent / "surfpatch"
    text = (REPO / "systemd" / name).read_text().replace("/opt/surfpatch/bin/surfpatch", str(script))
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize("name", UNITS)
def test_unit_verifies(tmp_path, name):
    result = subprocess.run([ANALYZE, "verify", str(_local_copy(tmp_path, name))], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "Unknown" not in result.stderr and "warning" not in result.stderr.lower(), result.stderr


@pytest.mark.parametrize("name", UNITS)
def test_exposure_is_1_0_or_lower(tmp_path, name):
    """Issue 6's bar: 1.0 or lower (the units reach 0.9, and must not slip back)."""
    result = subprocess.run([ANALYZE, "security", "--offline=true", str(_local_copy(tmp_path, name))],
                            capture_output=True, text=True)
    score = float(re.search(r"Overall exposure level for \S+: (\d+\.\d+)", result.stdout).group(1))
    assert score <= 1.0, result.stdout[-2000:]


@pytest.mark.parametrize("name", UNITS)
def test_unit_essentials(name):
    text = (REPO / "systemd" / name).read_text()
    for line in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "StartLimitIntervalSec=0", "DynamicUser=yes",
                 "ProtectSystem=strict", "StateDirectory=", "NoNewPrivileges=yes",
                 "RestrictAddressFamilies=AF_UNIX AF_INET AF_INET6", "SystemCallFilter=@system-service",
                 "--config /etc/surfpatch/", "MemoryMax=", "IPAddressDeny=any", "IPAddressAllow=localhost",
                 "ExecStartPre=/opt/surfpatch/bin/surfpatch warm-up", "CacheDirectory="):
        assert line in text, line


@pytest.mark.parametrize("daemon", ["encoder", "receiver"])
def test_curve_drop_ins_hand_the_secret_over_as_a_credential(daemon, tmp_path):
    text = (REPO / "systemd" / f"surfpatch-{daemon}.service.d" / "curve.conf").read_text()
    credential = re.search(r"^LoadCredential=([\w.]+):/etc/surfpatch/keys/\1$", text, re.M)
    assert credential and f"SURFPATCH_CURVE_SECRET=credential:{credential.group(1)}" in text
    # The same settings through the environment layer resolve to what the daemon reads.
    from surfpatch.daemon import config as cfg
    environ = dict(line.split("=", 2)[1:] for line in text.splitlines() if line.startswith("Environment="))
    table = cfg.ENCODER_SETTINGS if daemon == "encoder" else cfg.RECEIVER_SETTINGS
    settings = cfg.resolve(table, {}, environ=environ)
    assert settings["curve-secret"] == f"credential:{credential.group(1)}"


def test_shipped_configs_are_valid_as_the_units_start_them(tmp_path):
    """The units' ExecStart arguments with the shipped TOML: --check-config checks what
    the daemon checks at start."""
    import shlex
    for daemon in ("encoder", "receiver"):
        text = (REPO / "systemd" / f"surfpatch-{daemon}.service").read_text()
        arguments = shlex.split(re.search(r"^ExecStart=\S+ (.*)$", text, re.M).group(1))
        arguments[arguments.index("--config") + 1] = str(REPO / "systemd" / f"{daemon}.toml")
        result = subprocess.run([sys.executable, "-m", "surfpatch", *arguments, "--check-config"],
                                capture_output=True, text=True)
        assert result.returncode == 0, result.stderr
        assert arguments[0] == daemon


@pytest.mark.parametrize("daemon", ["encoder", "receiver"])
def test_shipped_configs_are_valid_on_their_own(daemon):
    """0.6's receiver.toml failed --check-config by itself: its `save` needed the
    unit's --out.  A file an operator copies must stand alone."""
    result = subprocess.run([sys.executable, "-m", "surfpatch", daemon, "--config",
                             str(REPO / "systemd" / f"{daemon}.toml"), "--check-config"], capture_output=True, text=True)
    assert result.returncode == 0 and result.stderr.strip() == f"{daemon} configuration is valid" + (
        ": compact max error 1 mm, effort fast" if daemon == "encoder" else ""), result.stderr


# ------------------------------------------------------------------ running under the units' restrictions

_SANDBOX = r'''
set -e
mount --make-rprivate /
for m in $(awk '{print $5}' /proc/self/mountinfo | sort -u); do
  case $m in /proc*|/sys*|/dev*) ;; *) mount -o remount,bind,ro "$m" 2>/dev/null || true ;; esac
done
for d in $SANDBOX_WRITABLE; do mount --bind "$d" "$d"; mount -o remount,bind,rw "$d"; done
exec setpriv --no-new-privs --inh-caps=-all --ambient-caps=-all --bounding-set=-all \
  sh -c 'umask 0077; exec "$@"' sandbox "$@"
'''


def _sandbox_works():
    if os.geteuid() != 0 or not (shutil.which("unshare") and shutil.which("setpriv")):
        return False
    probe = subprocess.run(["unshare", "--mount", "--fork", "--", "sh", "-c", _SANDBOX, "sandbox", "true"],
                           capture_output=True, env={**os.environ, "SANDBOX_WRITABLE": ""})
    return probe.returncode == 0


@pytest.mark.skipif(not _sandbox_works(), reason="needs root, unshare and setpriv (util-linux) to build the sandbox")
def test_the_daemons_run_under_the_units_restrictions(tmp_path):
    """No systemd here to start the units, so the test builds what they impose that
    matters to the daemons: every file system read-only but the state and cache
    folders (ProtectSystem=strict, StateDirectory=, CacheDirectory=), no new
    privileges and not one capability (NoNewPrivileges=, CapabilityBoundingSet=),
    UMask=0077.  (DynamicUser= it cannot: this machine's Python lives under /root; a
    root without capabilities cannot write, mount or override permissions either.)
    A reliable, CURVE-secured stream runs through it and every frame arrives; the
    spool's files are private."""
    import zmq

    from surfpatch.daemon.process import DaemonProcess
    from surfpatch.daemon.security import generate_keys

    from support import frame_parts, wait_delivered

    for name in ("encoder-state", "encoder-cache", "receiver-state", "receiver-cache", "keys"):
        (tmp_path / name).mkdir()
    generate_keys(tmp_path / "keys" / "server", "encoder")
    generate_keys(tmp_path / "keys" / "clients", "rx1")
    writable = " ".join(str(tmp_path / n) for n in ("encoder-state", "encoder-cache", "receiver-state",
                                                    "receiver-cache"))
    prefix = ["unshare", "--mount", "--fork", "--kill-child", "--", "sh", "-c", _SANDBOX, "sandbox"]

    def stop(daemon):
        """SIGTERM to the daemon itself (unshare ignores it while it waits), then its summary."""
        pid = daemon.process.pid
        child = int(open(f"/proc/{pid}/task/{pid}/children").read().split()[0])
        os.kill(child, signal.SIGTERM)
        return daemon.stop()

    def env(daemon):
        # numba's cache in the unit's CacheDirectory (the unit's NUMBA_CACHE_DIR).
        return {**os.environ, "SANDBOX_WRITABLE": writable, "NUMBA_CACHE_DIR": str(tmp_path / f"{daemon}-cache"),
                "HOME": str(tmp_path / f"{daemon}-state")}

    # ExecStartPre: warm-up fills each unit's cache, read-only everywhere else.
    for daemon in ("encoder", "receiver"):
        warm = subprocess.run([*prefix, sys.executable, "-m", "surfpatch", "warm-up"], capture_output=True, text=True,
                              env=env(daemon), timeout=600)
        assert warm.returncode == 0 and "warm-up: every kernel compiled or loaded in" in warm.stderr, warm.stderr
        assert list((tmp_path / f"{daemon}-cache").rglob("*.nbi")), f"no numba index in {daemon}-cache"
    context = zmq.Context()
    scanner = context.socket(zmq.PUSH)
    scanner.setsockopt(zmq.LINGER, 0)
    scanner_endpoint = f"tcp://127.0.0.1:{scanner.bind_to_random_port('tcp://127.0.0.1')}"
    keys = tmp_path / "keys"
    encoder = DaemonProcess(["encoder", "--ingest", scanner_endpoint, "--ingest-mode", "pull", "--publish",
                       "tcp://127.0.0.1:*", "--workers", "1", "--delivery", "reliable", "--allow-unauthenticated",
                       "--spool", str(tmp_path / "encoder-state" / "spool"),
                       "--curve-secret", str(keys / "server/encoder.key_secret"),
                       "--curve-clients", str(keys / "clients")], tmp_path / "encoder.log", prefix, env("encoder"))
    receiver = None
    try:
        endpoint = encoder.wait_for("ready", 120)["publish"]
        receiver = DaemonProcess(["receiver", "--connect", endpoint, "--delivery", "reliable", "--name", "rx1",
                            "--out", str(tmp_path / "receiver-state"),
                            "--curve-secret", str(keys / "clients/rx1.key_secret"),
                            "--curve-server-key", str(keys / "server/encoder.key")],
                           tmp_path / "receiver.log", prefix, env("receiver"))
        receiver.wait_for("ready", 120)
        for seq in range(30):
            scanner.send_multipart(frame_parts(seq))
        lines = wait_delivered(tmp_path / "receiver-state", 30, 60)
        assert [line["seq"] for line in lines] == list(range(30))
        spooled = list((tmp_path / "encoder-state" / "spool").iterdir())
        assert spooled and all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in spooled if p.is_file())
        assert stop(encoder)["records_out"] == 30 and encoder.process.returncode == 0
        assert stop(receiver)["records"] == 30 and receiver.process.returncode == 0
    finally:
        tear_down((encoder, receiver), [scanner], context)


@pytest.mark.parametrize("name", UNITS)
def test_the_units_allow_enough_file_descriptors_for_many_peers(name):
    """systemd's default LimitNOFILE=1024 fell to about 1,000 idle connections."""
    import re
    text = (REPO / "systemd" / name).read_text()
    assert int(re.search(r"^LimitNOFILE=(\d+)$", text, re.M).group(1)) >= 16384
