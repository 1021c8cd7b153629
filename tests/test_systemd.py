"""The systemd units: they verify, and their exposure stays low."""

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from support import REPO

ANALYZE = shutil.which("systemd-analyze")
pytestmark = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze not installed (Debian package systemd)")
UNITS = ["surfpatch-encoder.service", "surfpatch-receiver.service"]


def _local_copy(tmp_path, name):
    """The unit as shipped, with ExecStart pointed at this checkout's console script
    (verify checks that the executable exists)."""
    script = Path(sys.executable).parent / "surfpatch"
    text = (REPO / "systemd" / name).read_text().replace("/usr/local/bin/surfpatch", str(script))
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
                 "LoadCredential="):
        assert line in text, line


def test_shipped_configs_are_valid(tmp_path):
    for daemon in ("encoder", "receiver"):
        result = subprocess.run([sys.executable, "-m", "surfpatch", daemon, "--config",
                                 str(REPO / "systemd" / f"{daemon}.toml"), "--check-config"],
                                capture_output=True, text=True)
        assert result.returncode == 0, result.stderr
