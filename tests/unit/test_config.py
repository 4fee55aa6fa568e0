"""The daemon's configuration: errors name the key path and the expected form; the
example configs validate; `kns check-config` exit codes; docs/config.md covers every key."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from kns_service.cli import main as kns_main
from kns_service.config import config_keys, load_config, parse_config_text
from kns_service.configschema import ConfigError

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ["loopback.toml", "loopback-multirotor.toml", "ardupilot-serial.toml", "px4-udp.toml"]

MINIMAL = """
[[input]]
name = "fc"
url = "udp:127.0.0.1:14550"
fc = true
"""


def _error(text: str) -> str:
    with pytest.raises(ConfigError) as exc:
        parse_config_text(text)
    return str(exc.value)


@pytest.mark.parametrize("name", EXAMPLES)
def test_example_configs_validate(name):
    cfg = load_config(ROOT / "config" / name)
    assert cfg.output_link == "fc"
    assert any("imu" in i.fused_kinds for i in cfg.inputs)


def test_loopback_config_has_the_emulator_contract_ports():
    cfg = load_config(ROOT / "config" / "loopback.toml")
    urls = {i.name: i.url for i in cfg.inputs}
    assert urls == {"fc": "udp:127.0.0.1:14550", "imu": "udp:127.0.0.1:14560",
                    "rvs": "udp:127.0.0.1:14561", "gnss": "udp:127.0.0.1:14562"}
    assert cfg.output.component_id == 191 and cfg.output.time_base == "fusion"


def test_minimal_config_defaults():
    cfg = parse_config_text(MINIMAL)
    i = cfg.input("fc")
    assert i.fused_kinds == ("imu", "gnss", "radar", "doppler", "attitude") and i.clock_domain == "fc"
    assert cfg.output.odometry_rate_hz == 50.0 and cfg.output.odometry_frame == "LOCAL_FRD"
    assert cfg.output.heartbeat_rate_hz == 1.0 and cfg.output.component_id == 191
    assert cfg.fusion.imu_rate_hz == 100.0
    assert cfg.toml_text == MINIMAL


@pytest.mark.parametrize("extra, key, expected", [
    ("[output]\nodometry_rat_hz = 5", "output.odometry_rat_hz", "unknown key; expected one of"),
    ("[outputs]\nlink = 'fc'", "outputs", "unknown key"),
    ("[output]\nodometry_rate_hz = 'fast'", "output.odometry_rate_hz", "a number in [0.0, 500.0] Hz"),
    ("[output]\nodometry_rate_hz = 900", "output.odometry_rate_hz", "in [0.0, 500.0] Hz, got 900"),
    ("[output]\ncomponent_id = 1.5", "output.component_id", "an integer in [1, 255]"),
    ("[output]\nodometry_frame = 'LOCAL_ENU'", "output.odometry_frame", "one of 'LOCAL_FRD', 'LOCAL_NED'"),
    ("[output]\nestimator_type = 'KALMAN'", "output.estimator_type", "one of 'UNKNOWN'"),
    ("[output]\nstatustext = 1", "output.statustext", "true or false"),
    ("[output]\norigin = [56.3, 44.0]", "output.origin", "a list of 3 values, got 2"),
    ("[output]\norigin = [95.0, 44.0, 100.0]", "output.origin", "lat_deg in [-90, 90]"),
    ("[output]\nlink = 'gps'", "output.link", "the name of an input (fc), got 'gps'"),
    ("[timing]\nreorder_window_s = -0.1", "timing.reorder_window_s", "in [0.0, 0.5] s"),
    ("[fusion.filter]\ncov_rate_hz = 0.5", "fusion.filter.cov_rate_hz", "in [1.0, 200.0] Hz"),
    ("[fusion.alignment]\nheading_source = 'magnet'", "fusion.alignment.heading_source", "one of"),
    ("[fusion.filter.drag]\nmu_per_s = [0.2]", "fusion.filter.drag.mu_per_s",
     "a list of 2 values, got 1"),
    ("[fusion.filter.drag]\nmu_per_s = [0.2, -1.0]", "fusion.filter.drag.mu_per_s[1]",
     "in [0.0, 5.0] 1/s"),
    ("[recorder]\nmax_files = 0", "recorder.max_files", "an integer in [1, 100000]"),
    ("[logging]\nlevel = 'LOUD'", "logging.level", "one of 'DEBUG'"),
])
def test_bad_values_name_the_key_and_the_expected_form(extra, key, expected):
    msg = _error(MINIMAL + extra)
    assert f"'{key}'" in msg and expected in msg, msg


@pytest.mark.parametrize("input_table, key, expected", [
    ('name = "fc"\nurl = "udp:127.0.0.1:14550"\nbogus = 1', "input[0].bogus", "unknown key"),
    ('name = "fc"', "input[0].url", "missing"),
    ('name = "fc"\nurl = "http://x"', "input[0].url", "SCHEME:HOST_OR_PATH:NUMBER"),
    ('name = "fc"\nurl = "udp:127.0.0.1:99999"', "input[0].url", "port in [0, 65535]"),
    ('name = "fc"\nurl = "udp:h:1"\nprotocol = "can"', "input[0].protocol", "one of 'mavlink'"),
    ('name = "g"\nurl = "udp:h:1"\nprotocol = "ubx"\nkinds = ["imu"]', "input[0].kinds",
     "protocol 'ubx' provides only gnss"),
    ('name = "fc"\nurl = "udp:h:1"\nkinds = ["imu", "lidar"]', "input[0].kinds[1]", "one of 'imu'"),
    ('name = "fc"\nurl = "udp:h:1"\nlatency_s.gnss = 9.0', "input[0].latency_s.gnss", "in [0.0, 5.0] s"),
    ('name = "fc"\nurl = "udp:h:1"\nmavlink.allowed_systems = [0]', "input[0].mavlink.allowed_systems[0]",
     "in [1, 255]"),
    ('name = "fc"\nurl = "udp:h:1"\nmavlink.require_signing = true', "input[0].mavlink",
     "require_signing = true needs signing_key_file"),
    ('name = "fc/x"\nurl = "udp:h:1"', "input[0].name", "without '/'"),
])
def test_bad_inputs_name_the_key(input_table, key, expected):
    msg = _error("[[input]]\n" + input_table + "\n")
    assert key in msg and expected in msg, msg


def test_cross_checks():
    two = MINIMAL + '[[input]]\nname = "fc"\nurl = "udp:127.0.0.1:1"\n'
    assert "'input[1].name': duplicate input name 'fc'" in _error(two)
    assert "at most one flight-controller link" in _error(
        MINIMAL + '[[input]]\nname = "b"\nurl = "udp:127.0.0.1:1"\nfc = true\n')
    assert "no input provides 'imu'" in _error(
        '[[input]]\nname = "g"\nurl = "udp:127.0.0.1:1"\nprotocol = "ubx"\n')
    assert "'input': expected at least one" in _error("input = []\n")
    assert "'input'" in _error("[output]\nlink = ''\n")
    assert "fc': the flight-controller link must use protocol 'mavlink'" in _error(
        '[[input]]\nname = "imu"\nurl = "udp:h:1"\nprotocol = "kns-frames"\nfc = true\n')
    assert "TOML syntax error" in _error("[[input]\n")


def test_check_config_exit_codes(tmp_path, capsys):
    good = tmp_path / "good.toml"
    good.write_text(MINIMAL)
    bad = tmp_path / "bad.toml"
    bad.write_text(MINIMAL + "[output]\nodometry_rate_hz = -1\n")
    assert kns_main(["check-config", str(good)]) == 0
    assert "valid" in capsys.readouterr().out
    assert kns_main(["check-config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "'output.odometry_rate_hz'" in err and "in [0.0, 500.0] Hz" in err
    assert kns_main(["check-config", str(tmp_path / "missing.toml")]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_check_config_console_script(tmp_path):
    kns = Path(sys.executable).with_name("kns")
    if not kns.exists():
        pytest.skip("console script not installed")
    bad = tmp_path / "bad.toml"
    bad.write_text("[[input]]\nname = 'fc'\nurl = 'udp:h:1'\nkinds = 'imu'\n")
    res = subprocess.run([str(kns), "check-config", str(bad)], capture_output=True, text=True)
    assert res.returncode == 2 and "input[0].kinds" in res.stderr


def test_docs_describe_every_key():
    # the daemon's own keys; [fusion] belongs to the fusion core and is regenerated with it
    text = (ROOT / "docs" / "config.md").read_text()
    missing = [key for key, *_ in config_keys() if f"`{key}`" not in text
               and not key.startswith("fusion.")]
    assert not missing, f"docs/config.md lacks {missing}"
