"""The daemon's configuration: one TOML file -> frozen, validated, typed objects.

Layout of the file (every key, its type, default, range and unit: ``docs/config.md``)::

    [[input]]     one table per link: url, protocol, the sample kinds it provides, its
                  clock domain and latencies; exactly one may be the flight controller
    [fusion]      kns_service.fusion.FusionConfig (filter, modes, alignment, terrain, ...)
    [timing]      clock alignment, reorder window, TIMESYNC
    [output]      MAVLink outputs to the autopilot
    [autopilot]   its profile (checks and defaults for [output]), the streams asked of it,
                  the origin (kns_service.autopilot)
    [health]      health log, systemd status and watchdog, source timeouts
    [recorder]    raw input/output recording for ``kns replay``
    [calibration] the calibration learnt in flight, kept across restarts (warm start)
    [logging]     log level and format

Everything is checked at load time: unknown keys, wrong types and out-of-range values
raise :class:`~kns_service.configschema.ConfigError` naming the key path (``input[1].url``)
and the expected form. The objects are frozen and handed down; nothing reads the file
again.
"""
from __future__ import annotations

import dataclasses
import math
import os
import socket
import types
import typing
from dataclasses import dataclass
from pathlib import Path

from drivers.transports import parse_host_port

from .autopilot import AutopilotConfig, apply_profile
from .configschema import (ConfigError, build, build_file, load_toml, merge_tables, param,
                           parse_toml, read_toml, shipped_names, shipped_or_path)
from .fusion import FusionConfig

PROTOCOLS = ("mavlink", "kns-frames", "ubx", "nmea")
KINDS = ("imu", "gnss", "radar", "doppler", "attitude")
PROTOCOL_KINDS = {
    "mavlink": KINDS,
    "kns-frames": ("imu", "radar", "doppler"),
    "ubx": ("gnss",),
    "nmea": ("gnss",),
}
URL_SCHEMES = ("udp", "udpout", "tcp", "serial")
ESTIMATOR_TYPES = ("UNKNOWN", "NAIVE", "VISION", "VIO", "GPS", "GPS_INS", "MOCAP", "LIDAR",
                   "AUTOPILOT")
NMEA_SENTENCES = ("GGA", "RMC", "VTG", "GST")


@dataclass(frozen=True)
class LatencyConfig:
    """Known, fixed latency of each kind of sample of one input: the time by which the
    measurement's validity precedes the time its timestamp maps to, in seconds of the
    fusion timeline (the vehicle's time). Latencies the filter estimates (GNSS velocity,
    RVS velocity) are left to it: do not configure them here as well."""

    imu: float = param(0.0, min=0.0, max=1.0, unit="s")
    gnss: float = param(0.0, min=0.0, max=5.0, unit="s")
    radar: float = param(0.0, min=0.0, max=5.0, unit="s")
    doppler: float = param(0.0, min=0.0, max=5.0, unit="s")
    attitude: float = param(0.0, min=0.0, max=5.0, unit="s")

    def of(self, kind: str) -> float:
        """Latency of ``kind`` (one of KINDS), s."""
        return getattr(self, kind)


def _is_hex_key(text: str) -> bool:
    return len(text) == 64 and all(c in "0123456789abcdefABCDEF" for c in text)


