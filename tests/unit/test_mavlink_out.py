"""MAVLink outputs: ODOMETRY frames, quaternion and body velocity, covariance packing and
the Euler Jacobian, quiet while invalid with a reset bump on resumption, rates, HEARTBEAT,
STATUSTEXT chunks, GPS_INPUT time."""
from __future__ import annotations

import math
import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from kns_service.config import OutputConfig
from kns_service.fusion import NavSolution
from kns_service.mavlink_out import (MavlinkOutput, euler_from_psi_jacobian, from_upper_triangle,
                                     gps_week_time, quat_to_dcm, upper_triangle)
from kns_service.nav.attitude import dcm_to_euler, euler_to_dcm, euler_to_quat, rotvec_to_dcm
from kns_service.nav.earth import radii_m

LAT0, LON0, H0 = math.radians(56.3), math.radians(44.0), 150.0


def _solution(**kw) -> NavSolution:
    euler = kw.pop("euler", (0.05, -0.1, math.radians(120.0)))
    q = tuple(map(float, euler_to_quat(np.array(euler))))
    r_n, r_e = radii_m(LAT0)
    base = dict(
        t_s=100.0, mode="gnss", valid=True, lat_rad=LAT0 + 30.0 / (r_n + H0),
        lon_rad=LON0 + 40.0 / ((r_e + H0) * math.cos(LAT0)), h_m=H0 + 10.0,
        v_n_mps=(30.0, 40.0, -2.0), q_nb=q, euler_rad=euler, omega_b_radps=(0.01, -0.02, 0.03),
        cov_pos_ned_m2=np.diag([4.0, 9.0, 16.0]) + 0.5 * (np.eye(3)[[1, 0, 2]] * [1, 1, 0]),
        cov_vel_ned_m2ps2=np.diag([0.01, 0.02, 0.03]), cov_att_rad2=np.diag([1e-6, 2e-6, 1e-4]),
        reset_counter=3, quality=87, tau_gnss_s=1.1)
    base.update(kw)
    return NavSolution(**base)


def _decode(frames):
    mav = mavlink.MAVLink(None)
    return [m for f in frames for m in mav.parse_buffer(f) or []]


def _out(**kw) -> MavlinkOutput:
    return MavlinkOutput(OutputConfig(origin=(56.3, 44.0, 150.0), **kw), wall_clock=lambda: 1.7e9)


def test_odometry_frames_position_quaternion_velocity():
    out = _out(odometry_frame="LOCAL_NED", estimator_type="VISION")
    sol = _solution()
    (m,) = _decode(out.frames(sol, ["ODOMETRY"], 100_000_000))
    assert (m.frame_id, m.child_frame_id) == (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD)
    assert m.estimator_type == mavlink.MAV_ESTIMATOR_TYPE_VISION
    assert m.get_srcComponent() == 191 and m.time_usec == 100_000_000
    assert (m.x, m.y, m.z) == pytest.approx((30.0, 40.0, -10.0), abs=1e-3)
    assert m.q == pytest.approx(sol.q_nb, abs=1e-6)
    C_nb = quat_to_dcm(sol.q_nb)
    assert (m.vx, m.vy, m.vz) == pytest.approx(tuple(C_nb.T @ np.array(sol.v_n_mps)), abs=1e-5)
    assert (m.rollspeed, m.pitchspeed, m.yawspeed) == pytest.approx(sol.omega_b_radps, abs=1e-7)
    assert m.reset_counter == 3 and m.quality == 87


def test_local_frd_frame_is_turned_by_its_heading():
    sol = _solution()
    north = _decode(_out(odometry_frame="LOCAL_FRD").frames(sol, ["ODOMETRY"], 1))[0]
    assert north.frame_id == mavlink.MAV_FRAME_LOCAL_FRD
    assert (north.x, north.y, north.z) == pytest.approx((30.0, 40.0, -10.0), abs=1e-3)
    east = _decode(_out(odometry_frame="LOCAL_FRD", frd_heading_deg=90.0).frames(sol, ["ODOMETRY"], 1))[0]
    assert (east.x, east.y, east.z) == pytest.approx((40.0, -30.0, -10.0), abs=1e-3)
    yaw = math.atan2(2 * (east.q[0] * east.q[3] + east.q[1] * east.q[2]),
                     1 - 2 * (east.q[2] ** 2 + east.q[3] ** 2))
    assert yaw == pytest.approx(math.radians(30.0), abs=1e-6)
    assert (east.vx, east.vy) == pytest.approx((north.vx, north.vy), abs=1e-6)   # body frame


