"""The fusion core for one vehicle: the one input gate of the daemon, ``kns replay`` and
the tests. Samples enter in valid-time order through :meth:`FusionCore.push` with their
time on the fusion timeline; :meth:`FusionCore.solution` gives the navigation solution.
Pure: no I/O, no clock reads (time is what the caller hands in); a terrain grid file,
when configured, is read once at construction."""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field, replace

import numpy as np

from drivers.samples import AttitudeReference, BaroPressure, DopplerVelocity, GnssFix, ImuSample, RadarAltitude

from .aiding.baro import BaroControl
from .aiding.drag import DragControl
from .aiding.gnss import GnssEpoch
from .aiding.ground import REST_SPEED_MPS, GroundHeight
from .aiding.gnss_control import GnssControl
from .aiding.heading import HeadingControl
from .aiding.sideslip import SideslipControl
from .aiding.zupt import ZuptControl
from .aiding.rvs_control import RvsControl
from .aiding.spoofing import SpoofMonitor, independent_aid
from .aiding.terrain import FlatTerrain, GridTerrain
from .aiding.yaw_gsf import TiltFilter, YawGsf, YawGsfConfig, yaw_of, yaw_rotation
from .configschema import param
from .modes import ModeConfig, ModeController
from .nav import calibration, earth
from .nav.alignment import gyrocompass, level
from .nav.attitude import euler_to_quat, quat_mul, quat_normalize, quat_to_dcm, quat_to_euler
from .nav.earth import G0_MPS2
from .nav.filter import FilterConfig, NavFilter
from .nav.strapdown import NavState, RateIntegrator
from .rollback import History

TEST_RATIO_MAX_AGE_S = 5.0        # fusion-timeline s: an older test ratio is not reported
_NO_RATIOS = (float("nan"),) * 4
IMU_GAP_RATE_RADPS = 0.1        # body-rate change an IMU gap may hide (1 sigma), rad/s
IMU_GAP_ACCEL_MPS2 = 3.0        # specific-force change an IMU gap may hide (1 sigma), m/s^2
IMU_GAP_PERIODS = 5.0           # an IMU interval over this many nominal periods is a gap
IMU_INTERVAL_TOLERANCE = 0.5    # periods: a timeline advance this far from the sample's
                                # own interval replaces it (lost or late samples)
RECEIVER_SPOOFING_STATES = (2, 3)   # u-blox spoofDetState: spoofing indicated, multiple
INCONSISTENT_NOTICE_S = 10.0    # fusion s an update stays inconsistent before it is announced
# this many divergence resets (GnssControl: GNSS rejected in a row with a good fix) within
# this many fusion s: the position/velocity resets did not help, the attitude is wrong
REALIGN_DIVERGENCES = 2
REALIGN_DIVERGENCE_WINDOW_S = 30.0
# ... and the tilt disagrees with the tilt monitor (an independent tilt filter beside the
# navigation filter) by more than this many sigmas of the two together: a divergence
# from anything else (a slow IMU in a manoeuvre, a bad receiver) is not re-aligned
REALIGN_TILT_SIGMAS = 4.0
TILT_MONITOR_PERIOD_S = 0.02    # the monitor levels on increments summed to this (CPU: 50 Hz)
# what an inconsistent update scales in the reported covariance (h, v: horizontal and
# vertical position; vel; att); one not listed scales all four
INCONSISTENCY_SCALES = {"radar_alt": ("v",), "gnss_pos": ("h", "v")}
ROLLBACK_SNAPSHOT_S = 5.0       # fusion s between the snapshots a rollback restores
# the re-run blocks the daemon's fusion loop: at most this many IMU samples back (about
# 0.8 s of CPU here, benchmarks/bench_rollback.py; the health watchdog's stall limit is 2 s)
ROLLBACK_MAX_IMU_SAMPLES = 6000
# what a rollback does not restore (FusionCore._nav_state)
NOT_ROLLED_BACK = frozenset({"cfg", "prior", "warm_started", "modes", "counters", "notices",
                             "headings", "spoof", "terrain", "reset_counter", "_spoof_seen",
                             "_history", "_announced", "_inconsistent_since"})


@dataclass(frozen=True)
class AlignmentConfig:
    """Initial alignment of the INS."""

    static_s: float = param(30.0, min=1.0, max=600.0, unit="s",
                            doc="stationary levelling window")
    heading_source: str = param("gnss", choices=("config", "gyrocompass", "gnss", "autopilot"),
                                doc="gnss = in motion, from GNSS velocity (the yaw "
                                    "estimator); autopilot = the autopilot's yaw (ATTITUDE: "
                                    "its compass) at the moment of alignment, with "
                                    "autopilot_heading_sigma_deg (from GNSS velocity in "
                                    "motion when there is none)")
    heading_deg: float = param(0.0, min=-360.0, max=360.0, unit="deg",
                               doc="initial heading when heading_source = config")
    heading_sigma_deg: float = param(3.0, min=0.01, max=180.0, unit="deg")
    max_rate_dps: float = param(1.0, min=0.01, unit="deg/s",
                                doc="stationarity: largest gyro rate in the window")
    max_accel_dev_mps2: float = param(0.3, min=0.01, unit="m/s^2",
                                      doc="stationarity: largest | |f| - g | in the window")
    max_still_speed_mps: float = param(0.5, min=0.0, unit="m/s",
                                       doc="stationarity: a fresh GNSS fix no faster than this")
    position: tuple[float, float, float] | None = param(
        None, doc="initial [lat_deg, lon_deg, h_m]; default: the first GNSS fix")
    in_motion: str = param("autopilot", choices=("autopilot", "own", "off"),
                           doc="a vehicle already moving: autopilot = aligns at once from "
                               "the autopilot's attitude (ATTITUDE) and a GNSS fix (e.g. "
                               "the daemon restarted in flight), without a fresh ATTITUDE "
                               "as own; own = levelled in motion by the tilt filter, the "
                               "heading per heading_source (the yaw estimator unless "
                               "autopilot); off = waits for a stationary window")
    autopilot_tilt_sigma_deg: float = param(2.0, min=0.01, max=90.0, unit="deg",
                                            doc="1-sigma of the autopilot's roll and pitch")
    autopilot_heading_sigma_deg: float = param(5.0, min=0.01, max=180.0, unit="deg",
                                               doc="1-sigma of the autopilot's yaw")
    reference_max_age_s: float = param(0.5, min=0.0, max=10.0, unit="s",
                                       doc="in-motion alignment: the attitude and the fix "
                                           "at most this old (fusion s)")
    gsf: YawGsfConfig = param(default_factory=YawGsfConfig)


