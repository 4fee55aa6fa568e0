"""The systemd unit: `systemd-analyze verify` passes where the tool exists (the ExecStart
binary is pointed at this checkout's console script, since /opt/kns is not installed here),
and the unit carries the directives the install notes promise."""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parents[2] / "systemd" / "kns.service"


def _directives() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in UNIT.read_text().splitlines():
        if "=" in line and not line.startswith("#"):
            k, _, v = line.partition("=")
            out.setdefault(k.strip(), []).append(v.strip())
    return out


def test_unit_has_the_promised_directives():
    d = _directives()
    assert d["Type"] == ["notify"] and d["Restart"] == ["on-failure"]
    assert d["WatchdogSec"] and d["User"] == ["kns"] and "dialout" in d["SupplementaryGroups"]
    for key in ("ProtectSystem", "NoNewPrivileges", "PrivateTmp", "ProtectHome"):
        assert key in d, key
    assert d["ProtectSystem"] == ["strict"]
    assert "NUMBA_CACHE_DIR=/var/cache/kns" in d["Environment"] and d["CacheDirectory"] == ["kns"]
    assert any("/etc/kns/kns.toml" in v for v in d["ExecStart"])
    assert d["StandardOutput"] == ["journal"]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify(tmp_path):
    kns = Path(sys.executable).with_name("kns")
    if not kns.exists():
        pytest.skip("kns console script not installed in this environment")
    unit = tmp_path / "kns.service"
    unit.write_text(UNIT.read_text().replace("/opt/kns/venv/bin/kns", str(kns)))
    res = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "kns.service" not in res.stderr, res.stderr            # no warnings about the unit
