"""ArduCopter SITL in the loop (issue 17): the real autopilot, its EKF3 and MAVLink stack,
beside the real daemon (``kns run``), in a private network namespace.

    python -m sim_link.sitl --out DIR [--variant odometry|gps_input|ekf3-alone|all] [--short]

re-executes itself under ``unshare --net`` (loopback brought up) unless it already runs in
a namespace of its own (``/proc/self/net/dev`` lists only ``lo``), so the fixed ports below
meet nothing else on the machine. One flight:

1. ``arducopter`` (``../shared/sitl`` or ``$KNS_SITL_DIR``) in a temporary working dir
   (its ``eeprom.bin`` and ``logs/`` are deleted afterwards) with ``--defaults
   copter.parm,kns.parm -w --serial1 udpclient:127.0.0.1:14550``; ``kns.parm`` holds the
   variant's parameters (:data:`COMMON_PARAMS`, :data:`VARIANT_PARAMS`).
2. ``kns run --config config/ardupilot-sitl.toml`` (``ardupilot-sitl-gps-input.toml`` for
   the GPS_INPUT variant), its log and stats file in DIR.
3. A pymavlink ground station on tcp:127.0.0.1:5760: every parameter of ``kns.parm`` read
   back (PARAM_REQUEST_READ: a renamed one is an error), the streams it records asked
   (SIM_STATE truth, EKF3's GLOBAL_POSITION_INT, ...; KNS's GLOBAL_POSITION_INT and
   ODOMETRY from component 191 are forwarded by ArduPilot), then: wait for the autopilot's
   readiness, GUIDED, arm, take off to 30 m, a 200 m box at 8 m/s
   (SET_POSITION_TARGET_LOCAL_NED), SITL's GNSS off (``SIM_GPS1_ENABLE = 0``, SIM_GPS2 for
   the GPS_INPUT variant) for 60 s from the first corner, LAND at the start, and on the
   ground after the disarm the GNSS off again for 60 s (the drift while landed).
   ``--short``: take off to 10 m, one 60 m leg at 6 m/s, land (nominal: no outage).
4. DIR/``series.json`` (everything recorded, monotonic times), DIR/``result.json`` (the
   figures: :func:`analyse`), DIR/``gcs.tlog``; ``python -m sim_link.sitl --analyse DIR``
   recomputes ``result.json`` from ``series.json``.

The GPS_INPUT variant (``GPS1_TYPE = 14``): KNS is the autopilot's GPS, so it cannot take
GNSS from the autopilot; its own receiver is SITL's second simulated GPS (UBX on SITL's
SERIAL4), passed through to SERIAL2 (``SERIAL_PASS1 = 4``, ``SERIAL_PASS2 = 2``,
``SERIAL_PASSTIMO = -1``) and sent by SITL to KNS's UBX input on udp:127.0.0.1:14551.

Errors are against SITL's truth (SIM_STATE ``lat_int``/``lon_int``, ``alt``), each
estimate paired with the truth at its own valid time: KNS's GLOBAL_POSITION_INT carries the
daemon's monotonic time (``output.time_base = "monotonic"``, the clock of this process
too), EKF3's is taken at its arrival, as the truth is.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
NETNS_ENV = "KNS_SITL_NETNS"
GCS_URL = "tcp:127.0.0.1:5760"
KNS_FC_PORT = 14550
KNS_UBX_PORT = 14551
KNS_COMPONENT = 191

COPTER_MODES = {0: "STABILIZE", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
                9: "LAND", 16: "POSHOLD", 17: "BRAKE", 20: "GUIDED_NOGPS"}
GUIDED, LAND = 4, 9


def sitl_dir() -> Path:
    """Where ``arducopter`` and ``copter.parm`` are: ``$KNS_SITL_DIR`` or ../shared/sitl."""
    return Path(os.environ.get("KNS_SITL_DIR", ROOT.parent / "shared" / "sitl"))


# --- the private network namespace ---------------------------------------------------------
def in_private_netns() -> bool:
    """True when this process's network namespace has no interface but loopback (a fresh
    ``unshare --net``): /proc/self/net/dev is per namespace, unlike /sys/class/net."""
    try:
        lines = Path("/proc/self/net/dev").read_text().splitlines()[2:]
    except OSError:
        return False
    return [ln.split(":", 1)[0].strip() for ln in lines] == ["lo"]


def netns_problem() -> str | None:
    """Why SITL cannot run here (no binary, no ``unshare --net``), or None."""
    exe = sitl_dir() / "arducopter"
    if not os.access(exe, os.X_OK):
        return f"no ArduCopter SITL binary at {exe}"
    if in_private_netns():
        return None
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "unshare or ip (util-linux, iproute2) not installed"
    try:
        r = subprocess.run(["unshare", "--net", "true"], capture_output=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"unshare --net failed: {exc}"
    if r.returncode != 0:
        return f"unshare --net not permitted here: {r.stderr.decode(errors='replace').strip()}"
    return None


def reexec_in_netns(argv: list[str]) -> None:
    """Replace this process by itself inside a new network namespace with loopback up;
    returns only when already inside one (then makes sure loopback is up)."""
    if in_private_netns():
        subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
        return
    if os.environ.get(NETNS_ENV):
        raise SystemExit("sim_link.sitl: still not in a private network namespace after unshare")
    os.environ[NETNS_ENV] = "1"
    cmd = ["unshare", "--net", "--", sys.executable, "-m", "sim_link.sitl", *argv]
    os.execvp(cmd[0], cmd)


# --- parameters ------------------------------------------------------------------------------
COMMON_PARAMS: dict[str, float] = {
    "SCHED_LOOP_RATE": 400,      # HIGHRES_IMU up to 250 Hz (the README)
    "SERIAL1_PROTOCOL": 2,       # MAVLink 2 to KNS
    "SERIAL1_BAUD": 921,         # as on hardware (docs/autopilots.md); ArduPilot's TIMESYNC
                                 # answer subtracts (bytes waiting) x 10 bits / baud from its
                                 # receive time: at the default 57600 that put it 0.1-0.9 s off
    "LOG_BACKEND_TYPE": 0,       # no dataflash log: starting it at arming stalled SITL 0.7 s
    "WPNAV_SPEED": 800,          # the box at 8 m/s (GUIDED position targets fly at it)
    "FS_GCS_ENABLE": 0,
    "LOG_DISARMED": 0,
}
VARIANT_PARAMS: dict[str, dict[str, float]] = {
    # (a) EKF3 alone on SITL's GPS; KNS runs beside it (its own solution measured too) but
    # ArduPilot does not take its ODOMETRY (VISO_TYPE 0)
    "ekf3-alone": {"VISO_TYPE": 0, "EK3_SRC1_POSXY": 3, "EK3_SRC1_VELXY": 3,
                   "EK3_SRC1_POSZ": 1, "EK3_SRC1_VELZ": 3, "EK3_SRC1_YAW": 1},
    # (b) EKF3 on KNS's ODOMETRY (docs/autopilots.md section 3)
    "odometry": {"VISO_TYPE": 1, "VISO_POS_M_NSE": 0.5, "VISO_VEL_M_NSE": 0.3,
                 "VISO_DELAY_MS": 10, "EK3_SRC1_POSXY": 6, "EK3_SRC1_VELXY": 6,
                 "EK3_SRC1_POSZ": 1, "EK3_SRC1_VELZ": 6, "EK3_SRC1_YAW": 1},
    # (d) KNS's GPS_INPUT as the autopilot's GPS; KNS's own receiver is SITL's GPS2 (UBX),
    # passed through SERIAL4 -> SERIAL2 -> udp 14551
    "gps_input": {"VISO_TYPE": 0, "GPS1_TYPE": 14, "GPS2_TYPE": 0, "GPS_AUTO_SWITCH": 0,
                  "EK3_SRC1_POSXY": 3, "EK3_SRC1_VELXY": 3, "EK3_SRC1_POSZ": 1,
                  "EK3_SRC1_VELZ": 3, "EK3_SRC1_YAW": 1,
                  "SIM_GPS2_ENABLE": 1, "SERIAL2_PROTOCOL": -1, "SERIAL4_PROTOCOL": -1,
                  "SERIAL_PASS1": 4, "SERIAL_PASS2": 2, "SERIAL_PASSTIMO": -1,
                  # KNS's HDOP is its horizontal sigma in metres (1.7 m with GNSS, the
                  # consumer-mems profile): above the default 1.4 ArduPilot will not arm
                  "GPS_HDOP_GOOD": 250,
                  # KNS's GPS_INPUT is predicted to its send time: no receiver lag for EKF3
                  # to undo (the default took it 0.2 s old: 1.35 m RMS at 8 m/s)
                  "GPS1_DELAY_MS": 10},
}
VARIANT_CONFIG = {"ekf3-alone": "ardupilot-sitl.toml", "odometry": "ardupilot-sitl.toml",
                  "gps_input": "ardupilot-sitl-gps-input.toml"}
OUTAGE_PARAM = {"ekf3-alone": "SIM_GPS1_ENABLE", "odometry": "SIM_GPS1_ENABLE",
                "gps_input": "SIM_GPS2_ENABLE"}


@dataclass
class Plan:
    """What is flown."""

    alt_m: float = 30.0
    side_m: float = 200.0
    speed_mps: float = 8.0
    legs: int = 4                 # 4: the box; 1: one leg out (then land there)
    outage_s: float = 60.0        # from the first corner; 0: none
    landed_outage_s: float = 60.0
    ready_timeout_s: float = 150.0

    @classmethod
    def short(cls) -> "Plan":
        return cls(alt_m=10.0, side_m=60.0, speed_mps=6.0, legs=1, outage_s=0.0,
                   landed_outage_s=0.0, ready_timeout_s=90.0)


# --- processes -----------------------------------------------------------------------------
class Sitl:
    """``arducopter`` in a temporary working directory."""

    def __init__(self, out: Path, params: dict[str, float], extra_args: list[str]) -> None:
        self.out = out
        self.params = params
        self.extra_args = extra_args
        self.workdir = Path(tempfile.mkdtemp(prefix="kns-sitl-"))
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        d = sitl_dir()
        parm = self.workdir / "kns.parm"
        parm.write_text("".join(f"{k} {v:g}\n" for k, v in self.params.items()))
        shutil.copy(parm, self.out / "kns.parm")
        self._log = open(self.out / "arducopter.log", "wb")
        cmd = [str(d / "arducopter"), "--model", "quad", "--speedup", "1", "-I0",
               "--defaults", f"{d / 'copter.parm'},{parm}", "-w",
               "--serial1", f"udpclient:127.0.0.1:{KNS_FC_PORT}", *self.extra_args]
        (self.out / "arducopter.cmd").write_text(" ".join(cmd) + "\n")
        self.proc = subprocess.Popen(cmd, cwd=self.workdir, stdout=self._log,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if self.proc is not None:
            self._log.close()
        shutil.rmtree(self.workdir, ignore_errors=True)


class Daemon:
    """``kns run --config FILE --stats FILE`` as a subprocess logging to DIR/kns.log, with
    its CPU time sampled (psutil)."""

    def __init__(self, out: Path, config: Path) -> None:
        self.out = out
        self.config = config
        self.proc: subprocess.Popen | None = None
        self.stats_path = out / "kns-stats.json"
        self.log_path = out / "kns.log"

    def start(self) -> None:
        env = {k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"}
        env.setdefault("OPENBLAS_NUM_THREADS", "1")
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen([sys.executable, "-m", "kns_service.cli", "run", "--config",
                                      str(self.config), "--stats", str(self.stats_path)],
                                     stdout=self._log, stderr=subprocess.STDOUT, env=env,
                                     stdin=subprocess.DEVNULL)

    def cpu_s(self) -> float | None:
        import psutil
        try:
            t = psutil.Process(self.proc.pid).cpu_times()
        except (psutil.Error, AttributeError):
            return None
        return t.user + t.system

    def stop(self) -> int | None:
        p = self.proc
        if p is None:
            return None
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        self._log.close()
        return p.returncode

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def stats(self) -> dict:
        try:
            return json.loads(self.stats_path.read_text())
        except (OSError, ValueError):
            return {}


# --- the ground station ----------------------------------------------------------------------
class FlightError(RuntimeError):
    """A step of the flight did not happen in time."""


@dataclass
class Series:
    """Everything the ground station recorded (monotonic s of this process)."""

    truth: list = field(default_factory=list)        # t, lat_e7, lon_e7, alt_m, roll, pitch, yaw (rad)
    ekf_gpi: list = field(default_factory=list)      # t, time_boot_ms, lat_e7, lon_e7, alt_mm, vn, ve, vd (cm/s)
    kns_gpi: list = field(default_factory=list)      # t, time_boot_ms, lat_e7, lon_e7, alt_mm, vn, ve, vd
    kns_odom: list = field(default_factory=list)     # t, time_usec, x, y, z, quality, reset_counter
    ekf_local: list = field(default_factory=list)    # t, x, y, z
    ekf_status: list = field(default_factory=list)   # t, flags, vel, pos_h, pos_v, compass
    gps_raw: list = field(default_factory=list)      # t, fix_type, sats, lat_e7, lon_e7
    modes: list = field(default_factory=list)        # t, custom_mode, armed
    landed: list = field(default_factory=list)       # t, landed_state
    statustext: list = field(default_factory=list)   # t, component, severity, text
    origin: list = field(default_factory=list)       # t, lat_e7, lon_e7, alt_mm
    home: list = field(default_factory=list)         # t, lat_e7, lon_e7, alt_mm
    events: dict = field(default_factory=dict)       # name -> t
    corners: list = field(default_factory=list)      # t, index, target x, y, EKF x, y, true N, E
    params: dict = field(default_factory=dict)       # name -> value read back
    cpu: list = field(default_factory=list)          # t, daemon cpu s, load average (1 min)
    system_time: list = field(default_factory=list)  # t, time_boot_ms of SITL


class Gcs:
    """A pymavlink ground station: a reader thread records, the caller commands."""

    def __init__(self, series: Series, tlog: Path | None) -> None:
        self.s = series
        self.tlog = tlog
        self.conn = None
        self._lock = threading.Lock()
        self._acks: list = []
        self._params: list = []
        self._stop = threading.Event()
        self.heartbeat = None
        self.local = None
        self.landed_state = 0
        self.ekf_flags = 0
        self.fix_type = 0
        self.ext_nav = False

    def connect(self, timeout_s: float = 30.0) -> None:
        from pymavlink import mavutil
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.conn = mavutil.mavlink_connection(GCS_URL, source_system=255,
                                                       source_component=190, retries=1)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise FlightError("SITL's MAVLink port tcp:127.0.0.1:5760 never opened")
                time.sleep(0.5)
        if self.tlog is not None:
            self.conn.setup_logfile(str(self.tlog), mode="wb")
        self._thread = threading.Thread(target=self._reader, daemon=True)
        self._thread.start()
        self.wait(lambda: self.heartbeat is not None, 30.0, "no autopilot HEARTBEAT")

    def close(self) -> None:
        self._stop.set()
        if self.conn is not None:
            self._thread.join(2.0)
            self.conn.close()

    def _reader(self) -> None:
        s = self.s
        while not self._stop.is_set():
            try:
                m = self.conn.recv_match(blocking=True, timeout=0.2)
            except Exception:                  # noqa: BLE001 -- a torn connection at the end
                if self._stop.is_set():
                    return
                time.sleep(0.05)
                continue
            if m is None:
                continue
            t = time.monotonic()
            typ = m.get_type()
            comp = m.get_srcComponent()
            if m.get_srcSystem() != 1:
                continue
            if typ == "SIM_STATE":
                s.truth.append((t, m.lat_int, m.lon_int, m.alt, m.roll, m.pitch, m.yaw))
            elif typ == "GLOBAL_POSITION_INT":
                row = (t, m.time_boot_ms, m.lat, m.lon, m.alt, m.vx, m.vy, m.vz)
                (s.kns_gpi if comp == KNS_COMPONENT else s.ekf_gpi).append(row)
            elif typ == "ODOMETRY" and comp == KNS_COMPONENT:
                s.kns_odom.append((t, m.time_usec, m.x, m.y, m.z, m.quality, m.reset_counter))
            elif typ == "STATUSTEXT":
                text = m.text if isinstance(m.text, str) else m.text.decode(errors="replace")
                s.statustext.append((t, comp, m.severity, text.rstrip("\x00")))
                if "external nav" in text:
                    self.ext_nav = True
            elif comp != 1:
                continue
            elif typ == "HEARTBEAT":
                if m.type == 6 or m.autopilot == 8:          # a GCS or no autopilot
                    continue
                armed = bool(m.base_mode & 128)
                if self.heartbeat is None or (m.custom_mode, armed) != (self.heartbeat.custom_mode,
                                                                       bool(self.heartbeat.base_mode & 128)):
                    s.modes.append((t, m.custom_mode, armed))
                self.heartbeat = m
            elif typ == "LOCAL_POSITION_NED":
                self.local = (m.x, m.y, m.z)
                s.ekf_local.append((t, m.x, m.y, m.z))
            elif typ == "EKF_STATUS_REPORT":
                self.ekf_flags = m.flags
                s.ekf_status.append((t, m.flags, m.velocity_variance, m.pos_horiz_variance,
                                     m.pos_vert_variance, m.compass_variance))
            elif typ == "GPS_RAW_INT":
                self.fix_type = m.fix_type
                s.gps_raw.append((t, m.fix_type, m.satellites_visible, m.lat, m.lon))
            elif typ == "SYSTEM_TIME":
                s.system_time.append((t, m.time_boot_ms))
            elif typ == "EXTENDED_SYS_STATE":
                if m.landed_state != self.landed_state:
                    s.landed.append((t, m.landed_state))
                self.landed_state = m.landed_state
            elif typ == "GPS_GLOBAL_ORIGIN":
                s.origin.append((t, m.latitude, m.longitude, m.altitude))
            elif typ == "HOME_POSITION":
                s.home.append((t, m.latitude, m.longitude, m.altitude))
            elif typ == "COMMAND_ACK":
                with self._lock:
                    self._acks.append(m)
            elif typ == "PARAM_VALUE":
                with self._lock:
                    self._params.append(m)

    # --- helpers ---------------------------------------------------------------------------
    @staticmethod
    def wait(cond, timeout_s: float, what: str, period_s: float = 0.1) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > deadline:
                raise FlightError(f"{what} (after {timeout_s:.0f} s)")
            time.sleep(period_s)

    def command(self, cmd: int, *p: float, retries: int = 3, timeout_s: float = 1.5) -> int | None:
        """COMMAND_LONG to the autopilot; its result (None: no answer)."""
        p = list(p) + [0.0] * (7 - len(p))
        for attempt in range(retries + 1):
            with self._lock:
                self._acks = [a for a in self._acks if a.command != cmd]
            self.conn.mav.command_long_send(1, 1, cmd, attempt, *p)
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                with self._lock:
                    ack = next((a for a in self._acks if a.command == cmd), None)
                if ack is not None:
                    return ack.result
                time.sleep(0.02)
        return None

    def param(self, name: str, value: float | None = None, retries: int = 4) -> float | None:
        """Read (or set, then read back) a parameter; None when the autopilot has no such
        name (ArduPilot does not answer unknown names)."""
        from pymavlink import mavutil
        for _ in range(retries):
            with self._lock:
                self._params.clear()
            if value is None:
                self.conn.mav.param_request_read_send(1, 1, name.encode(), -1)
            else:
                self.conn.mav.param_set_send(1, 1, name.encode(), float(value),
                                             mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
            deadline = time.monotonic() + 1.5
            while time.monotonic() < deadline:
                with self._lock:
                    pv = next((q for q in self._params if q.param_id == name), None)
                if pv is not None:
                    self.s.params[name] = pv.param_value
                    return pv.param_value
                time.sleep(0.02)
        return None

    def set_interval(self, msg_id: int, hz: float) -> int | None:
        return self.command(511, msg_id, 1e6 / hz)

    def set_mode(self, mode: int) -> None:
        for _ in range(5):
            self.command(176, 1, mode)
            try:
                self.wait(lambda: self.heartbeat.custom_mode == mode, 3.0, "mode")
                return
            except FlightError:
                pass
        raise FlightError(f"the autopilot would not enter mode {COPTER_MODES.get(mode, mode)}")

    @property
    def mode(self) -> int:
        return self.heartbeat.custom_mode

    @property
    def armed(self) -> bool:
        return bool(self.heartbeat.base_mode & 128)

    def goto_local(self, x: float, y: float, z: float) -> None:
        self.conn.mav.set_position_target_local_ned_send(
            0, 1, 1, 1, 0b0000110111111000, x, y, z, 0, 0, 0, 0, 0, 0, 0, 0)

    def event(self, name: str) -> float:
        t = time.monotonic()
        self.s.events[name] = t
        return t

    def true_ne(self, t0_latlon) -> tuple[float, float] | None:
        if not self.s.truth:
            return None
        _, lat, lon = self.s.truth[-1][:3]
        return ne_m(lat, lon, *t0_latlon)


def ne_m(lat_e7, lon_e7, lat0_e7, lon0_e7) -> tuple[float, float]:
    """North, east (m) of a point from another, both in 1e-7 deg (flat earth: < 1 km)."""
    r = 6378137.0
    lat0 = math.radians(lat0_e7 * 1e-7)
    return (math.radians((lat_e7 - lat0_e7) * 1e-7) * r,
            math.radians((lon_e7 - lon0_e7) * 1e-7) * r * math.cos(lat0))


# --- one flight ----------------------------------------------------------------------------
RECORDED_STREAMS = {  # message id -> Hz on the ground station's link
    108: 25.0,    # SIM_STATE (truth)
    33: 10.0,     # GLOBAL_POSITION_INT (EKF3)
    32: 10.0,     # LOCAL_POSITION_NED
    193: 2.0,     # EKF_STATUS_REPORT
    24: 2.0,      # GPS_RAW_INT
    245: 2.0,     # EXTENDED_SYS_STATE
    2: 2.0,       # SYSTEM_TIME (SITL's own clock against ours: its real-time factor)
}


def fly(variant: str, out: Path, plan: Plan) -> dict:
    """One flight of ``variant``; writes DIR/series.json and returns what analyse needs."""
    from kns_service.configschema import shipped_dir
    out.mkdir(parents=True, exist_ok=True)
    params = {**COMMON_PARAMS, **VARIANT_PARAMS[variant]}
    if plan.speed_mps != 8.0:
        params["WPNAV_SPEED"] = plan.speed_mps * 100
    extra = (["--serial2", f"udpclient:127.0.0.1:{KNS_UBX_PORT}"] if variant == "gps_input" else [])
    series = Series()
    # the shipped config as flown, plus a recording of every input for sim_link.sitl_replay
    config = out / "kns.toml"
    config.write_text((shipped_dir() / VARIANT_CONFIG[variant]).read_text()
                      + f'\n[recorder]\nenabled = true\npath = "{out / "rec"}"\n'
                      + 'outputs = false\n')
    daemon = Daemon(out, config)
    sitl = Sitl(out, params, extra)
    gcs = Gcs(series, out / "gcs.tlog")
    error = None
    t_start = time.monotonic()
    try:
        daemon.start()
        time.sleep(1.0)             # its FC port listening before SITL's first datagram
        sitl.start()
        gcs.connect()
        series.events["connected"] = time.monotonic()
        for name, value in params.items():
            got = gcs.param(name)
            if got is None:
                raise FlightError(f"the autopilot has no parameter {name}")
            if abs(got - value) > 1e-3 * max(1.0, abs(value)):
                raise FlightError(f"parameter {name} is {got:g}, not {value:g}")
        gcs.param(OUTAGE_PARAM[variant])
        gcs.param("SIM_GPS1_LAG_MS")       # the GNSS lag KNS's config compensates (recorded)
        for msg_id, hz in RECORDED_STREAMS.items():
            gcs.set_interval(msg_id, hz)
        _cpu_sampler(daemon, series, gcs)
        _fly_plan(gcs, plan, variant)
    except FlightError as exc:
        error = str(exc)
    finally:
        series.events["end"] = time.monotonic()
        time.sleep(0.5)
        gcs.close()
        rc = daemon.stop()
        sitl.stop()
    record = {"variant": variant, "plan": vars(plan), "params": params, "error": error,
              "wall_s": time.monotonic() - t_start, "daemon_rc": rc,
              "series": {k: v for k, v in vars(series).items()}}
    (out / "series.json").write_text(json.dumps(record))
    return record


def _cpu_sampler(daemon: Daemon, series: Series, gcs: Gcs) -> None:
    def run():
        while not gcs._stop.is_set():
            c = daemon.cpu_s()
            if c is not None:
                series.cpu.append((time.monotonic(), c, os.getloadavg()[0]))
            time.sleep(2.0)
    threading.Thread(target=run, daemon=True).start()


def _fly_plan(gcs: Gcs, plan: Plan, variant: str) -> None:
    s = gcs.s
    outage_param = OUTAGE_PARAM[variant]
    # readiness: the EKF's horizontal position (absolute) and, on external nav, its message
    need = 0x10 | 0x08                     # EKF_POS_HORIZ_ABS | EKF_POS_HORIZ_REL
    gcs.wait(lambda: gcs.ekf_flags & need == need and gcs.local is not None
             and (variant != "odometry" or gcs.ext_nav), plan.ready_timeout_s,
             "the autopilot's EKF never had a horizontal position")
    gcs.event("ekf_ready")
    gcs.command(512, 242)                  # REQUEST_MESSAGE HOME_POSITION
    gcs.command(512, 49)                   # GPS_GLOBAL_ORIGIN
    gcs.set_mode(GUIDED)
    deadline = time.monotonic() + plan.ready_timeout_s
    while True:
        if gcs.command(400, 1) == 0:
            try:
                gcs.wait(lambda: gcs.armed, 3.0, "arm")
                break
            except FlightError:
                pass
        if time.monotonic() > deadline:
            raise FlightError("the autopilot would not arm (PreArm messages in statustext)")
        time.sleep(2.0)
    gcs.event("armed")
    if gcs.command(22, 0, 0, 0, 0, 0, 0, plan.alt_m) != 0:
        raise FlightError("takeoff refused")
    gcs.wait(lambda: gcs.local is not None and -gcs.local[2] > plan.alt_m - 1.0, 60.0,
             f"never reached {plan.alt_m:g} m")
    time.sleep(2.0)
    gcs.event("takeoff_done")
    x0, y0, _ = gcs.local
    z = -plan.alt_m
    corners = [(x0 + plan.side_m, y0), (x0 + plan.side_m, y0 + plan.side_m),
               (x0, y0 + plan.side_m), (x0, y0)][:plan.legs]
    gcs.event("box_start")
    t_outage_end = None
    home_ll = s.truth[-1][1:3] if s.truth else None
    left_guided = False
    for i, (cx, cy) in enumerate(corners):
        leg_deadline = time.monotonic() + plan.side_m / plan.speed_mps * 2.5 + 20.0
        while True:
            if gcs.mode != GUIDED:
                # a failsafe (EKF3 alone: "EKF Failsafe: changed to LAND Mode"): the box is
                # abandoned, the errors still recorded to the end of the outage and landed
                gcs.event("failsafe_mode_change")
                s.events["left_guided_for"] = COPTER_MODES.get(gcs.mode, gcs.mode)
                left_guided = True
                break
            gcs.goto_local(cx, cy, z)
            if t_outage_end is not None and time.monotonic() >= t_outage_end:
                gcs.param(outage_param, 1)
                gcs.event("outage_end")
                t_outage_end = None
            lx, ly, _ = gcs.local
            if math.hypot(lx - cx, ly - cy) < 2.0:
                break
            if time.monotonic() > leg_deadline:
                raise FlightError(f"corner {i + 1} not reached")
            time.sleep(0.2)
        if left_guided:
            break
        ne = gcs.true_ne(home_ll) if home_ll else (math.nan, math.nan)
        s.corners.append((time.monotonic(), i + 1, cx - x0, cy - y0, lx - x0, ly - y0, *ne))
        if i == 0 and plan.outage_s > 0:
            gcs.param(outage_param, 0)
            t_outage_end = gcs.event("outage_start") + plan.outage_s
    # an outage longer than the box: wait for its end before landing
    while t_outage_end is not None and time.monotonic() < t_outage_end:
        if not left_guided:
            gcs.goto_local(*corners[-1], z)
        time.sleep(0.2)
    if t_outage_end is not None:
        gcs.param(outage_param, 1)
        gcs.event("outage_end")
    if not left_guided:
        gcs.event("box_done")
        time.sleep(3.0)
        gcs.set_mode(LAND)
    gcs.event("land_start")
    gcs.wait(lambda: gcs.landed_state == 1, 120.0, "never landed")
    gcs.event("landed")
    gcs.wait(lambda: not gcs.armed, 30.0, "never disarmed after landing")
    gcs.event("disarmed")
    if plan.landed_outage_s > 0:
        time.sleep(5.0)
        gcs.param(outage_param, 0)
        gcs.event("landed_outage_start")
        time.sleep(plan.landed_outage_s)
        gcs.param(outage_param, 1)
        gcs.event("landed_outage_end")
        time.sleep(5.0)
    else:
        time.sleep(3.0)


# --- the figures ---------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog="python -m sim_link.sitl",
                                description="ArduCopter SITL with kns run (issue 17)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--variant", default="all",
                   choices=["odometry", "gps_input", "ekf3-alone", "all"])
    p.add_argument("--short", action="store_true", help="a < 3 min nominal flight")
    p.add_argument("--require", action="store_true",
                   help="no SITL binary or no unshare --net: an error (exit 3), not a skip")
    p.add_argument("--analyse", action="store_true",
                   help="recompute result.json from the series.json files in --out")
    args = p.parse_args(argv)
    from .sitl_report import analyse_dir
    if args.analyse:
        print(json.dumps(analyse_dir(args.out), indent=1))
        return 0
    problem = netns_problem()
    if problem:
        print(f"sim_link.sitl: skipped: {problem}", file=sys.stderr)
        return 3 if args.require else 0
    reexec_in_netns(argv)
    variants = ["ekf3-alone", "odometry", "gps_input"] if args.variant == "all" else [args.variant]
    plan = Plan.short() if args.short else Plan()
    for v in variants:
        print(f"sim_link.sitl: flying {v} ({'short' if args.short else 'box'})", flush=True)
        rec = fly(v, args.out / v, plan)
        print(f"sim_link.sitl: {v}: {rec['error'] or 'completed'} in {rec['wall_s']:.0f} s",
              flush=True)
    result = analyse_dir(args.out)
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
