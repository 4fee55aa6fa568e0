"""The conversation with the flight controller (SPEC 4.1-4.2, docs/autopilots.md).

Two parts:

- **Profiles** (``[autopilot] profile``): what the autopilot accepts, applied to
  ``[output]`` at load time by :func:`apply_profile`. ``ardupilot``: ODOMETRY only with
  ``frame_id`` LOCAL_FRD (ArduPilot drops other frames silently), GPS_INPUT allowed
  (``GPS1_TYPE=14``), the origin sent when KNS is not its GPS. ``px4``: LOCAL_NED or
  LOCAL_FRD, ``estimator_type`` one of UNKNOWN, NAIVE, VISION, VIO, MOCAP (EKF2 rejects
  GPS, GPS_INS, LIDAR, AUTOPILOT), no GPS_INPUT (PX4 does not ingest it). Both need
  MAVLink 2 (``reset_counter``, ``estimator_type`` and ``quality`` are extension fields).
  ``generic``: the ``[output]`` keys as written. A key the profile's autopilot would
  silently drop is a :class:`~kns_service.configschema.ConfigError` naming it; keys left
  out take the profile's defaults (:data:`PROFILES`).
- **The link** (:class:`AutopilotLink`): a state machine fed with the flight controller's
  messages (:meth:`AutopilotLink.on_message`) and polled (:meth:`AutopilotLink.poll`), the
  time always handed in (monotonic s; no clock reads, no I/O: frames are returned as
  bytes). On the autopilot's first HEARTBEAT, and again after it reboots (a HEARTBEAT gap
  longer than ``heartbeat_timeout_s``, or SYSTEM_TIME ``time_boot_ms`` going back), it
  asks for the streams KNS needs with ``MAV_CMD_SET_MESSAGE_INTERVAL`` (one command in
  flight at a time, as the MAVLink command protocol wants: a COMMAND_ACK names only the
  command), retries a command left unanswered ``ack_timeout_s`` up to
  ``command_retries`` times, measures the rate each message really arrives at over a
  sliding window of ``rate_window_s``, and reports a refused request or a rate too low for
  navigation through ``on_notice(severity, text)`` (the daemon logs it and sends it as
  STATUSTEXT). Once KNS's own position is known it sends SET_GPS_GLOBAL_ORIGIN (and
  ``MAV_CMD_DO_SET_HOME``) with the origin of the ODOMETRY local frame, re-sends it until
  the autopilot echoes it in GPS_GLOBAL_ORIGIN (at most ``command_retries`` times), and
  again after a reboot.

Nothing happens at import.
"""
from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .configschema import ConfigError, param
from .mavlink_out import deg_e7