@dataclass(frozen=True)
class MavlinkInputConfig:
    """MAVLink link options (drivers.codecs.mavlink.MavlinkConfig)."""

    allowed_systems: tuple[int, ...] = param((), min=1, max=255,
                                             doc="accepted sender system ids; empty = any")
    allowed_components: tuple[int, ...] = param((), min=0, max=255,
                                                doc="accepted sender component ids; empty = any")
    signing_key_hex: str = param("", doc="MAVLink 2 signing key, 64 hex digits; empty = none "
                                         "(prefer signing_key_file)")
    signing_key_file: str = param("", doc="file holding the MAVLink 2 signing key (64 hex "
                                          "digits, or the 32 raw bytes); it must not be "
                                          "readable by group or others (chmod 600)")
    require_signing: bool = param(False, doc="reject unsigned frames (needs a signing key); "
                                             "our outputs on this link are signed with it")
    geoid_undulation_m: float = param(0.0, min=-150.0, max=150.0, unit="m",
                                      doc="ellipsoid minus MSL height for MSL-only GNSS heights")
    raw_imu_accel_mps2_per_lsb: float = param(9.80665e-3, min=1e-9, max=10.0, unit="m/s^2",
                                              doc="RAW_IMU accelerometer scale")
    raw_imu_gyro_radps_per_lsb: float = param(1e-3, min=1e-9, max=10.0, unit="rad/s",
                                              doc="RAW_IMU gyro scale")

    def __post_init__(self):
        key = self.signing_key_hex
        if key and not _is_hex_key(key):
            raise ValueError("signing_key_hex: expected 64 hex digits (32 bytes)")
        if key and self.signing_key_file:
            raise ValueError("signing_key_hex and signing_key_file: give one of them")
        if self.require_signing and not (key or self.signing_key_file):
            raise ValueError("require_signing = true needs signing_key_file (or signing_key_hex)")

    def signing_key(self) -> bytes | None:
        """The 32-byte signing key, or None. The key file is read here, and refused (a
        ValueError saying why) when it is missing, malformed, or readable by group or
        others."""
        if self.signing_key_hex:
            return bytes.fromhex(self.signing_key_hex)
        if not self.signing_key_file:
            return None
        p = Path(self.signing_key_file)
        try:
            mode = p.stat().st_mode
            raw = p.read_bytes()
        except OSError as exc:
            raise ValueError(f"signing_key_file: cannot read {p}: {exc.strerror}") from None
        if mode & 0o077:
            raise ValueError(f"signing_key_file: {p} is readable by group or others (mode "
                             f"{mode & 0o777:04o}); expected a file only its owner can read "
                             f"(chmod 600 {p})")
        text = raw.strip()
        if len(raw) == 32 and not _is_hex_key(text.decode("latin-1")):
            return raw
        if _is_hex_key(text.decode("latin-1")):
            return bytes.fromhex(text.decode())
        raise ValueError(f"signing_key_file: {p}: expected 64 hex digits or 32 raw bytes, "
                         f"got {len(raw)} bytes")


@dataclass(frozen=True)
class InputConfig:
    """One input link: a transport URL, a protocol, and what is taken from it."""

    name: str = param(doc="link name: prefix of its sample sources ('fc' -> 'fc/HIGHRES_IMU:0')")
    url: str = param(doc="udp:HOST:PORT (listen), udpout:HOST:PORT, tcp:HOST:PORT, "
                         "serial:PATH:BAUD")
    protocol: str = param("mavlink", choices=PROTOCOLS)
    kinds: tuple[str, ...] | None = param(None, choices=KINDS,
                                          doc="sample kinds fused from this input; default: "
                                              "all the protocol provides; [] = none (a link "
                                              "for outputs and TIMESYNC only)")
    fc: bool = param(False, doc="the flight-controller link (mavlink): outputs, HEARTBEAT, "
                                "TIMESYNC go here unless [output] link says otherwise")
    clock: str = param("", doc="clock domain of the device timestamps; inputs naming the "
                               "same domain share one clock model; empty = the input's name")
    timestamps: str = param("device", choices=("device", "receive"),
                            doc="device: the samples' own time tags; receive: the receive "
                                "time (for devices without a usable clock)")
    latency_s: LatencyConfig = param(default_factory=LatencyConfig)
    min_fix_type: int = param(3, min=0, max=6, doc="GNSS fixes below this fix type are rejected")
    nmea_sentences: tuple[str, ...] = param(NMEA_SENTENCES, choices=NMEA_SENTENCES,
                                            doc="NMEA sentences completing an epoch")
    mavlink: MavlinkInputConfig = param(default_factory=MavlinkInputConfig)
    peer: str = param("", doc="udp: (listening) only: HOST:PORT that replies and outputs go "
                              "to, pinned; empty = the sender of the latest valid frame from "
                              "the link's own system (datagrams from anyone else, or that "
                              "hold no valid frame, never move it)")

    @property
    def clock_domain(self) -> str:
        """The clock domain name (``clock`` or the input's name)."""
        return self.clock or self.name

    @property
    def fused_kinds(self) -> tuple[str, ...]:
        """The kinds taken from this input."""
        return PROTOCOL_KINDS[self.protocol] if self.kinds is None else self.kinds


