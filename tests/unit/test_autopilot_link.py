"""Autopilot profiles (config checks and defaults) and the autopilot link's state machine
on simulated time (no sockets: messages built with pymavlink, times handed in)."""
from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from kns_service.autopilot import AutopilotConfig, AutopilotLink, StreamRatesConfig, stream_plan
from kns_service.config import OutputConfig, parse_config_text
from kns_service.configschema import ConfigError
from kns_service.mavlink_out import MavlinkOutput

G = mavlink
BASE = """
[[input]]
name = "fc"
url = "udp:127.0.0.1:14550"
fc = true
"""


def cfg_of(autopilot: str = "", output: str = ""):
    return parse_config_text(BASE + f"[output]\n{output}\n[autopilot]\n{autopilot}\n")


# --- profiles --------------------------------------------------------------------------
@pytest.mark.parametrize("profile, output, key, expected", [
    ("ardupilot", 'odometry_frame = "LOCAL_NED"', "output.odometry_frame", "expected one of 'LOCAL_FRD'"),
    ("ardupilot", "mavlink1 = true", "output.mavlink1", "expected false"),
    ("px4", 'estimator_type = "GPS"', "output.estimator_type", "'VISION', 'VIO'"),
    ("px4", 'estimator_type = "GPS_INS"', "output.estimator_type", "got 'GPS_INS'"),
    ("px4", 'estimator_type = "LIDAR"', "output.estimator_type", "got 'LIDAR'"),
    ("px4", 'estimator_type = "AUTOPILOT"', "output.estimator_type", "got 'AUTOPILOT'"),
    ("px4", "gps_input_rate_hz = 5.0", "output.gps_input_rate_hz", "PX4 does not ingest GPS_INPUT; expected 0"),
    # the FC link fuses 'gnss': with GPS1_TYPE=14 that is our own GPS_INPUT coming back
    ("ardupilot", "gps_input_rate_hz = 5.0", "output.gps_input_rate_hz", "KNS's own GPS_INPUT, fused again"),
])
def test_profile_rejects_what_its_autopilot_would_drop(profile, output, key, expected):
    with pytest.raises(ConfigError) as exc:
        cfg_of(f'profile = "{profile}"', output)
    assert f"config key '{key}'" in str(exc.value) and expected in str(exc.value)


def test_profile_defaults_and_explicit_keys():
    ap = cfg_of('profile = "ardupilot"').output
    assert (ap.odometry_frame, ap.odometry_rate_hz, ap.estimator_status_rate_hz) == ("LOCAL_FRD", 30.0, 1.0)
    px4 = cfg_of('profile = "px4"').output
    assert (px4.odometry_frame, px4.estimator_type, px4.gps_input_rate_hz) == ("LOCAL_NED", "VISION", 0.0)
    px4 = cfg_of('profile = "px4"', 'odometry_frame = "LOCAL_FRD"\nodometry_rate_hz = 40.0\n'
                 'estimator_type = "VIO"').output
    assert (px4.odometry_frame, px4.odometry_rate_hz, px4.estimator_type) == ("LOCAL_FRD", 40.0, "VIO")
    # generic: today's keys as written, whatever they are
    gen = cfg_of("", 'odometry_frame = "LOCAL_NED"\nestimator_type = "GPS"\ngps_input_rate_hz = 5.0').output
    assert (gen.odometry_frame, gen.estimator_type, gen.gps_input_rate_hz) == ("LOCAL_NED", "GPS", 5.0)
    assert cfg_of().output == OutputConfig()
    with pytest.raises(ConfigError, match="config key 'autopilot.profile': expected one of 'generic'"):
        cfg_of('profile = "betaflight"')


def test_origin_default_follows_the_profile():
    assert cfg_of('profile = "ardupilot"').autopilot.origin_wanted(0.0)
    assert not cfg_of('profile = "ardupilot"').autopilot.origin_wanted(5.0)     # KNS is its GPS
    assert not cfg_of('profile = "px4"').autopilot.origin_wanted(0.0)
    assert cfg_of('profile = "px4"\nset_origin = true').autopilot.origin_wanted(0.0)