def test_covariances_are_symmetric_positive_definite_and_complete():
    out = _out()
    sol = _solution()
    (m,) = _decode(out.frames(sol, ["ODOMETRY"], 1))
    P = from_upper_triangle(m.pose_covariance)
    V = from_upper_triangle(m.velocity_covariance)
    for M in (P, V):
        assert np.allclose(M, M.T) and np.linalg.eigvalsh(M).min() > 0
    assert P[:3, :3] == pytest.approx(sol.cov_pos_ned_m2, rel=1e-6)
    J = euler_from_psi_jacobian(sol.euler_rad)
    assert P[3:, 3:] == pytest.approx(J @ sol.cov_att_rad2 @ J.T, rel=1e-5)
    assert V[3, 3] == pytest.approx(0.005 ** 2, rel=1e-5)
    assert V[0, 0] > 0.01 and V[:3, :3].trace() > np.trace(sol.cov_vel_ned_m2ps2)  # + attitude share


def test_unestimated_blocks_and_held_heading():
    out = _out()
    nan = np.full((3, 3), np.nan)
    (m,) = _decode(out.frames(_solution(cov_pos_ned_m2=nan), ["ODOMETRY"], 1))
    assert math.isnan(m.pose_covariance[0])                  # MAVLink: unknown
    held = np.diag([1e-6, 1e-6, 0.0])                        # heading held while unknown
    (m,) = _decode(out.frames(_solution(cov_att_rad2=held), ["ODOMETRY"], 1))
    P = from_upper_triangle(m.pose_covariance)
    assert P[5, 5] == pytest.approx(math.pi ** 2, rel=1e-6) and np.linalg.eigvalsh(P).min() > 0


def test_upper_triangle_order():
    M = np.arange(36.0).reshape(6, 6)
    M = M + M.T
    u = upper_triangle(M)
    assert len(u) == 21 and u[:6] == list(M[0]) and u[6] == M[1, 1] and u[-1] == M[5, 5]
    assert np.array_equal(from_upper_triangle(u), M)


@pytest.mark.parametrize("euler", [(0.1, 0.2, 2.0), (-0.4, 0.6, -1.0), (0.0, 0.0, 0.0)])
def test_euler_jacobian_against_finite_rotations(euler):
    J = euler_from_psi_jacobian(euler)
    C = euler_to_dcm(np.array(euler))
    h = 1e-6
    for k in range(3):
        psi = np.zeros(3)
        psi[k] = h
        e2 = dcm_to_euler(rotvec_to_dcm(psi) @ C)            # rotate about NED axis k
        d = (e2 - np.array(euler) + np.pi) % (2 * np.pi) - np.pi
        assert d / h == pytest.approx(J[:, k], abs=1e-5)


def test_quiet_while_invalid_and_reset_bump_on_resuming():
    out = _out()
    assert len(out.frames(_solution(), ["ODOMETRY", "GLOBAL_POSITION_INT"], 1)) == 2
    assert out.frames(_solution(valid=False), ["ODOMETRY", "GLOBAL_POSITION_INT"], 2) == []
    assert out.frames(_solution(valid=False), ["ODOMETRY"], 3) == []
    (m,) = _decode(out.frames(_solution(), ["ODOMETRY"], 4))
    assert m.reset_counter == 4                              # the core's 3 + one resumption
    assert out.counters.suppressed_invalid == 2 and out.counters.quiet_episodes == 1
    (m,) = _decode(out.frames(_solution(reset_counter=255), ["ODOMETRY"], 5))
    assert m.reset_counter == 0                              # uint8 wraps


def test_stream_rates_phase_locked_with_jitter(rng):
    out = _out(odometry_rate_hz=50.0, global_position_rate_hz=10.0)
    t = np.arange(0.0, 10.0, 0.005) + rng.normal(0.0, 3e-4, 2000)      # IMU at 200 Hz
    counts = {"ODOMETRY": 0, "GLOBAL_POSITION_INT": 0}
    for x in t:
        for n in out.due(float(x)):
            counts[n] = counts.get(n, 0) + 1
    assert counts["ODOMETRY"] == pytest.approx(500, abs=2)
    assert counts["GLOBAL_POSITION_INT"] == pytest.approx(100, abs=1)
    assert "GPS_INPUT" not in counts