@dataclass(frozen=True)
class TimingConfig:
    """Time alignment: device clocks onto the fusion timeline, reorder window, TIMESYNC.

    The fusion timeline is the primary IMU's device time. Every other clock domain is
    mapped through the daemon's monotonic clock by a model (offset and rate) estimated
    online from (device time, receive time) pairs: rate by exponentially weighted least
    squares, offset by the lower envelope of the receive delays."""

    kernel_rx_timestamps: bool = param(True, doc="stamp UDP datagrams with the kernel's receive "
                                                 "time (SO_TIMESTAMPNS) rather than when the "
                                                 "event loop reads them")
    output_stale_s: float = param(0.05, min=0.0, max=10.0, unit="s",
                                  doc="catching up: a chunk processed later than this after "
                                      "its arrival, with newer chunks waiting behind it, "
                                      "builds no outputs (they would be stale)")
    restart_sigma_s: float = param(0.1, min=0.0, max=10.0, unit="s",
                                   doc="timing uncertainty after a clock restart: the filter's "
                                       "position and velocity covariance grow by what this "
                                       "much time error does at the current motion")
    primary_imu: str = param("", doc="sample source of the IMU that drives the fusion "
                                     "timeline, e.g. 'fc/HIGHRES_IMU:0'; empty = the first "
                                     "IMU source heard")
    reorder_window_s: float = param(0.01, min=0.0, max=0.5, unit="s",
                                    doc="monotonic time samples are held to be put in "
                                        "valid-time order; the outputs are predicted over it")
    aiding_defer_s: float = param(0.025, min=0.0, max=1.0, unit="s",
                                  doc="an aiding sample may wait this long (monotonic) beyond "
                                      "the window for the next output instant, so that its "
                                      "update runs right after an output; 0 = never")
    late_drop_s: float = param(0.5, min=0.0, max=10.0, unit="s",
                               doc="a sample later than this (monotonic s) behind the fusion "
                                   "core is dropped; less late ones are fused at the core's time")
    late_fuse_max_s: float = param(0.5, min=0.0, max=2.5, unit="s",
                                   doc="an aiding sample behind the core is fused at its own "
                                       "time (the INS history holds 3 s) up to this late "
                                       "(fusion-timeline s; ArduPilot relays GPS_RAW_INT up to "
                                       "0.2 s after it stamped it), else dropped")
    max_pending: int = param(20000, min=100, max=1000000,
                             doc="samples held in the reorder window at most")
    clock_fit_tau_s: float = param(30.0, min=1.0, max=3600.0, unit="s",
                                   doc="forgetting time constant of the clock rate fit "
                                       "(monotonic s)")
    clock_envelope_rise_s_per_s: float = param(1e-4, min=0.0, max=0.01, unit="s/s",
                                               doc="how fast the delay envelope may rise")
    clock_jump_s: float = param(1.0, min=0.001, max=3600.0, unit="s",
                                doc="a device time going back by more than this, or advancing "
                                    "more than this beyond what its receive times explain "
                                    "(monotonic s), restarts the clock model; late arrival "
                                    "never does")
    timesync: bool = param(True, doc="exchange MAVLink TIMESYNC with the flight controller")
    timesync_period_s: float = param(1.0, min=0.05, max=60.0, unit="s")
    timesync_max_rtt_s: float = param(0.05, min=0.0001, max=5.0, unit="s",
                                      doc="replies with a longer round trip are not used")
    timesync_tolerance_s: float = param(0.02, min=0.0, max=10.0, unit="s",
                                        doc="a TIMESYNC offset further than this from the FC "
                                            "link's receive-time model is not used for it")


