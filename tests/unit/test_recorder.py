"""Recorder: exact round trip of records and solutions, resynchronisation over corrupt
bytes, a cut-off tail, rotation with pruning, and session files in order."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from kns_service.config import RecorderConfig
from kns_service.fusion import NavSolution
from kns_service.recorder import (MAGIC, ReadStats, Recorder, RecordType, pack_solution, read_file,
                                  read_session, session_files, session_header, unpack_solution)


def _sol(t=1.5):
    return NavSolution(t_s=t, mode="rvs", valid=True, lat_rad=0.98 + 1e-12, lon_rad=-0.7,
                       h_m=123.456789, v_n_mps=(1.0, -2.0, 3.0e-17), q_nb=(1.0, 0.0, -0.0, 0.0),
                       euler_rad=(0.1, 0.2, 0.3), omega_b_radps=(1e-9, 2e-9, 3e-9),
                       cov_pos_ned_m2=np.full((3, 3), np.nan), cov_vel_ned_m2ps2=np.eye(3) / 3,
                       cov_att_rad2=np.diag([1e-7, 2e-7, 3e-7]), reset_counter=7, quality=55,
                       tau_gnss_s=1.0999999999999999, test_ratios=(0.25, 1.5, 1.5, 1e-3))


def _rec(tmp_path, **kw):
    cfg = RecorderConfig(enabled=True, path=str(tmp_path), **kw)
    r = Recorder(cfg, ["fc", "imu"], config_text="[[input]]\n", wall_clock=lambda: 1.7e9)
    r.open()
    return r


def test_solution_image_is_exact():
    s = _sol()
    back = unpack_solution(pack_solution(s), list(NavSolution.__dataclass_fields__))
    for name in NavSolution.__dataclass_fields__:
        a, b = getattr(s, name), getattr(back, name)
        if isinstance(a, np.ndarray):
            assert np.array_equal(a, b, equal_nan=True)
        else:
            assert a == b and type(a) is type(b), name


def test_round_trip_and_header(tmp_path):
    r = _rec(tmp_path)
    r.input("fc", 10.25, b"\xfd\x01abc")
    r.input("imu", 10.5, b"\xa5\x5a")
    r.output("fc", 10.6, b"out")
    r.solution(10.6, _sol())
    r.event(10.7, "mode", "KNS gnss->rvs")
    r.close()
    header = session_header(r.path)
    assert header["links"] == ["fc", "imu"] and header["config_toml"] == "[[input]]\n"
    recs = list(read_file(r.path))
    assert [x.type for x in recs] == [RecordType.SESSION, RecordType.INPUT, RecordType.INPUT,
                                      RecordType.OUTPUT, RecordType.SOLUTION, RecordType.EVENT]
    assert (recs[1].link, recs[1].t_s, recs[1].payload) == ("fc", 10.25, b"\xfd\x01abc")
    assert recs[2].link == "imu" and json.loads(recs[5].payload)["text"] == "KNS gnss->rvs"


def test_corrupt_bytes_are_skipped_and_counted(tmp_path):
    r = _rec(tmp_path)
    for k in range(20):
        r.input("fc", float(k), bytes([k]) * 30)
    r.close()
    raw = bytearray(r.path.read_bytes())
    raw[-300:-270] = b"\xff" * 30                         # smash two of the input records
    raw += b"\x02\x00\x00"                                # and a cut-off tail
    bad = tmp_path / "bad.knsrec"
    bad.write_bytes(bytes(raw))
    stats = ReadStats()
    recs = [x for x in read_file(bad, stats) if x.type is RecordType.INPUT]
    assert stats.corrupt >= 1 and stats.truncated and 15 <= len(recs) < 20
    assert all(x.payload == bytes([int(x.t_s)]) * 30 for x in recs)   # the others intact


def test_rotation_prunes_and_sessions_read_in_order(tmp_path):
    r = _rec(tmp_path, max_file_mb=0.01, max_files=3)
    for k in range(2000):
        r.input("fc", float(k), b"x" * 40)
    r.close()
    files = sorted(tmp_path.glob("*.knsrec"))
    assert len(files) == 3 and r.part >= 5
    assert all(f.stat().st_size < 0.011 * (1 << 20) + 200 for f in files)
    assert session_files(files[0]) == files and session_files(tmp_path) == files
    t = [x.t_s for x in read_session(files[0]) if x.type is RecordType.INPUT]
    assert t == sorted(t) and t[-1] == 1999.0
    assert session_header(files[1])["part"] == session_header(files[0])["part"] + 1


def test_not_a_recording(tmp_path):
    p = tmp_path / "x.knsrec"
    p.write_bytes(b"nope" + MAGIC)
    with pytest.raises(ValueError, match="bad magic"):
        list(read_file(p))


_FULL_DISK = r"""
import os, resource, signal, sys
from pathlib import Path
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)          # EFBIG instead of the signal
from kns_service.config import RecorderConfig
from kns_service.recorder import Recorder
r = Recorder(RecorderConfig(enabled=True, path=sys.argv[1], max_file_mb=64.0), ["fc"],
             wall_clock=lambda: 1.7e9)
r.open()
fds = len(os.listdir("/proc/self/fd"))
resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, resource.RLIM_INFINITY))
for k in range(20_000):                                  # 2.4 MB: far over the limit
    r.input("fc", k * 0.01, bytes(100))
    if r.write_errors:
        break
r.input("fc", 999.0, bytes(100))                         # after the error: ignored
r.close()
print(r.write_errors, fds - len(os.listdir("/proc/self/fd")), r.records)
"""


def test_write_error_stops_recording_and_releases_the_file(tmp_path):
    """A file that cannot grow (the disk full; here RLIMIT_FSIZE in a child process):
    the recorder counts the error, stops, and closes its file descriptor itself (not
    left to the garbage collector, which warns of an unclosed file)."""
    run = subprocess.run([sys.executable, "-W", "always::ResourceWarning", "-c", _FULL_DISK,
                          str(tmp_path)], check=True, capture_output=True, text=True, timeout=60)
    assert "ResourceWarning" not in run.stderr, run.stderr
    errors, fds_released, records = map(int, run.stdout.split())
    assert errors == 1 and fds_released == 1
    assert 0 < records < 20_000
