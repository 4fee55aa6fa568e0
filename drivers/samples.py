"""Typed samples: the one interface between the drivers and the daemon.

Every sample carries
- ``t_device_s``: the sender's own clock, s (as the message reports it);
- ``t_rx_s``: the receive time on the injected monotonic clock, s;
- ``source``: ``"<link>/<MESSAGE>"`` (MAVLink messages with an instance field add
  ``":<id>"``, e.g. ``"fc/HIGHRES_IMU:0"``);
- ``valid``: the sender's own validity verdict. A sample with ``valid=False`` carries
  no usable measurement: its numbers are the raw decoded values, unchecked, and must
  not be fused (they are passed on so that the daemon sees a live but unhealthy sensor).

Body frame ``b`` is FRD, navigation frame NED, antenna frame ``a`` (x forward, z right).
"""

from __future__ import annotations

from dataclasses import dataclass

Vec3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True, kw_only=True)
class SampleBase:
    """Fields common to every sample."""

    t_device_s: float
    t_rx_s: float
    source: str
    valid: bool = True


@dataclass(frozen=True, slots=True, kw_only=True)
class ImuSample(SampleBase):
    """Inertial sample: increments over ``dt_s`` (SINS block) or mean rates (MAVLink).

    Exactly one pair is set: (``dtheta_b_rad``, ``dv_b_mps``) or (``omega_b_radps``,
    ``f_b_mps2``). ``dt_s`` is the increment interval, or for rates the device-time step
    since the previous sample of this source (None for the first one).
    ``status`` holds the device's fault bits (0 = healthy).
    """

    dtheta_b_rad: Vec3 | None = None
    dv_b_mps: Vec3 | None = None
    omega_b_radps: Vec3 | None = None
    f_b_mps2: Vec3 | None = None
    dt_s: float | None = None
    status: int = 0


@dataclass(frozen=True, slots=True, kw_only=True)
class GnssFix(SampleBase):
    """GNSS position/velocity fix, WGS-84.

    ``h_m`` is ellipsoidal height; where the message carries only MSL height it is
    ``h_msl_m`` plus the codec's configured geoid undulation. ``v_ned_mps`` is None when
    no velocity was reported; its down component is None when not measured (speed and
    course only). Sigmas are the receiver's 1-sigma accuracy estimates (horizontal per
    axis, vertical, speed), None when absent. ``fix_type`` follows MAVLink GPS_FIX_TYPE
    (0 no GPS, 1 no fix, 2 2D, 3 3D, 4 DGPS, 5 RTK float, 6 RTK fixed). ``ready``: the
    receiver is up with a time-tagged solution of at least 2D; ``valid``: the receiver
    marks the solution good. ``t_valid_s`` is the time of validity in the receiver's time
    scale (see docs/protocols.md per message). ``spoofing_state``: the receiver's own
    spoofing detection (u-blox NAV-STATUS spoofDetState: 0 unknown or off, 1 none, 2
    indicated, 3 multiple indications); ``jamming_state``: its jamming monitor (u-blox
    MON-RF jammingState: 0 unknown, 1 ok, 2 warning, 3 critical); None: not reported.
    """

    lat_rad: float
    lon_rad: float
    h_m: float | None
    h_msl_m: float | None = None
    v_ned_mps: tuple[float, float, float | None] | None = None
    sigma_h_m: float | None = None
    sigma_v_m: float | None = None
    sigma_vel_mps: float | None = None
    fix_type: int = 0
    num_sats: int | None = None
    ready: bool = False
    t_valid_s: float | None = None
    spoofing_state: int | None = None
    jamming_state: int | None = None


@dataclass(frozen=True, slots=True, kw_only=True)
class RadarAltitude(SampleBase):
    """Geometric height above ground from the radar altimeter, m."""

    height_m: float


@dataclass(frozen=True, slots=True, kw_only=True)
class DopplerVelocity(SampleBase):
    """Horizontal ground velocity in antenna axes, m/s: ``vx_a_mps`` forward, ``vz_a_mps`` right.

    ``quality`` is the sender's quality figure (0..255, 0 = no measurement).
    """

    vx_a_mps: float
    vz_a_mps: float
    quality: int = 255


@dataclass(frozen=True, slots=True, kw_only=True)
class AttitudeReference(SampleBase):
    """The autopilot's own attitude estimate (MAVLink ATTITUDE): roll, pitch, yaw (rad) of
    the body FRD frame in NED, at ``t_device_s`` (its time_boot_ms). KNS aligns in motion
    from it; it is never fused as a measurement."""

    roll_rad: float
    pitch_rad: float
    yaw_rad: float


@dataclass(frozen=True, slots=True, kw_only=True)
class BaroPressure(SampleBase):
    """A barometer's static pressure (MAVLink SCALED_PRESSURE / SCALED_PRESSURE2:
    ``press_abs`` hPa, ``temperature`` cdegC) at ``t_device_s`` (its time_boot_ms); Pa, degC."""

    pressure_pa: float
    temperature_c: float | None = None


@dataclass(frozen=True, slots=True, kw_only=True)
class TimeSync(SampleBase):
    """MAVLink TIMESYNC: ``tc1_ns`` (0 in a request) and ``ts1_ns``, ns.

    In a request from the peer ``ts1_ns`` is the peer's clock; in a reply to our request
    ``tc1_ns`` is the peer's clock and ``ts1_ns`` echoes ours. ``t_device_s`` is the
    peer's clock in both cases.
    """

    tc1_ns: int
    ts1_ns: int


Sample = (ImuSample | GnssFix | RadarAltitude | DopplerVelocity | AttitudeReference | BaroPressure
          | TimeSync)