@dataclass(frozen=True)
class OutputConfig:
    """MAVLink outputs towards the autopilot (rates in Hz of the monotonic clock; 0 = off)."""

    link: str = param("", doc="name of the input link the outputs are sent on; empty = the "
                              "input with fc = true")
    system_id: int = param(1, min=1, max=255, doc="our MAVLink system id (the vehicle's)")
    component_id: int = param(191, min=1, max=255,
                              doc="our component id (191 = MAV_COMP_ID_ONBOARD_COMPUTER)")
    mavlink1: bool = param(False, doc="send MAVLink 1 frames (no ODOMETRY quality field)")
    time_base: str = param("monotonic", choices=("monotonic", "fusion"),
                           doc="clock of time_usec/time_boot_ms and of our TIMESYNC answers: "
                               "the daemon's monotonic clock, or the fusion timeline (the "
                               "primary IMU's device clock)")
    odometry_rate_hz: float = param(50.0, min=0.0, max=500.0, unit="Hz")
    odometry_frame: str = param("LOCAL_FRD", choices=("LOCAL_FRD", "LOCAL_NED"),
                                doc="frame_id; child frame is always BODY_FRD")
    frd_heading_deg: float = param(0.0, min=-360.0, max=360.0, unit="deg",
                                   doc="heading of the LOCAL_FRD frame's x axis")
    estimator_type: str = param("VIO", choices=ESTIMATOR_TYPES,
                                doc="MAV_ESTIMATOR_TYPE (PX4 takes only UNKNOWN, NAIVE, VISION, "
                                    "VIO, MOCAP)")
    origin: tuple[float, float, float] | None = param(
        None, doc="[lat_deg, lon_deg, h_m] of the local frame origin; default: the first "
                  "valid position")
    angular_rate_sigma_radps: float = param(0.005, min=0.0, max=1.0, unit="rad/s",
                                            doc="1-sigma of the reported body rates")
    global_position_rate_hz: float = param(10.0, min=0.0, max=100.0, unit="Hz")
    max_sigma_h_m: float = param(0.0, min=0.0, max=1e6, unit="m",
                                 doc="the position streams go quiet while the horizontal "
                                     "1-sigma exceeds this (ArduPilot ignores covariances); "
                                     "0 = no limit")
    max_age_s: float = param(2.0, min=0.01, max=60.0, unit="s",
                             doc="the position streams go quiet while the data behind the "
                                 "solution are older than this (the daemon lags behind "
                                 "their arrival: starved of CPU, or catching up; s of the "
                                 "fusion timeline)")
    age_tolerance_s: float = param(0.02, min=0.0, max=10.0, unit="s",
                                   doc="delay of an output behind its data (monotonic s) that "
                                       "a consumer compensates anyway (VISO_DELAY_MS): the "
                                       "covariance grows only for the age beyond it")
    age_accel_sigma_mps2: float = param(2.0, min=0.0, max=100.0, unit="m/s^2",
                                        doc="acceleration assumed unknown over a solution's "
                                            "age: its reported covariance grows by what the "
                                            "vehicle may have done since")
    gps_input_rate_hz: float = param(0.0, min=0.0, max=20.0, unit="Hz",
                                     doc="GPS_INPUT for ArduPilot GPS1_TYPE=14; 0 = off")
    gps_input_id: int = param(0, min=0, max=255)
    gps_input_satellites: int = param(10, min=0, max=254,
                                      doc="satellites_visible reported in GPS_INPUT")
    estimator_status_rate_hz: float = param(0.0, min=0.0, max=50.0, unit="Hz")
    heartbeat_rate_hz: float = param(1.0, min=0.1, max=10.0, unit="Hz")
    statustext: bool = param(True, doc="STATUSTEXT on mode changes and faults")
    geoid_undulation_m: float = param(0.0, min=-150.0, max=150.0, unit="m",
                                      doc="ellipsoid minus MSL height, for MSL altitudes")

    @property
    def origin_rad(self) -> tuple[float, float, float] | None:
        """The configured origin as (lat_rad, lon_rad, h_m), or None."""
        if self.origin is None:
            return None
        return (math.radians(self.origin[0]), math.radians(self.origin[1]), self.origin[2])


