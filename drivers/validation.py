"""Physical plausibility limits applied to every decoded sample before it leaves a codec."""

from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.counters import Counters, Reason
from drivers.samples import (AttitudeReference, DopplerVelocity, GnssFix, ImuSample, RadarAltitude, Sample,
                             TimeSync)

G0_MPS2 = 9.80665  # standard gravity


@dataclass(frozen=True, slots=True)
class Limits:
    """Per-axis full-scale and range limits, SI units; a sample beyond them is rejected."""

    max_f_mps2: float = 50.0 * G0_MPS2
    max_omega_radps: float = math.radians(2000.0)
    max_imu_dt_s: float = 1.0
    min_fix_type: int = 3  # MAVLink GPS_FIX_TYPE (3: 3D fix)
    min_gnss_h_m: float = -1_000.0
    max_gnss_h_m: float = 50_000.0
    max_gnss_speed_mps: float = 1_000.0
    max_radar_height_m: float = 20_000.0
    max_doppler_speed_mps: float = 1_000.0


# plain loops: these run on every field of every sample (1 kHz of IMU), where a generator
# under all() costs several times more
def _finite(*values: float | None) -> bool:
    isfinite = math.isfinite
    for v in values:
        if v is not None and not isfinite(v):
            return False
    return True


def _within(limit: float, *values: float | None) -> bool:
    for v in values:
        if v is not None and not abs(v) <= limit:
            return False
    return True


def _check_imu(s: ImuSample, lim: Limits) -> Reason | None:
    dt = s.dt_s
    if s.dtheta_b_rad is not None and s.dv_b_mps is not None:
        if not _finite(dt, *s.dtheta_b_rad, *s.dv_b_mps):
            return Reason.NON_FINITE
        if dt is None or not 0.0 < dt <= lim.max_imu_dt_s:
            return Reason.OUT_OF_RANGE
        ok = _within(lim.max_omega_radps * dt, *s.dtheta_b_rad) and _within(lim.max_f_mps2 * dt, *s.dv_b_mps)
        return None if ok else Reason.OUT_OF_RANGE
    if s.omega_b_radps is not None and s.f_b_mps2 is not None:
        if not _finite(dt, *s.omega_b_radps, *s.f_b_mps2):
            return Reason.NON_FINITE
        ok = _within(lim.max_omega_radps, *s.omega_b_radps) and _within(lim.max_f_mps2, *s.f_b_mps2)
        return None if ok else Reason.OUT_OF_RANGE
    return Reason.OUT_OF_RANGE


def _check_gnss(s: GnssFix, lim: Limits) -> Reason | None:
    v = s.v_ned_mps or ()
    if not _finite(s.lat_rad, s.lon_rad, s.h_m, s.h_msl_m, s.sigma_h_m, s.sigma_v_m, s.sigma_vel_mps, *v):
        return Reason.NON_FINITE
    ok = (
        abs(s.lat_rad) <= math.pi / 2
        and abs(s.lon_rad) <= math.pi
        and (s.h_m is None or lim.min_gnss_h_m <= s.h_m <= lim.max_gnss_h_m)
        and _within(lim.max_gnss_speed_mps, *v)
        and all(x is None or x >= 0.0 for x in (s.sigma_h_m, s.sigma_v_m, s.sigma_vel_mps))
    )
    return None if ok else Reason.OUT_OF_RANGE


def _check_radar(s: RadarAltitude, lim: Limits) -> Reason | None:
    if not math.isfinite(s.height_m):
        return Reason.NON_FINITE
    return None if 0.0 <= s.height_m <= lim.max_radar_height_m else Reason.OUT_OF_RANGE


def _check_doppler(s: DopplerVelocity, lim: Limits) -> Reason | None:
    if not _finite(s.vx_a_mps, s.vz_a_mps):
        return Reason.NON_FINITE
    return None if _within(lim.max_doppler_speed_mps, s.vx_a_mps, s.vz_a_mps) else Reason.OUT_OF_RANGE


def _check_attitude(s: AttitudeReference, lim: Limits) -> Reason | None:
    angles = (s.roll_rad, s.pitch_rad, s.yaw_rad)
    if not _finite(*angles):
        return Reason.NON_FINITE
    return None if all(abs(a) <= 2.0 * math.pi for a in angles) else Reason.OUT_OF_RANGE


def check(sample: Sample, lim: Limits) -> Reason | None:
    """Reason to reject ``sample`` under ``lim``, or None if it passes.

    The fix type is checked on every GNSS fix; numeric checks only on samples the sender
    marks valid (an invalid sample is passed on unchecked, see ``drivers.samples``).
    """
    if isinstance(sample, GnssFix) and sample.fix_type < lim.min_fix_type:
        return Reason.FIX_TOO_LOW
    if not sample.valid or isinstance(sample, TimeSync):
        return None
    if isinstance(sample, ImuSample):
        return _check_imu(sample, lim)
    if isinstance(sample, GnssFix):
        return _check_gnss(sample, lim)
    if isinstance(sample, RadarAltitude):
        return _check_radar(sample, lim)
    if isinstance(sample, AttitudeReference):
        return _check_attitude(sample, lim)
    return _check_doppler(sample, lim)


def admit(samples: list[Sample], sample: Sample, lim: Limits, counters: Counters) -> None:
    """Append ``sample`` to ``samples`` if it passes ``check``; count the verdict per source."""
    reason = check(sample, lim)
    if reason is None:
        samples.append(sample)
        counters.accept(sample.source)
    else:
        counters.reject(sample.source, reason)


class StuckDetector:
    """Frozen sensor outputs: a measurement repeated bit for bit more than ``max_repeats``
    times in a row. Real GNSS velocities and Doppler velocities carry noise well above
    their resolution, so an exact repetition means a stuck device or a stale buffer
    re-sent (a GNSS velocity of exactly zero is a receiver's static hold and passes).
    Checked per source on valid samples: GNSS velocity (NED, m/s), Doppler
    velocity (antenna axes, m/s) and radar height (m, with a longer run: the height
    repeats at its centimetre resolution in level flight)."""

    def __init__(self, max_repeats: int = 3, max_height_repeats: int = 20) -> None:
        self.max_repeats, self.max_height_repeats = max_repeats, max_height_repeats
        self._last: dict[tuple[str, str], object] = {}
        self._runs: dict[tuple[str, str], int] = {}

    def _key(self, s: Sample):
        if not s.valid:
            return None, 0
        if isinstance(s, GnssFix):             # zero: a receiver's static hold, not stuck
            return (s.v_ned_mps if s.v_ned_mps and any(s.v_ned_mps) else None), self.max_repeats
        if isinstance(s, DopplerVelocity):
            return (s.vx_a_mps, s.vz_a_mps), self.max_repeats
        if isinstance(s, RadarAltitude):
            return s.height_m, self.max_height_repeats
        return None, 0

    def stuck(self, s: Sample) -> bool:
        """Whether ``s`` repeats its source's value more than the allowed run."""
        value, limit = self._key(s)
        if value is None:
            return False
        key = (s.source, type(s).__name__)     # one MAVLink message may carry two kinds
        run = self._runs.get(key, 0) + 1 if self._last.get(key) == value else 0
        self._last[key], self._runs[key] = value, run
        return run > limit