def test_stream_plan_follows_the_fc_link_kinds():
    ap = AutopilotConfig()
    plan = {s.name: s.rate_hz for s in stream_plan(ap, ("imu", "radar", "doppler"), 200.0, True)}
    assert plan == {"HIGHRES_IMU": 200.0, "DISTANCE_SENSOR": 10.0, "OPTICAL_FLOW": 10.0,
                    "SYSTEM_TIME": 1.0, "TIMESYNC": 1.0}
    ap = AutopilotConfig(imu_message="SCALED_IMU2", streams=StreamRatesConfig(imu_hz=50.0, system_time_hz=0.0))
    plan = stream_plan(ap, ("imu", "gnss"), 200.0, False)
    assert [(s.name, s.msg_id, s.rate_hz) for s in plan] == [
        ("SCALED_IMU2", G.MAVLINK_MSG_ID_SCALED_IMU2, 50.0), ("GPS_RAW_INT", G.MAVLINK_MSG_ID_GPS_RAW_INT, 5.0)]
    assert stream_plan(AutopilotConfig(request_streams=False), ("imu",), 100.0, True) == []


# --- the link on simulated time -----------------------------------------------------------
class Fc:
    """Builds the autopilot's messages (system 1, component 1)."""

    def __init__(self, sysid=1, compid=1):
        self.mav = G.MAVLink(None, srcSystem=sysid, srcComponent=compid)

    def _decoded(self, msg):
        return G.MAVLink(None).parse_char(msg.pack(self.mav))

    def heartbeat(self, autopilot=G.MAV_AUTOPILOT_ARDUPILOTMEGA, type_=G.MAV_TYPE_QUADROTOR):
        return self._decoded(self.mav.heartbeat_encode(type_, autopilot, 0, 0, 0))

    def ack(self, command, result, target=(1, 191)):
        return self._decoded(self.mav.command_ack_encode(command, result, 0, 0, *target))

    def system_time(self, boot_s):
        return self._decoded(self.mav.system_time_encode(0, int(boot_s * 1e3)))

    def imu(self):
        return self._decoded(self.mav.highres_imu_encode(0, *[0.0] * 13, 0))


def decode(frames):
    parser = G.MAVLink(None)
    return [parser.parse_char(f) for f in frames]