def test_global_position_gps_input_estimator_status():
    out = _out(geoid_undulation_m=10.0)
    sol = _solution()
    gp, gi, es = _decode(out.frames(sol, ["GLOBAL_POSITION_INT", "GPS_INPUT", "ESTIMATOR_STATUS"], 2_500_000))
    assert gp.lat == round(math.degrees(sol.lat_rad) * 1e7) and gp.alt == round((sol.h_m - 10.0) * 1e3)
    assert gp.relative_alt == 10_000 and (gp.vx, gp.vy, gp.vz) == (3000, 4000, -200)
    assert gp.hdg == 12000 and gp.time_boot_ms == 2500
    assert gi.fix_type == 3 and gi.alt == pytest.approx(sol.h_m - 10.0, abs=1e-3)
    assert gi.horiz_accuracy == pytest.approx(math.sqrt(6.5), rel=1e-5)
    assert gi.vert_accuracy == pytest.approx(4.0, rel=1e-5)
    assert (gi.time_week, gi.time_week_ms) == gps_week_time(1.7e9) and gi.satellites_visible == 10
    assert es.flags & mavlink.ESTIMATOR_POS_HORIZ_ABS and es.pos_horiz_accuracy == pytest.approx(math.sqrt(6.5), rel=1e-5)


def test_gps_week_time():
    # 2024-01-01T00:00:00Z = GPS week 2295, Monday 00:00 UTC = 86418 s into the week
    assert gps_week_time(1704067200.0) == (2295, 86418000)


def test_heartbeat_statustext_timesync():
    out = _out()
    (hb,) = _decode([out.heartbeat("gnss", True)])
    assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID)
    assert hb.get_srcComponent() == 191 and hb.custom_mode == 2
    assert hb.system_status == mavlink.MAV_STATE_ACTIVE
    assert _decode([out.heartbeat(None, False)])[0].system_status == mavlink.MAV_STATE_BOOT
    (short,) = _decode(out.statustext("KNS gnss->rvs", "warning"))
    assert short.text == "KNS gnss->rvs" and short.severity == mavlink.MAV_SEVERITY_WARNING
    long = "KNS gnss->inertial: GNSS absent or invalid > 3 s, no RVS; quality falling"
    chunks = _decode(out.statustext(long, "warning"))
    assert len(chunks) == 2 and chunks[0].id == chunks[1].id != 0
    assert [c.chunk_seq for c in chunks] == [0, 1] and "".join(c.text for c in chunks) == long
    (ts,) = _decode([out.timesync(0, 123456789)])
    assert (ts.tc1, ts.ts1) == (0, 123456789)


def test_estimator_status_carries_the_test_ratios():
    out = _out(estimator_status_rate_hz=1.0)
    (m,) = _decode(out.frames(_solution(test_ratios=(0.25, 1.5, 1.5, math.nan)), ["ESTIMATOR_STATUS"], 0))
    assert (m.vel_ratio, m.pos_horiz_ratio, m.pos_vert_ratio) == pytest.approx((0.25, 1.5, 1.5))
    assert m.hagl_ratio == 0.0 and m.mag_ratio == 0.0 and m.tas_ratio == 0.0     # not run / not measured
    assert m.pos_horiz_accuracy == pytest.approx(math.sqrt(6.5), rel=1e-6)


def test_quiet_while_too_uncertain_then_resumes_with_a_bump():
    out = _out(max_sigma_h_m=5.0)                        # the solution's sigma_h: sqrt(6.5) = 2.55 m
    assert len(out.frames(_solution(), ["ODOMETRY"], 0)) == 1
    wide = _solution(cov_pos_ned_m2=np.diag([36.0, 36.0, 16.0]))
    assert not out.usable(wide) and out.frames(wide, ["ODOMETRY", "GLOBAL_POSITION_INT"], 0) == []
    assert out.counters.quiet_episodes == 1
    (m,) = _decode(out.frames(_solution(), ["ODOMETRY"], 0))
    assert m.reset_counter == 4                          # the core's 3, plus the resumption
    assert _out().usable(wide)                           # 0 = no limit