@dataclass(frozen=True)
class TerrainConfig:
    """Ground under the radar altimeter: flat, or an ESRI ASCII grid (docs/terrain.md)."""

    elevation_m: float = param(0.0, min=-500.0, max=9000.0, unit="m",
                               doc="flat terrain, ellipsoidal height")
    grid_file: str | None = param(None, doc="path of an ESRI ASCII grid; overrides flat")

    def build(self):
        if self.grid_file:
            return GridTerrain.from_esri_ascii(self.grid_file)
        return FlatTerrain(self.elevation_m)


@dataclass(frozen=True)
class FusionConfig:
    """Everything the fusion core needs."""

    filter: FilterConfig = param(default_factory=FilterConfig)
    terrain: TerrainConfig = param(default_factory=TerrainConfig)
    modes: ModeConfig = param(default_factory=ModeConfig)
    alignment: AlignmentConfig = param(default_factory=AlignmentConfig)
    imu_rate_hz: float = param(100.0, min=10.0, max=2000.0, unit="Hz",
                               doc="nominal IMU rate (filter tuning and gap detection)")
    imu_gap_bridge_s: float = param(3.0, min=0.0, max=30.0, unit="s",
                                    doc="an IMU gap up to this long is bridged by holding "
                                        "the rates of the sample after it; GNSS is then "
                                        "re-acquired (reset) at its next valid fix")


@dataclass(frozen=True)
class NavSolution:
    """The navigation solution at ``t_s`` (fusion timeline). Covariances in NED (m^2,
    (m/s)^2) and of psi_n (rad^2); NaN where the state does not estimate them.
    ``test_ratios``: the latest innovation test ratios (NIS / gate threshold; > 1 means
    rejected) of (velocity: GNSS or Doppler, else the rotor-drag model; horizontal
    position: GNSS; vertical position: GNSS (the same 3-D update); height above ground:
    radar), each NaN when that update has not run in the last ``TEST_RATIO_MAX_AGE_S``.
    ``age_s``: how much older than a consumer expects the data behind the solution are (the
    transport's delay and the daemon's lag beyond ``output.age_tolerance_s``; fusion-timeline
    s; :func:`aged` has grown its covariance by what may happen meanwhile).
    ``gnss_spoofed``: the spoofing monitor suspects the receiver (GNSS refused)."""

    t_s: float
    mode: str
    valid: bool
    lat_rad: float
    lon_rad: float
    h_m: float
    v_n_mps: tuple[float, float, float]
    q_nb: tuple[float, float, float, float]
    euler_rad: tuple[float, float, float]
    omega_b_radps: tuple[float, float, float]
    cov_pos_ned_m2: np.ndarray
    cov_vel_ned_m2ps2: np.ndarray
    cov_att_rad2: np.ndarray
    reset_counter: int
    quality: int
    tau_gnss_s: float
    test_ratios: tuple[float, float, float, float] = _NO_RATIOS
    age_s: float = 0.0
    gnss_spoofed: bool = False


def quality_from_sigma(sigma_h_m: float) -> int:
    """0-100: 100 at 1 m horizontal 1-sigma, 67 at 10 m, 33 at 100 m, 0 at 1 km."""
    if not math.isfinite(sigma_h_m):
        return 0
    return min(max(round(100.0 * (1.0 - math.log10(max(sigma_h_m, 1.0)) / 3.0)), 0), 100)


def aged(sol: NavSolution, age_s: float, accel_sigma_mps2: float) -> NavSolution:
    """``sol`` handed over ``age_s`` (s) after its valid time, to a consumer that takes it as
    current: the position covariance grows by ``(v age)(v age)^T + (a age^2 / 2)^2 I``
    (NED, m^2), the velocity covariance by ``(a age)^2 I`` and the attitude covariance by
    ``(|omega| age)^2 I`` (rad^2), ``a = accel_sigma_mps2`` being the acceleration unknown
    meanwhile; ``quality`` follows the grown horizontal sigma."""
    if not age_s > 0.0:
        return sol
    v = np.asarray(sol.v_n_mps) * age_s
    eye = np.eye(3)
    c_pos = sol.cov_pos_ned_m2 + np.outer(v, v) + (0.5 * accel_sigma_mps2 * age_s**2) ** 2 * eye
    c_vel = sol.cov_vel_ned_m2ps2 + (accel_sigma_mps2 * age_s) ** 2 * eye
    c_att = sol.cov_att_rad2 + (float(np.linalg.norm(sol.omega_b_radps)) * age_s) ** 2 * eye
    sigma_h = float(np.sqrt(max(c_pos[0, 0] + c_pos[1, 1], 0.0) / 2.0))
    return replace(sol, cov_pos_ned_m2=c_pos, cov_vel_ned_m2ps2=c_vel, cov_att_rad2=c_att,
                   quality=min(sol.quality, quality_from_sigma(sigma_h)), age_s=age_s)


@dataclass
class _AlignWindow:
    f_sum: np.ndarray = field(default_factory=lambda: np.zeros(3))
    w_sum: np.ndarray = field(default_factory=lambda: np.zeros(3))
    t_sum: float = 0.0
    restarts: int = 0