PROFILE_NAMES = ("generic", "ardupilot", "px4")
IMU_MESSAGES = ("HIGHRES_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "RAW_IMU")
PX4_ESTIMATOR_TYPES = ("UNKNOWN", "NAIVE", "VISION", "VIO", "MOCAP")
DEFAULT_GNSS_RATE_HZ = 5.0
DEFAULT_RVS_RATE_HZ = 10.0
DEFAULT_ATTITUDE_RATE_HZ = 10.0
# what is asked when the IMU message asked for is refused, in this order (RAW_IMU: ArduPilot's
# mg and mrad/s, the default raw_imu scale)
IMU_FALLBACK = ("HIGHRES_IMU", "RAW_IMU", "SCALED_IMU")
ORIGIN_MATCH_E7 = 2                     # echoed origin within 2e-7 deg (~2 cm): confirmed
ORIGIN_MATCH_MM = 10                    # and altitude within 10 mm


@dataclass(frozen=True)
class Profile:
    """What one autopilot accepts. ``frames``/``estimator_types``: the allowed values of
    ``output.odometry_frame``/``output.estimator_type`` (None: any); ``gps_input``:
    whether it ingests GPS_INPUT; ``defaults``: ``[output]`` values for keys left out;
    ``set_origin``: whether the origin is sent by default (when KNS is not its GPS);
    ``timesync_stream``: whether TIMESYNC can be asked for as a stream (ArduPilot answers
    our TIMESYNC requests but has no periodic TIMESYNC: asking for one is refused);
    ``why``: the reason given in a config error."""

    frames: tuple[str, ...] | None = None
    estimator_types: tuple[str, ...] | None = None
    gps_input: bool = True
    mavlink2: bool = False
    defaults: dict = field(default_factory=dict)
    set_origin: bool = False
    timesync_stream: bool = True
    why: dict = field(default_factory=dict)


PROFILES = {
    "generic": Profile(),
    "ardupilot": Profile(
        frames=("LOCAL_FRD",), gps_input=True, mavlink2=True,
        defaults={"odometry_frame": "LOCAL_FRD", "odometry_rate_hz": 30.0,
                  "estimator_status_rate_hz": 1.0},
        set_origin=True, timesync_stream=False,
        why={"frame": "ArduPilot takes ODOMETRY only with frame_id MAV_FRAME_LOCAL_FRD and "
                      "child BODY_FRD and drops other frames silently"}),
    "px4": Profile(
        frames=("LOCAL_NED", "LOCAL_FRD"), estimator_types=PX4_ESTIMATOR_TYPES, gps_input=False,
        mavlink2=True,
        defaults={"odometry_frame": "LOCAL_NED", "estimator_type": "VISION",
                  "odometry_rate_hz": 50.0, "estimator_status_rate_hz": 1.0},
        why={"frame": "PX4 EKF2 takes external-vision poses in LOCAL_NED or LOCAL_FRD",
             "estimator": "PX4 EKF2 rejects ODOMETRY with estimator_type GPS, GPS_INS, LIDAR "
                          "or AUTOPILOT",
             "gps_input": "PX4 does not ingest GPS_INPUT"}),
}


@dataclass(frozen=True)
class StreamRatesConfig:
    """Rates (Hz of the autopilot's clock) asked for with MAV_CMD_SET_MESSAGE_INTERVAL;
    0 = not requested; none = the default shown."""

    imu_hz: float | None = param(None, min=0.0, max=1000.0, unit="Hz",
                                 doc="imu_message rate; default: fusion.imu_rate_hz when the "
                                     "FC link fuses 'imu', else 0")
    gps_raw_int_hz: float | None = param(None, min=0.0, max=50.0, unit="Hz",
                                         doc="GPS_RAW_INT; default: 5 when the FC link fuses "
                                             "'gnss', else 0")
    distance_sensor_hz: float | None = param(None, min=0.0, max=200.0, unit="Hz",
                                             doc="DISTANCE_SENSOR; default: 10 when the FC "
                                                 "link fuses 'radar', else 0")
    optical_flow_hz: float | None = param(None, min=0.0, max=200.0, unit="Hz",
                                          doc="OPTICAL_FLOW (the RVS Doppler); default: 10 "
                                              "when the FC link fuses 'doppler', else 0")
    attitude_hz: float | None = param(None, min=0.0, max=100.0, unit="Hz",
                                      doc="ATTITUDE (the autopilot's attitude: an in-motion "
                                          "alignment); default: 10 when the FC link takes "
                                          "'attitude', else 0")
    system_time_hz: float = param(1.0, min=0.0, max=50.0, unit="Hz",
                                  doc="SYSTEM_TIME (its time_boot_ms going back = a reboot)")
    timesync_hz: float | None = param(None, min=0.0, max=50.0, unit="Hz",
                                      doc="TIMESYNC from the autopilot; default: 1 with "
                                          "timing.timesync, else 0; 0 for ardupilot (it "
                                          "has no periodic TIMESYNC, only answers ours)")


@dataclass(frozen=True)
class AutopilotConfig:
    """The flight controller: its profile, the streams asked of it, the origin."""

    profile: str = param("generic", choices=PROFILE_NAMES,
                         doc="what the autopilot accepts (docs/autopilots.md); generic = the "
                             "[output] keys as written")
    request_streams: bool = param(True, doc="ask the autopilot for the streams below")
    imu_message: str = param("HIGHRES_IMU", choices=IMU_MESSAGES,
                             doc="the IMU message asked for")
    streams: StreamRatesConfig = param(default_factory=StreamRatesConfig)
    target_system: int = param(0, min=0, max=255,
                               doc="the autopilot's system id; 0 = the first autopilot heard")
    target_component: int = param(0, min=0, max=255,
                                  doc="the autopilot's component id; 0 = the first heard")
    ack_timeout_s: float = param(1.0, min=0.05, max=30.0, unit="s",
                                 doc="a command unanswered this long (monotonic) is sent again")
    command_retries: int = param(3, min=0, max=20,
                                 doc="re-sends of an unanswered command (and of an origin "
                                     "not echoed)")
    heartbeat_timeout_s: float = param(3.0, min=0.5, max=60.0, unit="s",
                                       doc="no autopilot HEARTBEAT this long: lost; when it "
                                           "comes back the streams and origin are asked again")
    reboot_time_back_s: float = param(0.5, min=0.0, max=60.0, unit="s",
                                      doc="SYSTEM_TIME time_boot_ms going back by more: a reboot")
    rate_window_s: float = param(2.0, min=0.2, max=60.0, unit="s",
                                 doc="sliding window of the measured rates (monotonic)")
    min_rate_fraction: float = param(0.7, min=0.0, max=1.0,
                                     doc="a measured rate below this fraction of the "
                                         "requested one is reported")
    min_imu_rate_hz: float = param(50.0, min=0.0, max=1000.0, unit="Hz",
                                   doc="an IMU stream slower than this is too slow for "
                                       "navigation (reported as an error)")
    set_origin: bool | None = param(None, doc="send SET_GPS_GLOBAL_ORIGIN and home once our "
                                              "position is valid; default: true for "
                                              "ardupilot without GPS_INPUT, else false")
    set_home: bool = param(False, doc="with the origin, MAV_CMD_DO_SET_HOME at the same point "
                                      "(ArduPilot then keeps that home: arming no longer "
                                      "resets it, RTL goes there)")

    def origin_wanted(self, gps_input_rate_hz: float) -> bool:
        """Whether the origin is sent: ``set_origin``, else the profile's default (ArduPilot
        external navigation without GPS: KNS is not its GPS)."""
        if self.set_origin is not None:
            return self.set_origin
        return PROFILES[self.profile].set_origin and gps_input_rate_hz <= 0.0


def apply_profile(ap: AutopilotConfig, out, explicit: set[str]):
    """``out`` (OutputConfig) with the profile's defaults for the keys not in ``explicit``
    (the keys written in ``[output]``); ConfigError naming the key when a value would be
    dropped or rejected by the profile's autopilot."""
    prof = PROFILES[ap.profile]
    out = replace(out, **{k: v for k, v in prof.defaults.items() if k not in explicit})
    name = ap.profile
    if prof.frames is not None and out.odometry_frame not in prof.frames:
        raise ConfigError(f"config key 'output.odometry_frame': autopilot profile {name!r}: "
                          f"{prof.why['frame']}; expected one of "
                          f"{', '.join(repr(f) for f in prof.frames)}, got {out.odometry_frame!r}")
    if prof.estimator_types is not None and out.estimator_type not in prof.estimator_types:
        raise ConfigError(f"config key 'output.estimator_type': autopilot profile {name!r}: "
                          f"{prof.why['estimator']}; expected one of "
                          f"{', '.join(repr(e) for e in prof.estimator_types)} (VIO or VISION "
                          f"for KNS), got {out.estimator_type!r}")
    if not prof.gps_input and out.gps_input_rate_hz > 0.0:
        raise ConfigError(f"config key 'output.gps_input_rate_hz': autopilot profile {name!r}: "
                          f"{prof.why['gps_input']}; expected 0, got {out.gps_input_rate_hz:g}")
    if prof.mavlink2 and out.mavlink1:
        raise ConfigError(f"config key 'output.mavlink1': autopilot profile {name!r} uses "
                          f"ODOMETRY reset_counter/quality/estimator_type, MAVLink 2 extension "
                          f"fields; expected false, got true")
    return out


@dataclass(frozen=True)
class StreamSpec:
    """One stream asked for: message name and id, rate (Hz of the autopilot's clock), the
    measured rate (Hz) below which it is too slow for navigation (0: never), and the
    severity of a refusal or a low rate."""

    name: str
    msg_id: int
    rate_hz: float
    nav_min_hz: float
    severity: str


def stream_plan(ap: AutopilotConfig, fc_kinds, imu_rate_hz: float,
                timesync: bool) -> list[StreamSpec]:
    """The streams to ask for: the configured rates, defaults from the kinds the FC link
    fuses (``fc_kinds``), the fusion's IMU rate (Hz) and whether TIMESYNC is on."""
    if not ap.request_streams:
        return []
    s, kinds = ap.streams, set(fc_kinds)

    def rate(value, kind, default):
        if value is not None:
            return value
        return default if kind in kinds else 0.0

    wanted = [(ap.imu_message, rate(s.imu_hz, "imu", imu_rate_hz), ap.min_imu_rate_hz, "error"),
              ("GPS_RAW_INT", rate(s.gps_raw_int_hz, "gnss", DEFAULT_GNSS_RATE_HZ), 0.0, "warning"),
              ("DISTANCE_SENSOR", rate(s.distance_sensor_hz, "radar", DEFAULT_RVS_RATE_HZ), 0.0,
               "warning"),
              ("OPTICAL_FLOW", rate(s.optical_flow_hz, "doppler", DEFAULT_RVS_RATE_HZ), 0.0,
               "warning"),
              ("ATTITUDE", rate(s.attitude_hz, "attitude", DEFAULT_ATTITUDE_RATE_HZ), 0.0,
               "notice"),
              ("SYSTEM_TIME", s.system_time_hz, 0.0, "notice"),
              ("TIMESYNC", s.timesync_hz if s.timesync_hz is not None else
               (1.0 if timesync and PROFILES[ap.profile].timesync_stream else 0.0), 0.0,
               "notice")]
    return [StreamSpec(name, getattr(mavlink, f"MAVLINK_MSG_ID_{name}"), hz, nav_min, sev)
            for name, hz, nav_min, sev in wanted if hz > 0.0]


def daemon_plan(cfg) -> list[StreamSpec]:
    """The streams a DaemonConfig asks of the autopilot on its output link (none without
    one)."""
    if not cfg.output_link:
        return []
    return stream_plan(cfg.autopilot, cfg.input(cfg.output_link).fused_kinds,
                       cfg.fusion.imu_rate_hz, cfg.timing.timesync)


def describe(cfg) -> str:
    """One line: the profile, the streams asked, whether the origin is sent."""
    ap = cfg.autopilot
    asked = ", ".join(f"{s.name} {s.rate_hz:g} Hz" for s in daemon_plan(cfg)) or "no streams"
    origin = "sent once valid" if ap.origin_wanted(cfg.output.gps_input_rate_hz) else "not sent"
    return f"autopilot profile {ap.profile}: asking {asked}; origin {origin}"


# --- the link state machine ----------------------------------------------------------------
_RESULT_NAMES = {e: v.name for e, v in mavlink.enums["MAV_RESULT"].items()}
_NOT_AN_AUTOPILOT = (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                     mavlink.MAV_TYPE_GIMBAL, mavlink.MAV_TYPE_CAMERA, mavlink.MAV_TYPE_ADSB)


@dataclass
class StreamState:
    """Where one stream request stands: ``state`` pending / sent / accepted / refused /
    no_ack; ``result`` the MAV_RESULT name of the last ack; ``ack_rtt_s`` its round trip
    (monotonic s); ``settled_s`` when it was answered or given up (monotonic s; rates are
    measured only over windows after it); ``low`` whether a too-low rate is being
    reported."""

    spec: StreamSpec
    state: str = "pending"
    result: str | None = None
    ack_rtt_s: float | None = None
    settled_s: float = math.nan
    low: bool = False


@dataclass
class _Command:
    """One command in the queue: its label, MAV_CMD, an encoder of the message given the
    confirmation number, the stream it asks for (None for other commands), the sends so
    far and the time of the last (monotonic s)."""

    label: str
    command: int
    encode: Callable[[int], object]
    stream: StreamState | None = None
    attempts: int = 0
    sent_s: float = math.nan
    refused_severity: str = "warning"       # of the notice when refused (no stream)
    max_attempts: int | None = None         # sends before it is given up; None: the config's


@dataclass
class AutopilotCounters:
    """What the link did and saw (for the stats file and the health log)."""

    heartbeats: int = 0
    sessions: int = 0                 # stream requests started (first heartbeat + reboots)
    reboots: int = 0                  # by heartbeat gap or boot time going back
    heartbeat_lost: int = 0
    commands_sent: int = 0            # COMMAND_LONG/INT frames, retries included
    retries: int = 0
    acks_accepted: int = 0
    acks_refused: int = 0
    acks_in_progress: int = 0
    no_ack: int = 0                   # commands given up after the retries
    unexpected_acks: int = 0          # acks for no command in flight (counted, ignored)
    rates_low: int = 0                # too-low rate episodes reported
    origin_sent: int = 0              # SET_GPS_GLOBAL_ORIGIN frames
    origin_confirmed: int = 0
    origin_adopted: int = 0           # the autopilot's own origin taken for ODOMETRY
    imu_fallbacks: int = 0            # refused IMU streams replaced by the next message
    origin_mismatch: int = 0          # GPS_GLOBAL_ORIGIN echoes not ours
    bad_messages: int = 0             # messages whose handling failed (counted by the daemon)


class AutopilotLink:
    """Stream requests, rate checks, reboot detection and origin towards one autopilot.

    ``cfg``: AutopilotConfig; ``plan``: the streams (:func:`stream_plan`); ``out``: the
    MavlinkOutput whose encoder and sequence numbers the frames use (our system/component
    id); ``origin_wanted``: send the origin; ``geoid_undulation_m``: ellipsoid minus MSL
    height (m), for the MSL altitude of the origin; ``on_notice(severity, text)``: refused
    requests, low rates, reboots, origin (severity names of STATUSTEXT)."""

    def __init__(self, cfg: AutopilotConfig, plan: list[StreamSpec], out, *,
                 origin_wanted: bool = False, geoid_undulation_m: float = 0.0,
                 on_notice: Callable[[str, str], None] | None = None) -> None:
        self.cfg = cfg
        self.out = out
        self.streams = [StreamState(s) for s in plan]
        self.origin_wanted = origin_wanted
        self._geoid_m = geoid_undulation_m
        self._notice = on_notice or (lambda severity, text: None)
        self.counters = AutopilotCounters()
        self.target: tuple[int, int] | None = None
        self.autopilot_type: int | None = None
        self.connected = False
        self.last_heartbeat_s = -math.inf
        self._boot_s: float | None = None
        self._reboot_s = -math.inf
        self._queue: deque[_Command] = deque()
        self.received: dict[str, int] = {}          # messages from the autopilot, by name
        self._snapshots: deque[tuple[float, dict[str, int]]] = deque()
        self.origin_e7: tuple[int, int, int] | None = None    # lat degE7, lon degE7, alt mm MSL
        # waiting / due / sent / confirmed / unconfirmed; adopted: the autopilot had one
        self.origin_state = "waiting"
        #: the autopilot's own origin, adopted for the ODOMETRY frame (lat_rad, lon_rad, h_m
        #: ellipsoidal), once it answered our request for it
        self.adopted_origin: tuple[float, float, float] | None = None
        self._origin_sent_s = math.nan
        self._origin_attempts = 0
        self._first_poll_s = math.nan

    # --- input -------------------------------------------------------------------------
    def on_message(self, msg, t_s: float) -> None:
        """One message from the autopilot's link received at ``t_s`` (monotonic s)."""
        name = msg.get_type()
        if name == "HEARTBEAT":
            self._heartbeat(msg, t_s)
        if not self._from_target(msg):
            return
        self.received[name] = self.received.get(name, 0) + 1
        if name == "COMMAND_ACK":
            self._ack(msg, t_s)
        elif name == "SYSTEM_TIME":
            self._system_time(msg, t_s)
        elif name == "GPS_GLOBAL_ORIGIN":
            if self.origin_state == "waiting":
                self._adopt_origin(msg)
            else:
                self._origin_echo(msg)

    def _from_target(self, msg) -> bool:
        return self.target is not None and (msg.get_srcSystem(), msg.get_srcComponent()) == self.target

    def _is_autopilot(self, msg) -> bool:
        cfg, src = self.cfg, (msg.get_srcSystem(), msg.get_srcComponent())
        if src == (self.out.cfg.system_id, self.out.cfg.component_id):
            return False
        if self.target is not None:
            return src == self.target
        if (cfg.target_system and src[0] != cfg.target_system) or (
                cfg.target_component and src[1] != cfg.target_component):
            return False
        return msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID and msg.type not in _NOT_AN_AUTOPILOT

    def _heartbeat(self, msg, t_s: float) -> None:
        if not self._is_autopilot(msg):
            return
        c = self.counters
        c.heartbeats += 1
        gap = t_s - self.last_heartbeat_s
        self.last_heartbeat_s = t_s
        if self.target is None:
            self.target = (msg.get_srcSystem(), msg.get_srcComponent())
            self.autopilot_type = msg.autopilot
            ap = mavlink.enums["MAV_AUTOPILOT"].get(msg.autopilot)
            self._notice("info", f"KNS: autopilot {self.target[0]}/{self.target[1]} "
                                 f"({ap.name.removeprefix('MAV_AUTOPILOT_') if ap else msg.autopilot})"
                                 f" heard")
            self.connected = True
            self._restart()
        elif not self.connected or gap > self.cfg.heartbeat_timeout_s:
            self.connected = True
            if t_s - self._reboot_s > self.cfg.heartbeat_timeout_s:   # else: seen already
                self._reboot(t_s, f"heartbeat back after {gap:.1f} s")

    def _system_time(self, msg, t_s: float) -> None:
        boot_s = msg.time_boot_ms * 1e-3
        last, self._boot_s = self._boot_s, boot_s
        if last is not None and boot_s < last - self.cfg.reboot_time_back_s:
            self._reboot(t_s, f"boot time went back {last:.1f} -> {boot_s:.1f} s")

    def _ack(self, msg, t_s: float) -> None:
        c = self.counters
        head = self._queue[0] if self._queue else None
        ours = msg.target_system in (0, self.out.cfg.system_id) and msg.target_component in (
            0, self.out.cfg.component_id)
        if head is None or head.attempts == 0 or msg.command != head.command or not ours:
            c.unexpected_acks += 1
            return
        if msg.result == mavlink.MAV_RESULT_IN_PROGRESS:
            c.acks_in_progress += 1
            head.sent_s = t_s                     # still working on it: wait another timeout
            return
        self._queue.popleft()
        result = _RESULT_NAMES.get(msg.result, str(msg.result))
        st = head.stream
        if st is not None:
            st.result, st.ack_rtt_s, st.settled_s = result, t_s - head.sent_s, t_s
        if msg.result == mavlink.MAV_RESULT_ACCEPTED:
            c.acks_accepted += 1
            if st is not None:
                st.state = "accepted"
            return
        c.acks_refused += 1
        if st is not None:
            st.state = "refused"
        severity = st.spec.severity if st is not None else head.refused_severity
        fallback = self._imu_fallback(st)
        self._notice("warning" if fallback else severity,
                     f"KNS: {head.label} refused ({result.removeprefix('MAV_RESULT_')})"
                     + (f"; asking {fallback.spec.name} instead" if fallback else ""))

    def _imu_fallback(self, st: StreamState | None) -> StreamState | None:
        """A refused IMU stream (HIGHRES_IMU exists only on boards with more than 1 MB of
        flash) is replaced by the next of IMU_FALLBACK, asked at the same rate; None when
        ``st`` is no IMU stream or none is left."""
        if st is None or st.spec.name not in IMU_FALLBACK or st.spec.nav_min_hz <= 0.0:
            return None
        asked = {s.spec.name for s in self.streams}
        nxt = next((n for n in IMU_FALLBACK[IMU_FALLBACK.index(st.spec.name) + 1:]
                    if n not in asked), None)
        if nxt is None:
            return None
        new = StreamState(replace(st.spec, name=nxt, msg_id=getattr(mavlink, f"MAVLINK_MSG_ID_{nxt}")))
        self.streams[self.streams.index(st)] = new
        self._queue.appendleft(self._interval_command(new))
        self.counters.imu_fallbacks += 1
        return new

    def origin_pending(self, t_s: float) -> bool:
        """Whether the ODOMETRY frame is to wait at ``t_s`` (monotonic s) for the
        autopilot's origin: it was asked and has not answered yet, or no autopilot has been
        heard yet, for up to ``heartbeat_timeout_s`` after the first poll."""
        if not self.origin_wanted or self.origin_state != "waiting":
            return False
        if self.target is None:
            return not t_s - self._first_poll_s > self.cfg.heartbeat_timeout_s   # NaN: not yet
        return any(c.command == mavlink.MAV_CMD_REQUEST_MESSAGE for c in self._queue)

    def _adopt_origin(self, msg) -> None:
        """The autopilot has an origin already (its EKF set it, or an earlier KNS did):
        ODOMETRY is to be relative to it, and ours is not sent."""
        self.origin_e7 = (msg.latitude, msg.longitude, msg.altitude)
        self.adopted_origin = (math.radians(msg.latitude * 1e-7), math.radians(msg.longitude * 1e-7),
                               msg.altitude * 1e-3 + self._geoid_m)
        self.origin_state = "adopted"
        self.counters.origin_adopted += 1
        self._notice("info", f"KNS: using the autopilot's origin {msg.latitude * 1e-7:.7f} "
                             f"{msg.longitude * 1e-7:.7f} {msg.altitude * 1e-3:.1f} m")

    def _origin_echo(self, msg) -> None:
        if self.origin_e7 is None or self.origin_state not in ("sent", "unconfirmed"):
            return
        lat, lon, alt = self.origin_e7
        if (abs(msg.latitude - lat) <= ORIGIN_MATCH_E7 and abs(msg.longitude - lon) <= ORIGIN_MATCH_E7
                and abs(msg.altitude - alt) <= ORIGIN_MATCH_MM):
            self.origin_state = "confirmed"
            self.counters.origin_confirmed += 1
            self._notice("info", f"KNS: autopilot origin set {lat * 1e-7:.7f} {lon * 1e-7:.7f} "
                                 f"{alt * 1e-3:.1f} m")
        else:
            self.counters.origin_mismatch += 1

    # --- sessions ----------------------------------------------------------------------
    def _restart(self) -> None:
        """Ask for every stream again (first heartbeat, reboot) and re-send the origin."""
        self.counters.sessions += 1
        self._queue.clear()
        self._boot_s = None
        if self.origin_wanted and self.origin_state == "waiting":
            self._queue.append(self._origin_request())
        for st in self.streams:
            st.state, st.result, st.ack_rtt_s, st.settled_s, st.low = "pending", None, None, math.nan, False
            self._queue.append(self._interval_command(st))
        if self.origin_state not in ("waiting", "adopted"):
            self.origin_state = "due"
        self._origin_attempts = 0
        self._snapshots.clear()

    def _reboot(self, t_s: float, why: str) -> None:
        self.counters.reboots += 1
        self._reboot_s = t_s
        self._notice("warning", f"KNS: autopilot reboot ({why}): asking streams"
                                f"{' and origin' if self.origin_wanted else ''} again")
        self._restart()

    def _interval_command(self, st: StreamState) -> _Command:
        spec = st.spec
        interval_us = 1e6 / spec.rate_hz

        def encode(confirmation: int):
            return self.out.mav.command_long_encode(
                *self.target, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, confirmation,
                float(spec.msg_id), interval_us, 0.0, 0.0, 0.0, 0.0, 0.0)
        return _Command(f"{spec.name} at {spec.rate_hz:g} Hz", mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                        encode, st)

    def _origin_request(self) -> _Command:
        """MAV_CMD_REQUEST_MESSAGE for GPS_GLOBAL_ORIGIN: an autopilot that has an origin
        answers with it (refused, FAILED, when it has none yet: then KNS sets it)."""
        def encode(confirmation: int):
            return self.out.mav.command_long_encode(
                *self.target, mavlink.MAV_CMD_REQUEST_MESSAGE, confirmation,
                float(mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        # the outputs wait for the answer: two tries (an autopilot may not answer at all)
        return _Command("origin request", mavlink.MAV_CMD_REQUEST_MESSAGE, encode,
                        refused_severity="info", max_attempts=2)

    def _home_command(self) -> _Command:
        lat, lon, alt = self.origin_e7

        def encode(confirmation: int):
            return self.out.mav.command_int_encode(
                *self.target, mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_DO_SET_HOME, 0, 0,
                0.0, 0.0, 0.0, math.nan, lat, lon, alt * 1e-3)
        return _Command("home", mavlink.MAV_CMD_DO_SET_HOME, encode)

    # --- output --------------------------------------------------------------------------
    def poll(self, t_s: float, origin_lla=None) -> list[bytes]:
        """Frames due at ``t_s`` (monotonic s): commands, retries, the origin. ``origin_lla``:
        the ODOMETRY frame's origin (lat_rad, lon_rad, h_m ellipsoidal) once KNS's position
        is valid, else None. Also checks the heartbeat and the measured rates."""
        frames: list[bytes] = []
        if math.isnan(self._first_poll_s):
            self._first_poll_s = t_s
        if self.target is None:
            return frames
        if self.connected and t_s - self.last_heartbeat_s > self.cfg.heartbeat_timeout_s:
            self.connected = False
            self.counters.heartbeat_lost += 1
            self._notice("warning", f"KNS: autopilot heartbeat lost for "
                                    f"{t_s - self.last_heartbeat_s:.1f} s")
        if not self.connected:
            return frames
        self._command_queue(t_s, frames)
        self._origin(t_s, origin_lla, frames)
        self._check_rates(t_s)
        return frames

    def _send(self, msg, frames: list[bytes]) -> None:
        frames.append(self.out.pack(msg))

    def _command_queue(self, t_s: float, frames: list[bytes]) -> None:
        c = self.counters
        while self._queue:
            head = self._queue[0]
            if head.attempts and t_s - head.sent_s < self.cfg.ack_timeout_s:
                return                               # waiting for its ack
            limit = head.max_attempts if head.max_attempts is not None else self.cfg.command_retries + 1
            if head.attempts >= limit:
                self._queue.popleft()
                c.no_ack += 1
                if head.stream is not None:
                    head.stream.state, head.stream.settled_s = "no_ack", t_s
                self._notice("warning", f"KNS: no ack for {head.label} "
                                        f"after {head.attempts} tries")
                continue
            c.retries += head.attempts > 0
            self._send(head.encode(head.attempts), frames)     # confirmation = retry number
            head.attempts += 1
            head.sent_s = t_s
            c.commands_sent += 1
            return

    def _origin(self, t_s: float, origin_lla, frames: list[bytes]) -> None:
        if not self.origin_wanted or origin_lla is None or self.origin_state == "adopted":
            return
        if self.origin_pending(t_s):
            return                                   # the autopilot may have one: ask first
        if self.origin_e7 is None:
            lat, lon, h = origin_lla
            self.origin_e7 = (deg_e7(lat), deg_e7(lon), int(round((h - self._geoid_m) * 1e3)))
            self.origin_state = "due"
        state = self.origin_state
        if state == "sent" and t_s - self._origin_sent_s >= self.cfg.ack_timeout_s:
            if self._origin_attempts > self.cfg.command_retries:
                self.origin_state = "unconfirmed"
                self._notice("notice", "KNS: origin sent, not echoed by the autopilot")
                return
            state = "due"
        if state != "due":
            return
        lat, lon, alt = self.origin_e7
        self._send(self.out.mav.set_gps_global_origin_encode(self.target[0], lat, lon, alt,
                                                              int(t_s * 1e6)), frames)
        self.counters.origin_sent += 1
        if self._origin_attempts == 0 and self.cfg.set_home:
            self._queue.append(self._home_command())
        self._origin_attempts += 1
        self._origin_sent_s = t_s
        self.origin_state = "sent"

    def _check_rates(self, t_s: float) -> None:
        """Measured rates over the window; report a stream that falls too low, once per
        episode, and its recovery."""
        snaps = self._snapshots
        snaps.append((t_s, dict(self.received)))
        window = self.cfg.rate_window_s
        while len(snaps) > 2 and t_s - snaps[1][0] >= window:
            snaps.popleft()
        t0, _ = snaps[0]
        if t_s - t0 < window:
            return
        span = t_s - t0
        for st in self.streams:
            if st.state not in ("accepted", "no_ack") or not t0 >= st.settled_s:
                continue                   # the window must lie wholly after the answer
            spec, hz = st.spec, self.measured_hz(st.spec.name)
            too_slow_nav = hz < spec.nav_min_hz
            # one message of slack: a 1 Hz stream over a 2 s window may show 1 of 2
            low = too_slow_nav or (hz * span + 1.0 < self.cfg.min_rate_fraction * spec.rate_hz * span)
            if low and not st.low:
                st.low = True
                self.counters.rates_low += 1
                what = "too slow to navigate" if too_slow_nav else "low rate"
                self._notice(spec.severity if too_slow_nav else "warning",
                             f"KNS: {spec.name} {hz:.0f}/{spec.rate_hz:g} Hz: {what}")
            elif not low and st.low:
                st.low = False
                self._notice("info", f"KNS: {spec.name} back to {hz:.0f} Hz")

    def measured_hz(self, name: str) -> float:
        """Rate (Hz, monotonic) at which ``name`` arrived over the latest window of at
        least ``rate_window_s``; NaN until one has passed since the (re)start."""
        if len(self._snapshots) < 2:
            return math.nan
        (t0, c0), (t1, c1) = self._snapshots[0], self._snapshots[-1]
        if t1 - t0 < self.cfg.rate_window_s:
            return math.nan
        return (c1.get(name, 0) - c0.get(name, 0)) / (t1 - t0)

    # --- reports -----------------------------------------------------------------------
    def stats(self) -> dict:
        """Counters, the target, each stream's request state, ack round trip (ms) and
        measured rate (Hz), and the origin."""
        return {"target": None if self.target is None else f"{self.target[0]}/{self.target[1]}",
                "connected": self.connected, "counters": vars(self.counters).copy(),
                "streams": {st.spec.name: {
                    "requested_hz": st.spec.rate_hz, "state": st.state, "result": st.result,
                    "ack_rtt_ms": None if st.ack_rtt_s is None else st.ack_rtt_s * 1e3,
                    "measured_hz": self.measured_hz(st.spec.name), "low": st.low}
                    for st in self.streams},
                "origin": {"state": self.origin_state if self.origin_wanted else "off",
                           "lat_e7": None if self.origin_e7 is None else self.origin_e7[0],
                           "lon_e7": None if self.origin_e7 is None else self.origin_e7[1],
                           "alt_mm_msl": None if self.origin_e7 is None else self.origin_e7[2]}}

    def summary(self) -> str:
        """One line: the target and each stream's state and measured rate."""
        if self.target is None:
            return "no autopilot heard"
        parts = []
        for st in self.streams:
            hz = self.measured_hz(st.spec.name)
            parts.append(f"{st.spec.name} {st.state}"
                         + (f" {hz:.0f}/{st.spec.rate_hz:g}Hz" if math.isfinite(hz) else ""))
        origin = f"; origin {self.origin_state}" if self.origin_wanted else ""
        return (f"{self.target[0]}/{self.target[1]} {'up' if self.connected else 'LOST'}: "
                + (", ".join(parts) or "no streams asked") + origin
                + f"; reboots {self.counters.reboots}")