def no_origin_yet(link, fc, t_s):
    """The link's first command, the request for the autopilot's origin, refused: the
    autopilot has none yet (as ArduPilot answers before its EKF has an origin)."""
    (req,) = decode(link.poll(t_s))
    assert (req.command, req.param1) == (G.MAV_CMD_REQUEST_MESSAGE, G.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
    assert link.origin_pending(t_s)
    link.on_message(fc.ack(req.command, G.MAV_RESULT_FAILED), t_s + 0.01)
    assert not link.origin_pending(t_s + 0.01) and link.origin_state == "waiting"


def tick(link, fc, t_s, origin=None):
    """A HEARTBEAT at ``t_s``, then the frames the link sends then."""
    link.on_message(fc.heartbeat(), t_s)
    return decode(link.poll(t_s, origin))


def make_link(streams=("imu",), notices=None, **kw):
    cfg = AutopilotConfig(ack_timeout_s=1.0, command_retries=2, heartbeat_timeout_s=3.0,
                          rate_window_s=2.0, **kw)
    plan = stream_plan(cfg, streams, 100.0, False)
    out = MavlinkOutput(OutputConfig())
    got = notices if notices is not None else []
    return AutopilotLink(cfg, plan, out, origin_wanted=True,
                         on_notice=lambda sev, text: got.append((sev, text))), got


def test_one_command_in_flight_acks_matched_and_retries_bounded():
    link, notices = make_link()
    fc = Fc()
    assert link.poll(0.0) == []                          # nothing before the autopilot is heard
    link.on_message(Fc(1, 190).heartbeat(G.MAV_AUTOPILOT_INVALID, G.MAV_TYPE_GCS), 0.0)   # a GCS
    assert link.target is None
    link.on_message(fc.heartbeat(), 0.0)
    assert link.target == (1, 1)
    no_origin_yet(link, fc, 0.05)
    (cmd,) = decode(link.poll(0.1))
    assert (cmd.command, cmd.param1, cmd.param2, cmd.confirmation) == (
        G.MAV_CMD_SET_MESSAGE_INTERVAL, G.MAVLINK_MSG_ID_HIGHRES_IMU, 1e4, 0)
    assert link.poll(0.5) == []                          # waiting for its ack
    link.on_message(fc.ack(G.MAV_CMD_DO_SET_HOME, G.MAV_RESULT_ACCEPTED), 0.55)      # not it
    link.on_message(fc.ack(cmd.command, G.MAV_RESULT_ACCEPTED, target=(9, 9)), 0.56)  # not to us
    assert link.counters.unexpected_acks == 2
    link.on_message(fc.ack(cmd.command, G.MAV_RESULT_IN_PROGRESS), 0.6)              # keep waiting
    assert tick(link, fc, 1.5) == []
    link.on_message(fc.ack(cmd.command, G.MAV_RESULT_ACCEPTED), 1.7)
    assert link.streams[0].state == "accepted" and link.streams[0].ack_rtt_s == pytest.approx(1.1)
    (cmd,) = tick(link, fc, 1.8)                         # the next stream: SYSTEM_TIME
    assert cmd.param1 == G.MAVLINK_MSG_ID_SYSTEM_TIME
    retries = [tick(link, fc, t) for t in (2.9, 4.0)]
    assert [r[0].confirmation for r in retries] == [1, 2]
    assert tick(link, fc, 5.1) == [] and link.streams[1].state == "no_ack"
    assert link.counters.no_ack == 1 and link.counters.retries == 2
    assert notices[-1] == ("warning", "KNS: no ack for SYSTEM_TIME at 1 Hz after 3 tries")


def test_refusal_low_rate_and_reboot_by_boot_time():
    link, notices = make_link(boot_grace_s=0.0)   # an autopilot up for long (no SYSTEM_TIME)
    fc = Fc()
    link.on_message(fc.heartbeat(), 0.0)
    no_origin_yet(link, fc, 0.0)
    (cmd,) = decode(link.poll(0.0))
    link.on_message(fc.ack(cmd.command, G.MAV_RESULT_ACCEPTED), 0.01)
    (cmd,) = decode(link.poll(0.1))
    link.on_message(fc.ack(cmd.command, G.MAV_RESULT_UNSUPPORTED), 0.11)
    assert link.streams[1].state == "refused"
    assert notices[-1] == ("notice", "KNS: SYSTEM_TIME at 1 Hz refused (UNSUPPORTED)")
    # HIGHRES_IMU at 40 Hz of the 100 asked: below min_imu_rate_hz (50): an error, once
    t = 0.1
    while t < 5.0:
        t = round(t + 0.025, 3)
        link.on_message(fc.imu(), t)
        if round(t * 1000) % 100 == 0:
            tick(link, fc, t)
    assert link.measured_hz("HIGHRES_IMU") == pytest.approx(40.0, rel=0.05)
    lows = [n for n in notices if "HIGHRES_IMU" in n[1]]
    assert lows == [("error", "KNS: HIGHRES_IMU 40/100 Hz: too slow to navigate")]
    assert link.counters.rates_low == 1
    # boot time going back: every stream asked again, the origin re-sent
    link.on_message(fc.system_time(500.0), 5.0)
    link.on_message(fc.system_time(500.9), 5.9)                 # jitter-free, forward: nothing
    assert link.counters.reboots == 0
    link.on_message(fc.system_time(0.2), 6.0)
    assert link.counters.reboots == 1 and link.counters.sessions == 2
    assert [st.state for st in link.streams] == ["pending", "pending"]
    no_origin_yet(link, fc, 6.0)                               # asked again: it rebooted
    (cmd,) = decode(link.poll(6.05))
    assert cmd.param1 == G.MAVLINK_MSG_ID_HIGHRES_IMU and cmd.confirmation == 0


def test_a_refused_imu_message_falls_back_to_the_next():
    # GIVEN a board without HIGHRES_IMU (ArduPilot builds it only above 1 MB of flash)
    link, notices = make_link(streams=("imu",))
    fc = Fc()
    link.on_message(fc.heartbeat(), 0.0)
    no_origin_yet(link, fc, 0.0)
    asked = []
    for t in (0.1, 0.2, 0.3):
        (cmd,) = decode(link.poll(t))
        asked.append((int(cmd.param1), cmd.param2))
        link.on_message(fc.ack(cmd.command, G.MAV_RESULT_UNSUPPORTED), t + 0.01)
    # THEN it asks RAW_IMU, then SCALED_IMU, at the same rate, and says so; the last refusal
    # is an error (no IMU from the autopilot)
    assert asked == [(G.MAVLINK_MSG_ID_HIGHRES_IMU, 1e4), (G.MAVLINK_MSG_ID_RAW_IMU, 1e4),
                     (G.MAVLINK_MSG_ID_SCALED_IMU, 1e4)]
    assert [st.spec.name for st in link.streams][0] == "SCALED_IMU"
    assert link.counters.imu_fallbacks == 2
    assert ("warning", "KNS: HIGHRES_IMU at 100 Hz refused (UNSUPPORTED); asking RAW_IMU instead") in notices
    assert notices[-1] == ("error", "KNS: SCALED_IMU at 100 Hz refused (UNSUPPORTED)")


def test_origin_once_then_after_reboot_and_echo_confirms():
    link, notices = make_link(streams=(), set_home=True)      # home only when asked (default off)
    fc = Fc()
    link.on_message(fc.heartbeat(), 0.0)
    no_origin_yet(link, fc, 0.05)
    frames = decode(link.poll(0.1))
    assert [f.get_type() for f in frames] == ["COMMAND_LONG"]          # SYSTEM_TIME request only
    link.on_message(fc.ack(G.MAV_CMD_SET_MESSAGE_INTERVAL, G.MAV_RESULT_ACCEPTED), 0.15)
    origin = (math.radians(47.1234567), math.radians(8.7654321), 432.1)
    (o,) = decode(link.poll(0.2, origin))
    assert o.get_type() == "SET_GPS_GLOBAL_ORIGIN"
    assert (o.target_system, o.latitude, o.longitude, o.altitude) == (1, 471234567, 87654321, 432100)
    (home,) = decode(link.poll(0.3, origin))
    assert home.command == G.MAV_CMD_DO_SET_HOME and (home.x, home.y) == (471234567, 87654321)
    link.on_message(fc.ack(G.MAV_CMD_DO_SET_HOME, G.MAV_RESULT_ACCEPTED), 0.35)
    # no echo: re-sent after ack_timeout_s, at most command_retries times, then "unconfirmed"
    sent = [f for t in (0.5, 1.3, 2.4, 3.5, 4.6, 5.7) for f in tick(link, fc, t, origin)]
    assert len(sent) == 2 and link.origin_state == "unconfirmed"
    echo = fc._decoded(fc.mav.gps_global_origin_encode(471234567, 87654321, 432100, 0))
    link.on_message(echo, 5.8)
    assert link.origin_state == "confirmed" and link.counters.origin_confirmed == 1
    assert tick(link, fc, 6.0, origin) == []                             # once is enough
    assert decode(link.poll(9.5, origin)) == []                          # heartbeat lost
    frames = [f.get_type() for f in tick(link, fc, 10.1, origin)]        # back: a reboot
    assert frames == ["COMMAND_LONG", "SET_GPS_GLOBAL_ORIGIN"]
    assert link.counters.origin_sent == 4 and link.counters.heartbeat_lost == 1
    assert any("reboot (heartbeat back after 4.1 s)" in n[1] for n in notices)


def test_the_autopilots_own_origin_is_adopted_not_overwritten():
    # GIVEN an autopilot that has an origin already (its EKF, or a KNS before a restart)
    link, notices = make_link(streams=())
    fc = Fc()
    assert link.poll(0.0) == [] and link.origin_pending(0.0)   # not heard yet: outputs wait
    assert not link.origin_pending(3.5)                   # ... at most heartbeat_timeout_s
    link.on_message(fc.heartbeat(), 0.0)
    (req,) = decode(link.poll(0.05))
    assert req.param1 == G.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN and link.origin_pending(0.05)
    # WHEN it answers the request with it
    link.on_message(fc.ack(req.command, G.MAV_RESULT_ACCEPTED), 0.06)
    link.on_message(fc._decoded(fc.mav.gps_global_origin_encode(471234567, 87654321, 432100, 0)), 0.07)
    # THEN it is KNS's origin, and ours is never sent
    assert link.origin_state == "adopted" and not link.origin_pending(0.07)
    lat, lon, h = link.adopted_origin
    assert (math.degrees(lat), math.degrees(lon), h) == pytest.approx((47.1234567, 8.7654321, 432.1))
    ours = (math.radians(47.2), math.radians(8.8), 500.0)
    sent = [f.get_type() for t in (0.2, 1.3, 2.4) for f in tick(link, fc, t, ours)]
    assert "SET_GPS_GLOBAL_ORIGIN" not in sent and link.counters.origin_sent == 0
    assert notices[-1] == ("info", "KNS: using the autopilot's origin 47.1234567 8.7654321 432.1 m")
    # and the output frame takes it: a change after outputs went out bumps reset_counter
    out = MavlinkOutput(OutputConfig())
    out.origin, out.ever_valid = ours, True
    assert out.adopt_origin(link.adopted_origin) and out.origin == link.adopted_origin
    assert out.reset_bumps == 1
    pinned = MavlinkOutput(OutputConfig(origin=(47.0, 8.0, 400.0)))
    assert not pinned.adopt_origin(link.adopted_origin)            # a configured origin stays


# --- the core's test ratios (what ESTIMATOR_STATUS reports) ---------------------------------
def test_fusion_core_reports_fresh_test_ratios_only():
    from drivers.samples import GnssFix, ImuSample
    from kns_service.fusion import TEST_RATIO_MAX_AGE_S, FusionCore
    from kns_service.nav.earth import OMEGA_IE_RADPS, gravity_scalar_mps2

    fusion = parse_config_text(BASE + "[fusion]\nimu_rate_hz = 20.0\n[fusion.alignment]\nstatic_s = 1.0\n"
                               "heading_source = 'config'\n").fusion
    core, dt, lat = FusionCore(fusion), 0.05, math.radians(47.0)
    w = (OMEGA_IE_RADPS * math.cos(lat), 0.0, -OMEGA_IE_RADPS * math.sin(lat))
    f = (0.0, 0.0, -gravity_scalar_mps2(lat, 500.0))
    ratios = {}
    for k in range(1, 400):
        t = k * dt
        core.push(ImuSample(t_device_s=t, t_rx_s=t, source="imu", omega_b_radps=w, f_b_mps2=f,
                            dt_s=dt if k > 1 else None), t)
        if k % 4 == 0 and t < 10.0:
            core.push(GnssFix(t_device_s=t, t_rx_s=t, source="gnss", lat_rad=lat, lon_rad=math.radians(8.0),
                              h_m=500.0, v_ned_mps=(0.0, 0.0, 0.0), sigma_h_m=1.0, sigma_v_m=2.0,
                              sigma_vel_mps=0.2, fix_type=3, ready=True, t_valid_s=t), t)
        if k in (180, 398):
            ratios[k] = core.solution().test_ratios
    vel, pos_h, pos_v, hagl = ratios[180]                 # GNSS fused just now: finite, not rejected
    assert 0.0 <= vel < 1.0 and 0.0 <= pos_h < 1.0 and pos_v == pos_h and math.isnan(hagl)
    assert 398 * dt - 10.0 > TEST_RATIO_MAX_AGE_S and all(math.isnan(r) for r in ratios[398])


def _stream_imu_from_boot(system_time: bool):
    """An autopilot heard at its boot (with SYSTEM_TIME from 1 s, or none) streaming
    HIGHRES_IMU at 40 of the 100 Hz asked for 14 s; (notices at 10.5 s, all notices)."""
    link, notices = make_link(streams=("imu",), boot_grace_s=10.0)
    fc = Fc()
    link.on_message(fc.heartbeat(), 0.0)
    if system_time:
        link.on_message(fc.system_time(1.0), 0.0)
    no_origin_yet(link, fc, 0.0)
    for cmd in decode(link.poll(0.0)):
        link.on_message(fc.ack(cmd.command, G.MAV_RESULT_ACCEPTED), 0.01)
    t, early = 0.0, None
    while t < 14.0:
        t = round(t + 0.025, 3)
        link.on_message(fc.imu(), t)
        if round(t * 1000) % 100 == 0:
            for cmd in tick(link, fc, t):
                link.on_message(fc.ack(cmd.command, G.MAV_RESULT_ACCEPTED), t)
        if system_time and round(t * 1000) % 1000 == 0:
            link.on_message(fc.system_time(1.0 + t), t)
        if t == 10.5:
            early = list(notices)
    return early, notices


def test_rates_are_not_judged_while_the_autopilot_boots():
    # GIVEN an autopilot heard right at its boot (SYSTEM_TIME 1 s), streaming HIGHRES_IMU at
    # 40 of the 100 Hz asked (ArduCopter SITL: 64 of 200 Hz in its first 2 s, issue 17)
    early, notices = _stream_imu_from_boot(system_time=True)
    # THEN nothing is said while a window begins in its first 10 s of uptime
    assert not [n for n in early if "HIGHRES_IMU" in n[1]], early
    # AND once the windows lie after them, the low rate is reported as usual
    assert [n for n in notices if "HIGHRES_IMU" in n[1]] == [
        ("error", "KNS: HIGHRES_IMU 40/100 Hz: too slow to navigate")]


def test_rates_are_not_judged_before_the_autopilot_says_its_uptime():
    # GIVEN an autopilot heard at its boot whose SYSTEM_TIME has not come yet, streaming
    # HIGHRES_IMU (ArduCopter SITL 2 s after its first HEARTBEAT, issue 17)
    early, notices = _stream_imu_from_boot(system_time=False)
    # THEN nothing is said within boot_grace_s of its first HEARTBEAT
    assert not [n for n in early if "HIGHRES_IMU" in n[1]], early
    # AND after it the low rate is reported (it may never send SYSTEM_TIME)
    assert [n for n in notices if "HIGHRES_IMU" in n[1]] == [
        ("error", "KNS: HIGHRES_IMU 40/100 Hz: too slow to navigate")]