@dataclass(frozen=True)
class HealthConfig:
    """Health log, systemd notification and fault detection."""

    log_period_s: float = param(10.0, min=0.0, max=3600.0, unit="s",
                                doc="period of the health log line; 0 = off")
    status_period_s: float = param(2.0, min=0.1, max=600.0, unit="s",
                                   doc="period of the systemd STATUS= line")
    source_timeout_s: float = param(1.0, min=0.05, max=600.0, unit="s",
                                    doc="a source silent this long (monotonic) is reported lost")
    watchdog_stall_s: float = param(2.0, min=0.1, max=600.0, unit="s",
                                    doc="received input left unprocessed this long stops the "
                                        "systemd watchdog pings")


@dataclass(frozen=True)
class RecorderConfig:
    """Recording of every raw input chunk and every output (docs/recorder.md)."""

    enabled: bool = param(False)
    path: str = param("/var/lib/kns/recordings", doc="directory of the recording files")
    max_file_mb: float = param(64.0, min=0.01, max=4096.0, unit="MB",
                               doc="a file is closed and the next begun past this size")
    max_files: int = param(50, min=1, max=100000,
                           doc="files kept in the directory; the oldest are removed")
    outputs: bool = param(True, doc="record the output frames")
    solutions: bool = param(True, doc="record the solution behind every output (for replay checks)")
    flush_period_s: float = param(1.0, min=0.05, max=60.0, unit="s")


@dataclass(frozen=True)
class CalibrationConfig:
    """The calibration learnt in flight (biases, GNSS and RVS latencies, RVS misalignment
    and scale) kept in a file across restarts: a warm start (kns_service/calibration_store.py)."""

    path: str = param("", doc="calibration file (written atomically, checksummed); empty = off")
    save_period_s: float = param(60.0, min=0.1, max=86400.0, unit="s",
                                 doc="period of the saves while the filter has GNSS "
                                     "(monotonic); also saved at a clean shutdown")
    vehicle_id: str = param("", doc="names the vehicle: a file saved under another id is "
                                    "rejected (cold start)")


@dataclass(frozen=True)
class LoggingConfig:
    """Log output (stderr; the journal under systemd)."""

    level: str = param("INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    format: str = param("auto", choices=("auto", "plain", "timestamped"),
                        doc="auto: plain under journald (JOURNAL_STREAM set), else timestamped")


@dataclass(frozen=True)
class _ConfigFile:
    """The top-level tables of the file."""

    input: tuple[InputConfig, ...] = param(default_factory=tuple,
                                           doc="[[input]] tables, one per link (at least one)")
    fusion: FusionConfig = param(default_factory=FusionConfig)
    timing: TimingConfig = param(default_factory=TimingConfig)
    output: OutputConfig = param(default_factory=OutputConfig)
    autopilot: AutopilotConfig = param(default_factory=AutopilotConfig)
    health: HealthConfig = param(default_factory=HealthConfig)
    recorder: RecorderConfig = param(default_factory=RecorderConfig)
    calibration: CalibrationConfig = param(default_factory=CalibrationConfig)
    logging: LoggingConfig = param(default_factory=LoggingConfig)


@dataclass(frozen=True)
class DaemonConfig:
    """The whole validated configuration, plus the text it came from (for recordings)."""

    inputs: tuple[InputConfig, ...]
    fusion: FusionConfig = FusionConfig()
    timing: TimingConfig = TimingConfig()
    output: OutputConfig = OutputConfig()
    autopilot: AutopilotConfig = AutopilotConfig()
    health: HealthConfig = HealthConfig()
    recorder: RecorderConfig = RecorderConfig()
    calibration: CalibrationConfig = CalibrationConfig()
    logging: LoggingConfig = LoggingConfig()
    toml_text: str = dataclasses.field(default="", compare=False, repr=False)
    source: str = dataclasses.field(default="", compare=False)

    def input(self, name: str) -> InputConfig:
        """The input called ``name``."""
        for i in self.inputs:
            if i.name == name:
                return i
        raise KeyError(name)

    @property
    def output_link(self) -> str | None:
        """Name of the link the outputs go to, or None when there is none."""
        if self.output.link:
            return self.output.link
        return next((i.name for i in self.inputs if i.fc), None)