class FusionCore:
    """INS + Kalman filter + mode logic for one vehicle."""

    def __init__(self, cfg: FusionConfig, prior: dict | None = None):
        """``prior``: a stored calibration (:mod:`kns_service.nav.calibration`) set into
        the filter at alignment (a warm start); None: the configured priors."""
        self.cfg = cfg
        self.prior = prior
        self.warm_started: list[str] = []
        self.modes = ModeController(cfg.modes)
        self.filter: NavFilter | None = None
        self.gnss: GnssControl | None = None
        self.t_s: float | None = None
        self.reset_counter = 0
        self._imu_rate_samples = True      # the IMU gives rates, not increments (SamplingError)
        self.counters = {"imu": 0, "imu_gap": 0, "imu_gap_bridged": 0, "imu_interval_fixed": 0, "imu_invalid": 0, "gnss": 0,
                         "gnss_invalid": 0, "gnss_before_align": 0, "rvs": 0,
                         "rvs_invalid": 0, "rvs_before_align": 0, "drag": 0, "sideslip": 0,
                         "heading": 0, "heading_fused": 0, "baro": 0, "baro_fused": 0,
                         "zupt": 0,
                         "time_uncertain": 0, "inconsistent_spells": 0,
                         "spoofing_detections": 0, "rollbacks": 0, "realignments": 0}
        self.terrain = cfg.terrain.build()
        self.rvs: RvsControl | None = None
        self.drag: DragControl | None = None
        self.sideslip: SideslipControl | None = None
        self.heading: HeadingControl | None = None
        self.baro: BaroControl | None = None
        self.zupt: ZuptControl | None = None
        self.ground: GroundHeight | None = None      # under the first alignment
        self._rates: dict[str, RateIntegrator] = {}
        self._align = _AlignWindow()
        self._position0 = None
        if cfg.alignment.position is not None:
            lat, lon, h = cfg.alignment.position
            self._position0 = (np.radians(lat), np.radians(lon), float(h))
        self._last_omega_b = np.zeros(3)
        self._last_gnss_resets = 0
        self._reference: tuple[float, AttitudeReference] | None = None   # autopilot's, fusion s
        self._fix: tuple[float, GnssFix] | None = None     # the latest valid fix before alignment
        self._inconsistent_since: dict[str, float] = {}    # update name -> fusion s
        self._announced: set[str] = set()
        # (fusion time s, severity, text): what the daemon logs and announces
        self.notices: list[tuple[float, str, str]] = []
        # the in-motion alignment (levelling and the yaw estimator), while it is needed
        g = cfg.alignment.gsf
        self._gsf: YawGsf | None = YawGsf(g, TiltFilter(g)) if cfg.alignment.in_motion != "off" else None
        self._last_speed: tuple[float, float, float] | None = None   # fusion s, m/s, m/s^2
        self._last_v: tuple[float, np.ndarray] | None = None   # fusion s, NED velocity m/s
        self._divergences: list[float] = []       # fusion s of the recent divergence resets
        # the tilt monitor: levelling beside the aligned filter (the re-alignment's check)
        self._tilt_monitor: TiltFilter | None = None
        self._monitor_sum = [np.zeros(3), np.zeros(3), 0.0]   # dtheta, dv, dt not yet pushed
        # where each heading came from: {"t_s", "source", "yaw_deg", "sigma_deg"}
        self.headings: list[dict] = []
        sp = cfg.filter.spoofing
        horizon_s = min(sp.rollback_max_s, ROLLBACK_MAX_IMU_SAMPLES / cfg.imu_rate_hz)
        self._history = (History(horizon_s, ROLLBACK_SNAPSHOT_S)
                         if sp.enabled and horizon_s > 0 else None)

    # --- the input gate -------------------------------------------------------------
    def push(self, sample, t_valid_s: float) -> None:
        """One sample at its valid time on the fusion timeline: IMU samples in increasing
        time, an aiding sample possibly behind the last IMU sample (a late arrival: its
        measurement model reads the INS history at its time)."""
        h = self._history
        if h is not None and self.filter is not None:
            if isinstance(sample, ImuSample) and h.due(t_valid_s):
                h.snapshot(t_valid_s, self._nav_state(), self._shared())
            h.record(sample, t_valid_s)
        self._dispatch(sample, t_valid_s)
        if self.filter is not None:
            self._note_spoofing(t_valid_s)

    def _dispatch(self, sample, t_valid_s: float) -> None:
        """One sample to its handler (push, and a rollback's re-run)."""
        if isinstance(sample, ImuSample):
            self._push_imu(sample, t_valid_s)
        else:
            if isinstance(sample, GnssFix):
                self._push_gnss(sample, t_valid_s)
            elif isinstance(sample, (RadarAltitude, DopplerVelocity)):
                self._push_rvs(sample, t_valid_s)
            elif isinstance(sample, AttitudeReference):
                if sample.valid:
                    self._reference = (t_valid_s, sample)
                    self._push_heading(sample, t_valid_s)
            elif isinstance(sample, BaroPressure):
                self._push_baro(sample, t_valid_s)
            if self.filter is not None:
                self._note_consistency()
        if self.t_s is not None:
            self.modes.tick(self.t_s)

    # --- the rollback at a spoofing detection ------------------------------------------
    def _nav_state(self) -> dict:
        """The attributes a rollback restores: the navigation state (filter, aiding
        controls, alignment machinery), not what was said (modes, notices, counters,
        headings), the configuration, the terrain or the spoofing monitor."""
        return {k: v for k, v in vars(self).items() if k not in NOT_ROLLED_BACK}

    def _shared(self) -> dict:
        """Objects a snapshot shares with the live core (deepcopy memo)."""
        return {id(o): o for o in (self.spoof, self.terrain, self.cfg)}

    def _roll_back(self, t_s: float) -> None:
        """A detection at ``t_s``: the navigation state of the latest snapshot before GNSS
        was last known clean (SpoofMonitor.clean_until_s; at most ``spoofing.rollback_max_s``
        and ROLLBACK_MAX_IMU_SAMPLES back) is restored and every sample pushed since
        re-run, GNSS refused by the monitor: the spoof's pull leaves the solution. A
        position step: ``reset_counter`` counts it; announced with how far the solution
        moved. A re-run that re-aligned the attitude is not kept (nothing is rolled back)."""
        got = self._history.before(float(self.spoof.clean_until_s[0]), self._shared())
        if got is None:
            return
        t_snap, state, samples = got
        self.spoof.rolled_back()
        before, current = self.solution(), self._nav_state()
        monitor = self.spoof
        live = (self.modes, self.counters, self.notices, self.headings, self._history,
                self._spoof_seen)
        self.modes = copy.deepcopy(self.modes)            # what the re-run says is not said
        self.counters, self.notices, self.headings = dict(self.counters), [], list(self.headings)
        self._history = None
        vars(self).update(state)
        for t, sample in samples:
            self._dispatch(sample, t)
        realigned = self.filter is None or self.spoof is not monitor   # _start: a new one
        self.spoof = monitor
        (self.modes, self.counters, self.notices, self.headings, self._history,
         self._spoof_seen) = live
        if realigned:
            vars(self).update(current)
            return
        self._history.clear()
        self.counters["rollbacks"] += 1
        after = self.solution()
        if after is None or before is None:
            return
        self.reset_counter += 1
        d = earth.position_error_ned_m(np.array([after.lat_rad]), np.array([after.lon_rad]),
                                       np.array([after.h_m]), np.array([before.lat_rad]),
                                       np.array([before.lon_rad]), np.array([before.h_m]))[0]
        self.notices.append((t_s, "warning", (
            f"rolled back to {t_snap:.1f} s, when GNSS was last known clean, and re-ran "
            f"{t_s - t_snap:.0f} s of the other sensors without GNSS: the solution moved "
            f"{float(np.hypot(d[0], d[1])):.1f} m")))

    def _push_heading(self, r: AttitudeReference, t_s: float) -> None:
        """The autopilot's yaw as a heading measurement (aiding.heading), once the INS
        heading is initialised."""
        if self.heading is None or self.filter is None or self.gnss.heading_pending[0]:
            return
        self.counters["heading"] += 1
        if self.heading.push(self.filter, t_s, r.roll_rad, r.pitch_rad, r.yaw_rad):
            self.counters["heading_fused"] += 1

    def _push_baro(self, s: BaroPressure, t_s: float) -> None:
        """A barometric pressure (aiding.baro), once aligned."""
        self.counters["baro"] += 1
        if self.baro is None or self.filter is None or not s.valid:
            return
        if self.baro.push(self.filter, t_s, s.source, s.pressure_pa):
            self.counters["baro_fused"] += 1

    def _increments(self, s: ImuSample):
        """(dtheta_b rad, dv_b m/s, dt s) over the sample's own interval, or None (the first
        sample of a rate source, or no usable interval). Rate samples are integrated
        trapezoidally; after a gap (an interval over 5 nominal periods) by holding the
        sample's rates, and the integration restarts."""
        if s.dtheta_b_rad is not None:
            return np.asarray(s.dtheta_b_rad), np.asarray(s.dv_b_mps), float(s.dt_s)
        dt = s.dt_s
        if dt is None or not (0.0 < dt <= IMU_GAP_PERIODS / self.cfg.imu_rate_hz):
            self._rates.pop(s.source, None)
            if dt is None or dt <= 0.0:
                return None
            return np.asarray(s.omega_b_radps) * dt, np.asarray(s.f_b_mps2) * dt, dt
        integ = self._rates.get(s.source)
        if integ is None:
            integ = self._rates[s.source] = RateIntegrator()
        dth, dv = integ.push(s.omega_b_radps, s.f_b_mps2, dt)
        return dth, dv, dt

    def _imu_gap(self, gap_s: float) -> bool:
        """Count an IMU gap of ``gap_s`` s; whether it is to be bridged. A bridged gap adds
        to the covariance what holding the rates may have missed, and GNSS is re-acquired
        (reset) at its next valid fix: the INS coasted unobserved. A longer gap may have
        hidden any rotation: the vehicle is aligned again (:meth:`_realign`)."""
        self.counters["imu_gap"] += 1
        if self.filter is None:
            self._align = _AlignWindow(restarts=self._align.restarts + 1)
            return False
        if gap_s > self.cfg.imu_gap_bridge_s:
            self._realign(self.t_s, f"IMU gap of {gap_s:.1f} s (bridged up to "
                                    f"{self.cfg.imu_gap_bridge_s:g} s)")
            return False
        self.gnss.request_reacquire()
        self.counters["imu_gap_bridged"] += 1
        L = self.filter.layout
        for block, sigma in (("psi", IMU_GAP_RATE_RADPS * gap_s),
                             ("dv", IMU_GAP_ACCEL_MPS2 * gap_s),
                             ("dv_h", IMU_GAP_ACCEL_MPS2 * gap_s),
                             ("dr", 0.5 * IMU_GAP_ACCEL_MPS2 * gap_s ** 2)):
            if block in L:
                self.filter.inflate(block, sigma)
        return True

    def time_uncertain(self, sigma_t_s: float) -> None:
        """The timeline may be off by ``sigma_t_s`` (s, 1 sigma; after a clock restart):
        the position covariance grows by what that much time error does at the current
        speed, the velocity's by the IMU-gap acceleration over it."""
        self.counters["time_uncertain"] += 1
        if self.filter is None or not sigma_t_s > 0.0:
            return
        speed = float(np.linalg.norm(self.filter.ins.state.v_n_mps[0]))
        L = self.filter.layout
        for block, sigma in (("dr", speed * sigma_t_s), ("dv", IMU_GAP_ACCEL_MPS2 * sigma_t_s),
                             ("dv_h", IMU_GAP_ACCEL_MPS2 * sigma_t_s)):
            if block in L:
                self.filter.inflate(block, sigma)

    def _push_imu(self, s: ImuSample, t_s: float) -> None:
        """One IMU sample. The INS integrates the time the timeline advanced since the
        previous sample: when that differs from the sample's own interval by over half a
        period (samples lost or rejected before it, or a late predecessor) the sample's
        increments are scaled to it (its rates held over the time that passed); an advance
        over 5 nominal periods is a gap (:meth:`_imu_gap`)."""
        if not s.valid:
            self.counters["imu_invalid"] += 1
            return
        prev_t_s = self.t_s
        self._imu_rate_samples = s.dtheta_b_rad is None      # rates (MAVLink), not increments
        inc = self._increments(s)
        self.t_s = t_s
        if inc is None:
            return
        dth, dv, dt = inc
        period_s = 1.0 / self.cfg.imu_rate_hz
        advance_s = dt if prev_t_s is None else t_s - prev_t_s
        if advance_s > IMU_GAP_PERIODS * period_s and not self._imu_gap(advance_s):
            return
        if advance_s > 0.0 and abs(advance_s - dt) > IMU_INTERVAL_TOLERANCE * period_s:
            self.counters["imu_interval_fixed"] += 1
            dth, dv, dt = dth * (advance_s / dt), dv * (advance_s / dt), advance_s
        self.counters["imu"] += 1
        self._last_omega_b = dth / dt
        if self._gsf is not None:
            self._gsf.push_imu(dth, dv, dt, *self._speed_for_levelling(t_s))
        if self._tilt_monitor is not None and self.filter is not None:
            acc = self._monitor_sum
            acc[0], acc[1], acc[2] = acc[0] + dth, acc[1] + dv, acc[2] + dt
            if acc[2] >= TILT_MONITOR_PERIOD_S - 1e-9:
                self._tilt_monitor.push(acc[0], acc[1], acc[2], *self._speed_for_levelling(t_s))
                self._monitor_sum = [np.zeros(3), np.zeros(3), 0.0]
        if self.filter is None:
            self._accumulate_alignment(dth, dv, dt, t_s)
            return
        self.filter.propagate(dth[None], dv[None], dt)
        self.filter.t_s = t_s
        st, still = self.filter.ins.state, self._imu_still(dth / dt, dv / dt)
        self.ground.push(float(st.h_m[0]), still, at_rest=(
            still and (self.modes.mode == "gnss" or self.baro is not None)
            and float(np.linalg.norm(st.v_n_mps[0])) <= REST_SPEED_MPS))
        # the drag model maps body to NED velocity: not before the heading is known
        if (self.drag is not None and not self.gnss.heading_pending[0]
                and self.drag.push(self.filter, dv, dt, height_aided=self.modes.mode == "gnss")):
            self.counters["drag"] += 1
            self._note_consistency()
        if (self.sideslip is not None and not self.gnss.heading_pending[0]
                and self.sideslip.push(self.filter, dt)):
            self.counters["sideslip"] += 1
            self._note_consistency()
        if self.zupt is not None and self.zupt.push(
                self.filter, dth, dv, dt,
                height_aided=self.modes.mode == "gnss" or self.baro is not None):
            self.counters["zupt"] += 1

    def _accumulate_alignment(self, dth, dv, dt, t_s) -> None:
        a = self.cfg.alignment
        w, f = dth / dt, dv / dt
        fix = self._fix
        # moving: the IMU says so, or a fresh fix does (steady cruise looks still to an IMU)
        gnss_moving = (fix is not None and t_s - fix[0] <= a.reference_max_age_s
                       and np.hypot(*fix[1].v_ned_mps[:2]) > a.max_still_speed_mps)
        moving = gnss_moving or not self._imu_still(w, f)
        if moving:
            if self._align.t_sum > 0:
                self._align = _AlignWindow(restarts=self._align.restarts + 1)
            if a.in_motion != "off" and gnss_moving:       # not on IMU noise alone
                self._align_in_motion(t_s)
            return
        w = self._align
        w.f_sum += dv
        w.w_sum += dth
        w.t_sum += dt
        if w.t_sum >= a.static_s and self._position0 is not None:
            self._start_levelled(w.f_sum / w.t_sum, w.w_sum / w.t_sum, t_s)

    def _imu_still(self, w_b, f_b) -> bool:
        """Whether one sample's rate ``w_b`` (rad/s) and specific force ``f_b`` (m/s^2)
        are those of a vehicle at rest (|w| and | |f| - g | within the alignment's limits)."""
        a = self.cfg.alignment
        return (math.sqrt(w_b.dot(w_b)) <= math.radians(a.max_rate_dps)
                and abs(math.sqrt(f_b.dot(f_b)) - G0_MPS2) <= a.max_accel_dev_mps2)

    def _fresh(self, item, t_s: float):
        """The sample of a (fusion s, sample) pair at most ``reference_max_age_s`` old."""
        if item is None or t_s - item[0] > self.cfg.alignment.reference_max_age_s:
            return None
        return item[1]

    def _align_in_motion(self, t_s: float) -> None:
        """Align a moving vehicle (no stillness to level in), at a fresh GNSS fix: from the
        autopilot's attitude (``in_motion = "autopilot"``, when fresh), else levelled by
        the tilt filter with the autopilot's yaw (``heading_source = "autopilot"``, when
        fresh) or the yaw estimator's once it has converged."""
        a = self.cfg.alignment
        ref, fix = self._fresh(self._reference, t_s), self._fresh(self._fix, t_s)
        if fix is None:
            return
        self._position0 = (fix.lat_rad, fix.lon_rad, fix.h_m)    # where it is now
        v = fix.v_ned_mps
        v_n = (v[0], v[1], v[2] or 0.0)
        if ref is not None and a.in_motion == "autopilot":
            q = euler_to_quat(np.array([ref.roll_rad, ref.pitch_rad, ref.yaw_rad]))
            how = "in motion: the autopilot's attitude, a GNSS fix's position and velocity"
            self._start(q, t_s, v_n, np.radians(a.autopilot_tilt_sigma_deg),
                        np.radians(a.autopilot_heading_sigma_deg), how, "autopilot")
            return
        g = self._gsf
        if g is None or not g.tilt.levelled:
            return
        sigma_tilt = np.radians(a.gsf.tilt_sigma_deg)
        if ref is not None and a.heading_source == "autopilot":
            q = quat_normalize(quat_mul(yaw_rotation(ref.yaw_rad - yaw_of(g.tilt.q_nb)),
                                        g.tilt.q_nb))
            self._start(q, t_s, v_n, sigma_tilt, np.radians(a.autopilot_heading_sigma_deg),
                        "in motion: levelled by the tilt filter, the autopilot's heading",
                        "autopilot")
        elif g.converged():
            self._start(g.attitude(), t_s, v_n, sigma_tilt, g.yaw()[1],
                        "in motion: levelled by the tilt filter, heading from the yaw "
                        "estimator (GNSS velocity)", "yaw estimator")

    def _start_levelled(self, f_b, w_b, t_s) -> None:
        """Start at rest, levelled from the mean specific force ``f_b`` and rate ``w_b``
        (body, m/s^2, rad/s) of the stationary window; the heading per heading_source
        (the autopilot's yaw when fresh; else, like ``gnss``, left to the yaw estimator)."""
        a = self.cfg.alignment
        roll, pitch = level(f_b)
        sigma, source = np.radians(a.heading_sigma_deg), a.heading_source
        ref = self._fresh(self._reference, t_s)
        if source == "gyrocompass":
            yaw, sigma, how = float(gyrocompass(f_b, w_b)), None, "levelled, gyrocompass heading"
        elif source == "config":
            yaw, how = np.radians(a.heading_deg), "levelled, configured heading"
        elif source == "autopilot" and ref is not None:
            yaw, sigma = ref.yaw_rad, np.radians(a.autopilot_heading_sigma_deg)
            how = f"levelled, the autopilot's heading {np.degrees(yaw) % 360.0:.1f} deg"
        else:
            yaw, sigma, source = 0.0, np.pi, "gnss"
            how = "levelled, heading from GNSS velocity in motion (the yaw estimator)"
        q = euler_to_quat(np.array([roll, pitch, yaw]))
        self._start(q, t_s, (0.0, 0.0, 0.0), None, sigma, how, source, f_b=f_b, w_b=w_b)

    def _start(self, q_nb, t_s, v_n, sigma_tilt, sigma_heading, how: str, heading_source: str,
               f_b=None, w_b=None) -> None:
        """Start the filter at attitude ``q_nb`` and velocity ``v_n`` (NED, m/s), the
        tilt and heading 1-sigma (rad; None: the configured prior, the gyrocompass's)
        given; ``f_b``/``w_b``: the stationary window's means when levelled at rest.
        ``heading_source`` ``gnss``: the heading is pending (the yaw estimator's)."""
        fcfg = self.cfg.filter
        init = fcfg.initial
        if sigma_tilt is not None:
            init = replace(init, tilt_rad=float(sigma_tilt))
        if sigma_heading is not None:
            init = replace(init, heading_rad=float(sigma_heading))
        fcfg = replace(fcfg, initial=init)
        lat, lon, h = self._position0
        nav0 = NavState(np.array([lat]), np.array([lon]), np.array([h]), np.array([v_n], float),
                        np.asarray(q_nb, float).reshape(1, 4))
        if self.ground is None:             # the first alignment; a re-alignment keeps it
            self.ground = GroundHeight(h, known=f_b is not None)
        self.filter = NavFilter(fcfg, nav0, 1.0 / self.cfg.imu_rate_hz, t0_s=t_s,
                                sampled_rates=self._imu_rate_samples)
        if self.prior:
            self.warm_started = calibration.apply(self.filter, self.prior)
            how += f", warm start ({' '.join(self.warm_started) or 'nothing applicable'})"
            if "ba" in self.warm_started and f_b is not None:        # level on the
                roll, pitch = level(f_b - self.filter.est.accel_bias_mps2[0])  # compensated
                yaw = quat_to_euler(np.asarray(q_nb))[2]                 # accelerometers
                self.filter.ins.state.q_nb = euler_to_quat(np.array([[roll, pitch, yaw]]))
        if f_b is not None:
            self.filter.couple_tilt_to_accel_bias()
        pending = heading_source == "gnss"
        # the yaw estimator aligns a pending heading; a known one is checked against the
        # GNSS track at acquisition as before (GnssControl, gnss_heading_alignment)
        self.spoof = SpoofMonitor(fcfg.spoofing, 1)
        self._spoof_seen = (0, 0)            # the monitor's detections, readmissions announced
        self.gnss = GnssControl(fcfg, 1, heading_unknown=pending,
                                heading_aligner="external" if pending else "velocity",
                                monitor=self.spoof)
        self.rvs = RvsControl(fcfg, 1, self.terrain, monitor=self.spoof)
        if "baro_bias" in self.filter.layout and "dr" in self.filter.layout:
            self.baro = BaroControl(fcfg.baro)
        if fcfg.zupt.enabled and "dv" in self.filter.layout:
            self.zupt = ZuptControl(fcfg.zupt, self.ground)
        if fcfg.heading.enabled and "psi" in self.filter.layout:
            self.heading = HeadingControl(fcfg.heading)
        if fcfg.drag.enabled and "drag_mu" in self.filter.layout:
            self.drag = DragControl(fcfg.drag, self.ground, monitor=self.spoof)
            self.modes.inertial_aid = "rotor-drag aided while airborne"
        if fcfg.sideslip.enabled and "wind" in self.filter.layout:
            self.sideslip = SideslipControl(fcfg.sideslip)
            self.modes.inertial_aid = "zero-sideslip aided in flight"
        g = self.cfg.alignment.gsf
        self._tilt_monitor = TiltFilter(g, self.filter.ins.state.q_nb[0], w_b)
        if pending:
            # the yaw estimator on from the levelled attitude and the window's gyro mean
            self._gsf = YawGsf(g, TiltFilter(g, self.filter.ins.state.q_nb[0], w_b))
        else:
            self._gsf = None
            self._heading_set(t_s, heading_source, sigma_heading)
        self.modes.aligned(t_s, how)

    def _heading_set(self, t_s: float, source: str, sigma_rad) -> None:
        """Record where the heading came from, when, its value and sigma (deg)."""
        yaw = float(np.degrees(quat_to_euler(self.filter.ins.state.q_nb[0])[2]))
        self.headings.append({"t_s": t_s, "source": source, "yaw_deg": yaw,
                              "sigma_deg": None if sigma_rad is None
                              else float(np.degrees(sigma_rad))})

    def _heading_from_estimator(self, t_s: float) -> None:
        """The yaw estimator converged while the levelled filter waits for its heading:
        the solution is turned about the down axis to the estimate, the heading variance
        set to the estimator's, and GNSS fused again after a reset to the next fix."""
        f, g = self.filter, self._gsf
        psi, sigma = g.yaw()
        f.turn_heading(np.array([psi - yaw_of(f.ins.state.q_nb[0])]))
        every = np.ones(1, bool)
        if "psi" in f.layout:
            f.reset_states("psi", 2, sigma, every)
        if "tau_gnss" in f.layout:            # what it learnt with a wrong heading is not
            tau_s, sigma_s = f.tau_gnss_prior  # to be trusted
            f.est.tau_gnss_s[:] = tau_s
            f.reset_states("tau_gnss", 0, sigma_s, every)
        self.gnss.heading_aligned()
        self._gsf = None
        self._heading_set(t_s, "yaw estimator", sigma)
        self.notices.append((t_s, "info", (
            f"heading aligned in motion by the yaw estimator: {np.degrees(psi) % 360:.0f} "
            f"deg, sigma {np.degrees(sigma):.1f} deg")))

    def _tilt_disagreement(self) -> tuple[float, float]:
        """(angle between the filter's and the tilt monitor's down axes, its 1-sigma), rad:
        the sigma of the two together (the filter's tilt covariance, the monitor's
        configured tilt_sigma_deg)."""
        f, mon = self.filter, self._tilt_monitor
        if mon is None:
            return 0.0, np.inf
        d_f = quat_to_dcm(f.ins.state.q_nb[0])[2]
        d_m = quat_to_dcm(mon.q_nb)[2]
        angle = float(np.arccos(np.clip(d_f @ d_m, -1.0, 1.0)))
        var_f = 0.0
        if "psi" in f.layout:
            i = f.layout["psi"].start
            var_f = float(f.P[0, i, i] + f.P[0, i + 1, i + 1])
        return angle, float(np.sqrt(var_f + np.radians(self.cfg.alignment.gsf.tilt_sigma_deg) ** 2))

    def _realign(self, t_s: float, why: str, keep_tilt: bool = False) -> None:
        """The attitude can no longer be trusted: the filter is dropped and the vehicle
        aligned again by the same machinery as at the start (levelled at rest, or in
        motion; the start's prior calibration, not what the filter learnt: whatever
        upset the attitude may have upset its sensor estimates too); the discontinuity
        is counted in ``reset_counter`` and announced. ``keep_tilt``: the tilt monitor saw
        every IMU sample (no gap) and disagrees with the filter: its levelling is kept."""
        self.counters["realignments"] += 1
        self.reset_counter += 1
        self.filter = self.gnss = self.rvs = self.drag = self.sideslip = None
        self._align = _AlignWindow()
        self._position0 = None           # where it is now: the next fix's (not the first)
        g = self.cfg.alignment.gsf
        mon, self._tilt_monitor = self._tilt_monitor, None
        self._gsf = YawGsf(g, mon if keep_tilt and mon is not None and mon.levelled
                           else TiltFilter(g))
        self._divergences.clear()
        self._inconsistent_since.clear()
        self._announced.clear()
        if self._history is not None:
            self._history.clear()              # not to roll back into the old attitude
        self.modes.realigning(t_s, why)
        self.notices.append((t_s, "warning", f"attitude re-initialised: {why}; aligning again"))

    def _speed_for_levelling(self, t_s: float) -> tuple[float | None, float]:
        """(GNSS speed m/s, its rate m/s^2) for the tilt filter's forward-motion model
        while a fix is fresh; (None, 0) otherwise."""
        last = self._last_speed
        if last is None or t_s - last[0] > 2.0 * self.cfg.alignment.reference_max_age_s:
            return None, 0.0
        return last[1], last[2]

    def _gsf_velocity(self, fix: GnssFix, t_s: float) -> None:
        """A valid fix for the in-motion alignment: its speed for the tilt filter; its
        horizontal velocity for the yaw estimator, with the receiver's sigma (or the
        configured one) and what the velocity's latency hides at the current
        acceleration; then the heading, once the estimator has converged, for a filter
        that waits for it."""
        v = np.array([fix.v_ned_mps[0], fix.v_ned_mps[1], fix.v_ned_mps[2] or 0.0])
        speed = float(np.linalg.norm(v))
        accel_h, dspeed = 0.0, 0.0
        last = self._last_v
        if last is not None and 0.0 < t_s - last[0] <= 1.0:
            accel_h = float(np.hypot(*(v[:2] - last[1][:2]))) / (t_s - last[0])
            dspeed = (speed - float(np.linalg.norm(last[1]))) / (t_s - last[0])
        self._last_v = (t_s, v)
        self._last_speed = (t_s, speed, dspeed)
        if self._gsf is None:
            return
        fcfg = self.cfg.filter
        sigma = fix.sigma_vel_mps if fix.sigma_vel_mps else fcfg.gnss_vel_sigma_mps
        self._gsf.push_velocity(v[:2], float(np.hypot(sigma, accel_h * fcfg.gnss_vel_latency_s)))
        if self.filter is not None and self.gnss.heading_pending[0] and self._gsf.converged():
            self._heading_from_estimator(t_s)

    def _push_gnss(self, fix: GnssFix, t_s: float) -> None:
        self.counters["gnss"] += 1
        ok = fix.valid and fix.h_m is not None and fix.v_ned_mps is not None
        if not ok:
            self.counters["gnss_invalid"] += 1
            return
        if self._position0 is None:
            self._position0 = (fix.lat_rad, fix.lon_rad, fix.h_m)
        self._gsf_velocity(fix, t_s)
        if self.filter is None:
            self.counters["gnss_before_align"] += 1
            self._fix = (t_s, fix)
            return
        v = fix.v_ned_mps
        has_vz = v[2] is not None
        ep = GnssEpoch(t_s, np.array([fix.lat_rad]), np.array([fix.lon_rad]),
                       np.array([fix.h_m]), np.array([[v[0], v[1], v[2] if has_vz else 0.0]]),
                       np.array([True]),
                       None if fix.sigma_h_m is None else np.array([fix.sigma_h_m]),
                       None if fix.sigma_v_m is None else np.array([fix.sigma_v_m]),
                       None if fix.sigma_vel_mps is None else np.array([fix.sigma_vel_mps]),
                       has_vertical_velocity=has_vz)
        g, mon = self.gnss, self.spoof
        was_acquired = bool(g.acquired[0])
        diverged = int(g.divergence_resets[0])
        if fix.spoofing_state in RECEIVER_SPOOFING_STATES:
            mon.receiver_flag(t_s, True, f"the receiver reports spoofing (spoofDetState "
                                         f"{fix.spoofing_state})")
        g.handle(self.filter, ep, aid=independent_aid(self.filter, t_s))
        resets = int(g.resets[0])
        if not was_acquired or resets != self._last_gnss_resets:
            self.reset_counter += 1                  # position/velocity step: a discontinuity
            self._last_gnss_resets = resets
        if g.divergence_resets[0] != diverged:
            self._divergences = [t for t in self._divergences
                                 if t_s - t <= REALIGN_DIVERGENCE_WINDOW_S] + [t_s]
            angle, sigma = self._tilt_disagreement()
            if (len(self._divergences) >= REALIGN_DIVERGENCES
                    and angle > REALIGN_TILT_SIGMAS * sigma):
                self._realign(t_s, (
                    f"attitude inconsistent: {len(self._divergences)} resets to GNSS within "
                    f"{REALIGN_DIVERGENCE_WINDOW_S:g} s, each after {g.reacquire_after} good "
                    f"fixes in a row outside the innovation gate, and the tilt "
                    f"{np.degrees(angle):.0f} deg off the tilt monitor's (sigma "
                    f"{np.degrees(sigma):.1f} deg)"), keep_tilt=True)
                return
            self.notices.append((t_s, "warning", (
                f"solution diverged: {g.reacquire_after} GNSS fixes in a row outside the "
                f"innovation gate with a good fix, no independent aid; reset to GNSS")))
        if mon.suspected[0]:
            self.modes.gnss_refused(t_s, mon.evidence[0])
        elif g.consecutive_rejections[0] == 0:
            self.modes.gnss_fused(t_s)
        else:
            self.modes.gnss_rejected(t_s)

    def _note_spoofing(self, t_s: float) -> None:
        """A detection of the spoofing monitor since the last look -- by any evidence: the
        GNSS epoch's refused fixes or receiver flag, the pull tests of the Doppler and of the
        rotor drag -- is counted, announced at critical and leaves the mode ``gnss`` now;
        a re-admission is announced."""
        mon = self.spoof
        detections, readmissions = int(mon.detections[0]), int(mon.readmissions[0])
        if detections != self._spoof_seen[0]:
            self.counters["spoofing_detections"] += detections - self._spoof_seen[0]
            self.notices.append((t_s, "critical", (
                f"gnss spoofing suspected: {mon.evidence[0]} (onset {mon.onset_s[0]:.1f} s); "
                f"GNSS refused, KNS's own solution goes on")))
            if mon.suspected[0]:
                self.modes.gnss_refused(t_s, mon.evidence[0])
                if self._history is not None:
                    self._roll_back(t_s)
        if readmissions != self._spoof_seen[1]:
            self.notices.append((t_s, "info", (
                f"GNSS re-admitted: it agreed with the INS for {mon.cfg.readmit_s:g} s")))
        self._spoof_seen = (detections, readmissions)

    def _push_rvs(self, s, t_s: float) -> None:
        self.counters["rvs"] += 1
        ok = s.valid and (not isinstance(s, DopplerVelocity) or s.quality > 0)
        if not ok:
            self.counters["rvs_invalid"] += 1
            return
        if self.filter is None or self.gnss.heading_pending[0]:
            self.counters["rvs_before_align"] += 1
            return
        gnss_active = np.array([self.modes.mode == "gnss"])
        if isinstance(s, RadarAltitude):
            self.rvs.altitude(self.filter, t_s, np.array([s.height_m]), np.array([True]),
                              gnss_active)
            return
        restores = int(self.spoof.calibration_restores[0])
        fused = self.rvs.doppler(self.filter, t_s, np.array([s.vx_a_mps]),
                                 np.array([s.vz_a_mps]), np.array([True]), gnss_active)
        if self.spoof.calibration_restores[0] != restores:
            self.notices.append((t_s, "info", (
                f"Doppler calibration put back to its value before the spoofing's "
                f"estimated onset ({self.spoof.onset_s[0]:.1f} s)")))
        if fused[0]:
            self.modes.rvs_fused(t_s)

    # --- output -----------------------------------------------------------------------
    def solution(self) -> NavSolution | None:
        """The current solution, or None before alignment."""
        f = self.filter
        if f is None:
            return None
        s, L, P = f.ins.state, f.layout, f.ins_covariance_now()[0]

        def cov(block):
            out = np.full((3, 3), np.nan)
            if block in L:
                sl = L[block]
                k = sl.stop - sl.start
                out[:k, :k] = P[sl, sl]
            return out

        # an update whose windowed NIS exceeds its bound says the filter is overconfident
        # by that much in what it observes: those covariances are scaled by the worst excess
        k = {"h": 1.0, "v": 1.0, "vel": 1.0, "att": 1.0}
        for name, excess in self._excess().items():
            for part in INCONSISTENCY_SCALES.get(name, ("h", "v", "vel", "att")):
                k[part] = max(k[part], excess)
        d = np.sqrt([k["h"], k["h"], k["v"]])
        c_pos = d[:, None] * cov("dr") * d[None, :]
        c_vel = k["vel"] * (cov("dv") if "dv" in L else cov("dv_h"))
        c_att = k["att"] * cov("psi")
        if self.gnss.heading_pending[0]:
            # the heading state is held at zero until the alignment in motion: the heading
            # itself is unknown, and so reported
            c_att[2, :] = c_att[:, 2] = 0.0
            c_att[2, 2] = np.pi**2
        sigma_h = float(np.sqrt(max(c_pos[0, 0] + c_pos[1, 1], 0.0) / 2.0))
        ok = (self.modes.mode != "align" and math.isfinite(s.lat_rad[0])
              and np.isfinite(s.v_n_mps).all())
        return NavSolution(
            t_s=f.t_s, mode=self.modes.mode, valid=bool(ok),
            lat_rad=float(s.lat_rad[0]), lon_rad=float(s.lon_rad[0]), h_m=float(s.h_m[0]),
            v_n_mps=tuple(map(float, s.v_n_mps[0])), q_nb=tuple(map(float, s.q_nb[0])),
            euler_rad=tuple(map(float, quat_to_euler(s.q_nb[0]))),
            omega_b_radps=tuple(map(float, self._last_omega_b)),
            cov_pos_ned_m2=c_pos, cov_vel_ned_m2ps2=c_vel, cov_att_rad2=c_att,
            reset_counter=self.reset_counter, quality=quality_from_sigma(sigma_h),
            tau_gnss_s=float(f.est.tau_gnss_s[0]), test_ratios=self._test_ratios(),
            gnss_spoofed=bool(self.spoof.suspected[0]))

    def _excess(self) -> dict[str, float]:
        """Per update name, how overconfident it looks (NisMonitor.excess; 1 = consistent)."""
        nis = self.filter.nis
        return {n: float(nis.excess(n)[0]) for n in nis.names}

    def _note_consistency(self) -> None:
        """A notice when an update has been inconsistent for INCONSISTENT_NOTICE_S, and
        when it is consistent again after one (shorter spells are only counted; the
        reported covariance is scaled during every spell)."""
        t = self.filter.t_s
        for n, k in self._excess().items():
            since = self._inconsistent_since.get(n)
            if k > 1.0 and since is None:
                self._inconsistent_since[n] = t
                self.counters["inconsistent_spells"] += 1
            elif k > 1.0 and t - since >= INCONSISTENT_NOTICE_S and n not in self._announced:
                self._announced.add(n)
                self.notices.append((t, "warning", (
                    f"{n} innovations inconsistent for {t - since:.0f} s (windowed NIS "
                    f"{k:.1f}x the expected): reported covariance scaled by {k:.1f}")))
            elif k <= 1.0 and since is not None:
                del self._inconsistent_since[n]
                if n in self._announced:
                    self._announced.discard(n)
                    self.notices.append((t, "info", f"{n} innovations consistent again"))

    def _test_ratios(self) -> tuple[float, float, float, float]:
        """(velocity, horizontal position, vertical position, height above ground) test
        ratios of realization 0 (see NavSolution)."""
        f = self.filter
        ratios = f.test_ratios

        def latest(*names: str) -> float:
            fresh = [ratios[n] for n in names
                     if n in ratios and f.t_s - ratios[n][1] <= TEST_RATIO_MAX_AGE_S]
            return float(max(fresh, key=lambda r: r[1])[0][0]) if fresh else float("nan")
        pos, vel = latest("gnss_pos"), latest("gnss_vel", "doppler")
        if np.isnan(vel):
            vel = latest("drag")                   # the rotor-drag model, when nothing else
        return (vel, pos, pos, latest("radar_alt"))
