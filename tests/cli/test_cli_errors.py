"""Bad input to `kns`: GIVEN each case of cli_cases.CASES (real files in a folder of its
own), WHEN the installed `kns` entry point runs it, THEN it exits 2 with exactly one line
on stderr that names the thing at fault, no traceback anywhere, and that line is the one
docs/cli_errors.md shows. Beside the table: a missing serial device is a warning (exit 0),
a closed pipe ends quietly, `--version`, and a recording cut after its header replays."""
from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

from cli_cases import CASES, DOCS, LOGS, Kns, entry_point, run_case, table_row
from kns_service.config import RecorderConfig, parse_config_text
from kns_service.recorder import Recorder

FC = '[[input]]\nname = "fc"\nurl = "udp:127.0.0.1:{port}"\nfc = true\n'


@pytest.fixture(scope="module")
def kns():
    runner = Kns()
    yield runner
    runner.close()


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_is_one_line_naming_it(case, kns, tmp_path):
    if case.shared and not LOGS.exists():
        pytest.skip(f"shared logs {LOGS} not present")
    res = run_case(case, tmp_path, kns)
    lines = res.stderr.splitlines()
    assert res.returncode == 2, res.stdout[-2000:] + res.stderr[-2000:]
    assert len(lines) == 1, res.stderr
    assert "Traceback" not in res.stdout + res.stderr
    line = lines[0]
    assert re.match(r"kns( [a-z-]+)?: ", line), line
    for thing in case.names:
        assert thing in line, line
    assert table_row(case, line) in DOCS.read_text(), \
        f"docs/cli_errors.md lacks this row (tests/cli/cli_cases.py --write):\n{table_row(case, line)}"


def test_the_console_script_answers_as_the_table_says(tmp_path):
    """The installed `kns` script in a process of its own, for a few of the cases."""
    for case in (c for c in CASES if c.id in ("zero-runs", "config-file-not-utf-8", "empty-log")):
        for name, content in case.files.items():
            (tmp_path / name).write_bytes(content)
        res = subprocess.run(entry_point() + list(case.argv), cwd=tmp_path, capture_output=True,
                             text=True, timeout=120)
        assert res.returncode == 2 and table_row(case, res.stderr.strip()) in DOCS.read_text(), res


def _kns(*args, cwd, **kw):
    return subprocess.run(entry_point() + list(args), cwd=cwd, capture_output=True, text=True,
                          timeout=120, **kw)


def test_a_missing_serial_device_is_a_warning(tmp_path):
    cfg = tmp_path / "kns.toml"
    cfg.write_text(FC.format(port=14550) + '[[input]]\nname = "gps"\n'
                   f'url = "serial:{tmp_path}/ttyNONE:115200"\nprotocol = "ubx"\n')
    res = _kns("check-config", "kns.toml", cwd=tmp_path)
    assert res.returncode == 0 and "kns.toml: valid" in res.stdout
    (warning,) = res.stderr.splitlines()
    assert warning.startswith("kns check-config: warning: kns.toml: config key 'input[1].url'")
    assert f"{tmp_path}/ttyNONE does not exist" in warning


def test_a_closed_pipe_ends_quietly(tmp_path):
    """The reader is gone before kns writes: no BrokenPipeError, nothing on stderr, exit
    141 as for SIGPIPE; and `kns check-config FILE | head -1` shows its first line."""
    proc = subprocess.Popen(entry_point() + ["check-config", "loopback"], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()                          # long before kns has imported numpy
    assert proc.stderr.read() == b"" and proc.wait(120) == 141
    piped = subprocess.run(["/bin/bash", "-c", " ".join(entry_point())
                            + " check-config loopback | head -1"],
                           cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert piped.stdout.strip().endswith("loopback.toml: valid") and piped.stderr == ""


def test_version():
    from importlib.metadata import version
    res = subprocess.run(entry_point() + ["--version"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and res.stdout.strip() == f"kns {version('kns')}"


def test_the_daemon_config_takes_an_imu_profile_by_name():
    from kns_service.logreplay import load_fusion_config
    base = FC.format(port=14550) + '[fusion]\nimu_profile = "tactical"\n'
    tactical = load_fusion_config("tactical")
    cfg = parse_config_text(base).fusion
    assert cfg == tactical                                       # the whole profile
    over = parse_config_text(base + 'imu_rate_hz = 50.0\n[fusion.filter.model]\n'
                                    'arw_rad_per_sqrt_s = 1e-4\n').fusion
    assert over.imu_rate_hz == 50.0 and tactical.imu_rate_hz == 200.0     # explicit keys win
    assert over.filter.model.arw_rad_per_sqrt_s == 1e-4
    assert over.filter.model.vrw_mps_per_sqrt_s == tactical.filter.model.vrw_mps_per_sqrt_s
    assert over.alignment == tactical.alignment                  # the rest from the profile


def test_a_recording_cut_after_its_header_replays_what_it_holds(tmp_path):
    rec = Recorder(RecorderConfig(enabled=True, path=str(tmp_path / "rec")), ["fc"],
                   config_text=FC.format(port=0), wall_clock=lambda: 1.7e9)
    rec.open()
    for k in range(50):
        rec.input("fc", float(k), b"\xfd" * 40)
    rec.close()
    raw = rec.path.read_bytes()
    cut = tmp_path / "cut.knsrec"
    cut.write_bytes(raw[:len(raw) * 2 // 3])
    res = _kns("replay", "cut.knsrec", "--out", "out", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "cut off: replayed up to its last whole record" in res.stdout
    assert Path(tmp_path / "out" / "summary.json").exists()