def split_url(url: str) -> tuple[str, str, int]:
    """(scheme, host or device path, port or baud) of an input URL (checked by the load)."""
    scheme, _, rest = url.partition(":")
    where, _, number = rest.rpartition(":")
    return scheme, (where if scheme == "serial" else where.strip("[]")), int(number)


def url_problem(url: str) -> str | None:
    """What is wrong with a link URL (``udp:HOST:PORT``, ``udpout:HOST:PORT``,
    ``tcp:HOST:PORT``, ``serial:PATH:BAUD``), or None."""
    scheme, _, rest = url.partition(":")
    where, _, number = rest.rpartition(":")
    if scheme not in URL_SCHEMES or not where or not number.isdigit():
        return (f"expected SCHEME:HOST_OR_PATH:NUMBER with scheme one of {', '.join(URL_SCHEMES)}, "
                f"got {url!r}")
    if scheme != "serial" and not 0 <= int(number) <= 65535:
        return f"port in [0, 65535], got {number}"
    return None


def _cross_check(f: _ConfigFile) -> None:
    """Relations between keys that no single declaration can express."""
    if not f.input:
        raise ConfigError("config key 'input': expected at least one [[input]] table (a link: "
                          "name, url, protocol), got none")
    names: set[str] = set()
    devices: dict[str, int] = {}
    fc = []
    for k, i in enumerate(f.input):
        base = f"input[{k}]"
        if not i.name or "/" in i.name or i.name != i.name.strip():
            raise ConfigError(f"config key '{base}.name': expected a non-empty name without "
                              f"'/' or surrounding blanks, got {i.name!r}")
        if i.name in names:
            raise ConfigError(f"config key '{base}.name': duplicate input name {i.name!r}")
        names.add(i.name)
        problem = url_problem(i.url)
        if problem:
            raise ConfigError(f"config key '{base}.url': {problem}")
        scheme, where, _ = split_url(i.url)
        if scheme == "serial":
            device = os.path.normpath(where)
            if device in devices:
                raise ConfigError(f"config key '{base}.url': serial device {where} is already "
                                  f"used by input[{devices[device]}]; one device, one input")
            devices[device] = k
        if i.peer:
            if not i.url.startswith("udp:"):
                raise ConfigError(f"config key '{base}.peer': only a listening udp: input has a "
                                  f"reply peer to pin, got url {i.url!r}")
            try:
                parse_host_port(i.peer)
            except ValueError:
                raise ConfigError(f"config key '{base}.peer': expected HOST:PORT, got "
                                  f"{i.peer!r}") from None
        bad = [x for x in i.fused_kinds if x not in PROTOCOL_KINDS[i.protocol]]
        if bad:
            raise ConfigError(f"config key '{base}.kinds': protocol {i.protocol!r} provides only "
                              f"{', '.join(PROTOCOL_KINDS[i.protocol])}, got {bad[0]!r}")
        if len(set(i.fused_kinds)) != len(i.fused_kinds):
            raise ConfigError(f"config key '{base}.kinds': duplicate kind in {list(i.kinds)}")
        if i.protocol == "mavlink" and i.mavlink.signing_key_file:
            try:
                i.mavlink.signing_key()          # checked at start: the daemon refuses to run
            except ValueError as exc:
                key, _, why = str(exc).partition(": ")
                raise ConfigError(f"config key '{base}.mavlink.{key}': {why}") from None
        if i.fc:
            if i.protocol != "mavlink":
                raise ConfigError(f"config key '{base}.fc': the flight-controller link must use "
                                  f"protocol 'mavlink', got {i.protocol!r}")
            fc.append(i.name)
    if len(fc) > 1:
        raise ConfigError(f"config key 'input[*].fc': at most one flight-controller link, got "
                          f"{', '.join(fc)}")
    if not any("imu" in i.fused_kinds for i in f.input):
        raise ConfigError("config key 'input': no input provides 'imu' (the INS needs one)")
    out = f.output
    if out.link:
        match = [i for i in f.input if i.name == out.link]
        if not match:
            raise ConfigError(f"config key 'output.link': expected the name of an input "
                              f"({', '.join(sorted(names))}), got {out.link!r}")
        if match[0].protocol != "mavlink":
            raise ConfigError(f"config key 'output.link': input {out.link!r} is not a mavlink link")
    link = out.link or (fc[0] if fc else None)
    if (f.autopilot.profile == "ardupilot" and out.gps_input_rate_hz > 0 and link
            and "gnss" in next(i for i in f.input if i.name == link).fused_kinds):
        raise ConfigError(f"config key 'output.gps_input_rate_hz': with GPS1_TYPE=14 the "
                          f"autopilot's GPS_RAW_INT is KNS's own GPS_INPUT, fused again by input "
                          f"{link!r}: set gps_input_rate_hz = 0, or that input's kinds without "
                          f"'gnss' (KNS then needs its own receiver)")
    if out.origin is not None:
        lat, lon, _ = out.origin
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            raise ConfigError(f"config key 'output.origin': expected [lat_deg in [-90, 90], "
                              f"lon_deg in [-180, 180], h_m], got {list(out.origin)}")


