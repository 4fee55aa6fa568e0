"""A real install: GIVEN the wheel built from this source tree (a copy of it, so nothing is
written into the tree) and installed non-editable into a fresh virtual environment (its
dependencies from the package index, as `pip install .` on a vehicle gets them), WHEN
`kns` runs from an empty temporary folder, THEN `--version`, a 4-run Monte Carlo bench,
the replay of a real DataFlash log with the default IMU profile found by name, and
`kns demo --scenario multirotor` (its daemon configuration chosen by the scenario) each
exit 0 with their outputs written. Nothing can come from the source tree: the shipped
scenarios, profiles and configurations must be in the wheel.

One environment per session (about 45 s to build and install, then 70 s of commands);
the module runs on one xdist worker, in the group of the other `kns demo` test, because
the demo listens on the fixed loopback ports of config/loopback*.toml.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
LOG_344 = ROOT.parent / "shared" / "data" / "logs" / "arducopter-3.4.4-log0036.bin"
PACKAGES = ("kns_service", "drivers", "sim_link")
NOT_SOURCE = (".git", ".venv", "build", "dist", "*.egg-info", "__pycache__", "out",
              ".pytest_cache", ".hypothesis")

pytestmark = pytest.mark.xdist_group("loopback-demo-ports")


@pytest.fixture(scope="session")
def wheel(tmp_path_factory) -> Path:
    """The wheel of a copy of the source tree."""
    work = tmp_path_factory.mktemp("wheel")
    src = work / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(*NOT_SOURCE))
    run = subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps",
                          "--wheel-dir", str(work), str(src)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    (found,) = work.glob("kns-*.whl")
    return found


@pytest.fixture(scope="session")
def kns(wheel, tmp_path_factory):
    """Runs the installed `kns` from an empty folder: ``kns(*args) -> CompletedProcess``."""
    venv = tmp_path_factory.mktemp("venv")
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    install = subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet",
                              str(wheel)], capture_output=True, text=True, timeout=600)
    assert install.returncode == 0, install.stdout[-2000:] + install.stderr[-2000:]
    here = tmp_path_factory.mktemp("elsewhere")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}

    def run(*args, timeout=600):
        return subprocess.run([str(venv / "bin" / "kns"), *map(str, args)], cwd=here, env=env,
                              capture_output=True, text=True, timeout=timeout)
    run.cwd = here
    return run


def _ok(res):
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return res


def test_the_wheel_holds_every_module_and_every_shipped_file(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    want = {p.relative_to(ROOT).as_posix() for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")
            if "__pycache__" not in p.parts}
    want |= {"kns_config/" + p.relative_to(ROOT / "config").as_posix()
             for p in (ROOT / "config").rglob("*.toml")}
    assert want - names == set()
    metadata = zipfile.ZipFile(wheel).read(
        next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    assert "License-Expression: MIT" in metadata


def test_version(kns):
    from importlib.metadata import version
    assert _ok(kns("--version")).stdout.strip() == f"kns {version('kns')}"


def test_montecarlo_finds_its_scenario(kns):
    # one worker process: the other xdist worker meanwhile runs daemon tests that need a core
    # of their own (and 4 runs in one batch take 40 s instead of 60 s in two)
    _ok(kns("montecarlo", "--scenario", "paper-gnss", "--runs", "4", "--workers", "1", "--out", "mc",
            "--quiet"))
    table = json.loads((kns.cwd / "mc" / "table.json").read_text())
    assert table["scenario"] == "paper-gnss" and table["runs"] == 4


@pytest.mark.skipif(not LOG_344.exists(), reason=f"shared log {LOG_344} not present")
def test_replay_finds_the_default_imu_profile(kns):
    res = _ok(kns("replay", LOG_344, "--out", "log0036", "--no-plots"))
    summary = json.loads((kns.cwd / "log0036" / "summary.json").read_text())
    assert summary["reached_end"] and summary["config"]["file"] == "consumer-mems", res.stdout


def test_demo_multirotor_finds_its_configuration(kns, demo_ports_free):
    res = _ok(kns("demo", "--scenario", "multirotor", "--out", "demo", timeout=300))
    assert "loopback-multirotor.toml" in res.stdout
    report = json.loads((kns.cwd / "demo" / "report.json").read_text())
    assert report["completed"] and report["received"].get("ODOMETRY")