def imu_profile_names() -> list[str]:
    """Names of the shipped IMU profiles (config/imu_profiles/*.toml)."""
    return shipped_names("imu_profiles")


def with_imu_profile(fusion: dict, key: str = "fusion.imu_profile") -> dict:
    """A FusionConfig table (``[fusion]``) with the IMU profile its ``imu_profile`` key
    names (a shipped name or a TOML file of FusionConfig keys) merged under it: the
    table's own keys override the profile's. ``key`` names that key in errors."""
    if "imu_profile" not in fusion:
        return fusion
    fusion = dict(fusion)
    name = fusion.pop("imu_profile")
    if not isinstance(name, str):
        raise ConfigError(f"config key '{key}': expected a profile name "
                          f"({', '.join(imu_profile_names())}) or a TOML file, got {name!r}")
    try:
        path = shipped_or_path(name, "imu_profiles", "IMU profile")
        profile = load_toml(path)
        build_file(FusionConfig, path, profile)        # its own faults, naming the profile
    except ConfigError as exc:
        raise ConfigError(f"config key '{key}': {exc}") from None
    return merge_tables(profile, fusion)


def parse_config(data: dict, *, text: str = "", source: str = "") -> DaemonConfig:
    """DaemonConfig from a parsed TOML table; ConfigError naming the key on any fault."""
    if not isinstance(data, dict):
        raise ConfigError("config: expected a TOML table")
    if isinstance(data.get("fusion"), dict):
        data = {**data, "fusion": with_imu_profile(data["fusion"])}
    f = build(_ConfigFile, data)
    _cross_check(f)
    explicit = set(data.get("output", {}))
    output = apply_profile(f.autopilot, f.output, explicit)
    return DaemonConfig(inputs=f.input, fusion=f.fusion, timing=f.timing, output=output,
                        autopilot=f.autopilot, health=f.health, recorder=f.recorder,
                        calibration=f.calibration,
                        logging=f.logging,
                        toml_text=text, source=source)


def parse_config_text(text: str, source: str = "<text>") -> DaemonConfig:
    """DaemonConfig from TOML text; every ConfigError starts with ``source``."""
    return _parse_named(parse_toml(text, source), text, source)


def load_config(name_or_path) -> DaemonConfig:
    """DaemonConfig from a TOML file or a shipped example's name (``loopback``);
    ConfigError naming the file once, and the key, on any fault. The file is read once:
    the text kept for recordings is the text parsed."""
    path = shipped_or_path(name_or_path, "", "daemon configuration")
    text, data = read_toml(path)
    return _parse_named(data, text, str(path))


def _parse_named(data: dict, text: str, source: str) -> DaemonConfig:
    try:
        return parse_config(data, text=text, source=source)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def check_links(cfg: DaemonConfig) -> list[str]:
    """What ``kns run`` would meet opening the inputs, checked without opening them: a
    host that does not resolve, or two inputs listening on one UDP address, is a
    ConfigError; a serial device missing now is a warning (returned: the daemon starts
    and opens it when it appears)."""
    warnings: list[str] = []
    listening: list[tuple[int, int, str, int]] = []      # (input, family, address, port)
    for k, i in enumerate(cfg.inputs):
        key = f"{cfg.source + ': ' if cfg.source else ''}config key 'input[{k}].url'"
        scheme, where, number = split_url(i.url)
        if scheme == "serial":
            if not os.path.exists(where):
                warnings.append(f"{key}: serial device {where} does not exist (yet); the daemon "
                                f"will open it when it appears")
            continue
        try:
            infos = socket.getaddrinfo(where, number, type=socket.SOCK_DGRAM if "udp" in scheme
                                       else socket.SOCK_STREAM)
        except (socket.gaierror, UnicodeError) as exc:
            why = exc.strerror if isinstance(exc, socket.gaierror) else str(exc)
            raise ConfigError(f"{key}: host {where!r} does not resolve ({why}); expected a host "
                              f"name or IP address") from None
        if scheme != "udp" or number == 0:              # port 0: the kernel picks a free one
            continue
        for family, *_, address in infos:
            for other, fam, addr, port in listening:
                if (other != k and fam == family and port == number
                        and (addr == address[0] or {addr, address[0]} & {"0.0.0.0", "::"})):
                    raise ConfigError(f"{key}: {i.url} takes the address input[{other}] "
                                      f"({cfg.inputs[other].url}) listens on; two inputs "
                                      f"cannot listen on one address")
            listening.append((k, family, address[0], number))
    return warnings


# --- reference documentation -------------------------------------------------------------
def _type_name(tp) -> str:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _type_name(args[0]) + " or none"
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"list of {_type_name(args[0])}"
        return "list [" + ", ".join(_type_name(a) for a in args) + "]"
    return {float: "float", int: "integer", bool: "bool", str: "string"}.get(tp, str(tp))


def config_keys(cls=_ConfigFile, prefix: str = ""):
    """Yield (key path, type, default, range, unit, doc) of every leaf key under ``cls``."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        tp = hints[f.name]
        key = f"{prefix}{f.name}"
        inner = tp
        if typing.get_origin(tp) is tuple and typing.get_args(tp)[-1] is Ellipsis:
            inner = typing.get_args(tp)[0]
        if dataclasses.is_dataclass(inner):
            sub = f"{key}[]." if inner is not tp else f"{key}."
            yield from config_keys(inner, sub)
            if inner is FusionConfig:            # read by with_imu_profile, not a field
                yield (f"{sub}imu_profile", "string or none", None,
                       " / ".join(imu_profile_names()) + " or a TOML file", "",
                       "IMU profile: its [fusion] keys, under the ones this table writes")
            continue
        meta = f.metadata
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = "(required)"
        lo, hi = meta.get("min"), meta.get("max")
        if meta.get("choices"):
            rng = " / ".join(str(c) for c in meta["choices"])
        elif lo is not None or hi is not None:
            rng = f"[{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]"
        else:
            rng = ""
        yield key, _type_name(tp), default, rng, meta.get("unit", ""), meta.get("doc", "")


def config_reference_markdown() -> str:
    """A markdown table of every key (the reference part of docs/config.md)."""
    def show(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return f'"{v}"' if v != "(required)" else v
        if isinstance(v, tuple):
            return "[" + ", ".join(show(x) for x in v) + "]"
        if v is None:
            return "none"
        return repr(v)
    rows = ["| key | type | default | range / choices | unit | meaning |",
            "|---|---|---|---|---|---|"]
    for key, tp, default, rng, unit, doc in config_keys():
        rows.append(f"| `{key}` | {tp} | {show(default)} | {rng} | {unit} | {doc} |")
    return "\n".join(rows) + "\n"
