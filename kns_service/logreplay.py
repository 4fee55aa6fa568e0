"""Replay of recorded flight logs (DataFlash ``.bin``, MAVLink ``.tlog``, PX4 ``.ulg``)
through the fusion core, compared with the log's GPS and the autopilot's own solution.

What :func:`replay_log` computes:

- the KNS solution: every sample of the chosen IMU source and of the chosen GNSS source
  enters :meth:`FusionCore.push` (the daemon's one input gate) at its time on the log's
  timeline, in time order; the solution is read after every IMU sample;
- GNSS outages (``Outage``): the GNSS samples inside each window are withheld from KNS
  (the log's GPS stays the reference). At the first IMU sample of each window a plain
  dead-reckoning baseline starts from the KNS solution of that instant (position,
  velocity, attitude) and integrates the same IMU samples with the same strapdown
  mechanization, *without* the filter (raw sensor outputs, no estimated sensor errors, no
  corrections). Each outage reports the horizontal difference to GPS at the last GPS
  epoch inside the window, for KNS and for the baseline;
- comparisons: KNS minus GPS at every GPS epoch (NED position, m; velocity, m/s) and KNS
  minus the autopilot (roll/pitch/yaw, rad; NED velocity; horizontal position), with
  statistics over the *settled* epochs: GNSS mode, at least ``settle_s`` after the first
  GNSS fusion and after the end of each outage, not inside an outage.

Times in results are seconds from the log's first sample (``t_s``); ``t0_log_s`` gives
the log's own clock at ``t_s = 0``. Heights are the log's (MSL plus the reader's geoid
undulation, 0 by default) for KNS, GPS and the autopilot alike.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, fields, replace
from functools import partial
from pathlib import Path

import numpy as np

from drivers.logs import LogData, ReferenceSeries
from drivers.samples import AttitudeReference, GnssFix, ImuSample, RadarAltitude

from .config import imu_profile_names as profile_names  # noqa: F401 - kns replay --help
from .config import with_imu_profile
from .configschema import ConfigError, build, load_toml, shipped_or_path
from .fusion import IMU_GAP_PERIODS, FusionConfig, FusionCore, NavSolution
from .nav import earth
from .nav.attitude import dcm_to_euler, euler_to_dcm, wrap_pi
from .nav.strapdown import NavState, RateIntegrator, Strapdown

DEFAULT_PROFILE = "consumer-mems"
HEADING_CHOICES = ("autopilot", "config", "gnss", "gyrocompass")
VEHICLE_CHOICES = ("auto", "multirotor", "other")
TRACE_GAP_S = 3.0     # s: no KNS solution between trace samples further apart (re-alignment)


# --- configuration -----------------------------------------------------------------------
def load_fusion_config(path_or_profile: str | Path) -> FusionConfig:
    """A FusionConfig from a shipped profile name (``consumer-mems``, see
    :func:`profile_names`) or a TOML file: a FusionConfig table at the top level, or under
    ``[fusion]`` (a daemon config); either may name an ``imu_profile`` beneath its own
    keys. Errors name the file once."""
    p = shipped_or_path(path_or_profile, "imu_profiles", "IMU profile")
    data = load_toml(p)
    try:
        if isinstance(data.get("fusion"), dict):
            return build(FusionConfig, with_imu_profile(data["fusion"]), "fusion")
        return build(FusionConfig, with_imu_profile(data, "imu_profile"))
    except ConfigError as exc:
        raise ConfigError(f"{p}: {exc}") from None


@dataclass(frozen=True)
class Outage:
    """A window where GNSS is withheld from KNS: start and duration, s from the log start."""

    start_s: float
    duration_s: float

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def contains(self, t_s):
        """Whether time(s) ``t_s`` (s from the log start; a number or an array) lie in the
        outage, ``start_s <= t_s < end_s``."""
        return (t_s >= self.start_s) & (t_s < self.end_s)

    @classmethod
    def parse(cls, text: str) -> "Outage":
        """``"START:DURATION"`` in seconds, e.g. ``"60:30"``."""
        try:
            start, duration = (float(x) for x in text.split(":"))
        except ValueError:
            raise ValueError(f"GNSS outage {text!r}: expected START:DURATION in seconds") from None
        if not (start >= 0.0 and duration > 0.0):
            raise ValueError(f"GNSS outage {text!r}: need START >= 0 and DURATION > 0")
        return cls(start, duration)


@dataclass(frozen=True)
class ReplayOptions:
    """How a log is replayed.

    ``imu_source``/``gnss_source``: sample sources to use (default: the one with most
    samples, calibrated IMU messages first; the daemon also fuses exactly one IMU).
    ``heading``: ``autopilot`` = the initial heading is the autopilot's yaw at the expected
    alignment time (it stands in for a magnetometer, which KNS does not read), ``config`` =
    as configured, ``gnss``/``gyrocompass`` = that alignment heading source.
    ``settle_s``: time after GNSS acquisition and after each outage excluded from the settled statistics.
    ``gnss_delay_s``: a GNSS fix is valid this long before its log time (both position and
    velocity; the filter's own latency state handles the velocity's extra delay).
    ``window_s``: replay only the samples from ``window_s[0]`` to ``window_s[1]`` s after
    the log start (None: the whole log).
    ``vehicle``: ``multirotor`` fuses the rotor-drag model (aiding.drag), ``other`` does
    not, ``auto`` = multirotor when the log says so (firmware or MAV_TYPE) or the
    configuration enables it."""

    imu_source: str | None = None
    gnss_source: str | None = None
    outages: tuple[Outage, ...] = ()
    heading: str = "autopilot"
    settle_s: float = 10.0
    gnss_delay_s: float = 0.0
    window_s: tuple[float, float] | None = None
    vehicle: str = "auto"


def measured_rate_hz(times_s: np.ndarray) -> float:
    """Sample rate from the median time step, Hz (NaN with fewer than two samples)."""
    if len(times_s) < 2:
        return float("nan")
    dt = np.diff(np.asarray(times_s, float))
    dt = dt[dt > 0.0]
    return float(1.0 / np.median(dt)) if len(dt) else float("nan")


_IMU_RATE_RANGE_HZ = next((f.metadata["min"], f.metadata["max"])     # the schema's range
                          for f in fields(FusionConfig) if f.name == "imu_rate_hz")


def config_for_log(cfg: FusionConfig, log: LogData, imu_rate_hz: float,
                   options: ReplayOptions) -> tuple[FusionConfig, dict]:
    """The FusionConfig the log is replayed with: ``imu_rate_hz`` set to the log's rate
    (within the schema's 10..2000 Hz) and the heading source per ``options.heading`` (for
    ``autopilot``: the autopilot's yaw at the moment the core aligns, from the log's
    attitude records given to the core as :class:`AttitudeReference` samples, which it uses
    as a compass only: its tilt is its own, also in motion); the tilt filter's
    forward-motion model off for multirotors; the scale-factor states on for fixed-wings;
    with a note of what was set."""
    rate = (float(np.clip(imu_rate_hz, *_IMU_RATE_RANGE_HZ)) if np.isfinite(imu_rate_hz)
            else cfg.imu_rate_hz)
    note = {"imu_rate_hz": rate, "heading": options.heading}
    align = cfg.alignment
    if options.heading == "autopilot":
        att = log.reference.get("autopilot_attitude")
        if att is None or len(att) == 0:
            note["heading"] = "gnss (the log has no autopilot attitude)"
            align = replace(align, heading_source="gnss")
        else:
            align = replace(align, heading_source="autopilot", in_motion=(
                "own" if align.in_motion == "autopilot" else align.in_motion))
    elif options.heading in ("gnss", "gyrocompass"):
        align = replace(align, heading_source=options.heading)
    elif options.heading != "config":
        raise ValueError(f"heading {options.heading!r}: expected one of {HEADING_CHOICES}")
    if options.vehicle not in VEHICLE_CHOICES:
        raise ValueError(f"vehicle {options.vehicle!r}: expected one of {VEHICLE_CHOICES}")
    fcfg = cfg.filter
    vehicle = log.meta.get("vehicle") if options.vehicle == "auto" else options.vehicle
    drag = {"multirotor": True, "other": False}.get(
        options.vehicle, fcfg.drag.enabled or log.meta.get("vehicle") == "multirotor")
    fixed_wing = vehicle == "fixed_wing" and fcfg.mode == "full"
    drag = drag and fcfg.mode == "full" and not fixed_wing
    sideslip = (fixed_wing or fcfg.sideslip.enabled) and not drag
    note["vehicle"] = vehicle
    note["rotor_drag"] = drag
    if vehicle == "multirotor":            # a multirotor need not move along its nose
        align = replace(align, gsf=replace(align.gsf, forward_motion=False))
    fcfg = replace(fcfg, drag=replace(fcfg.drag, enabled=drag),
                   sideslip=replace(fcfg.sideslip, enabled=sideslip))
    # a fixed-wing turns for minutes at a time: a gyro scale error times the turn rate
    # is then a steady rate error, which without the scale states the bias states take
    # (and carry wrongly into the next turn); in a hover the scales are not observable
    if fixed_wing:
        fcfg = replace(fcfg, scale_factors=True)
    note["scale_factors"] = fcfg.scale_factors
    note["sideslip"] = fcfg.sideslip.enabled
    return replace(cfg, imu_rate_hz=rate, alignment=align, filter=fcfg), note


def attitude_samples(log: LogData) -> list[tuple[float, AttitudeReference]]:
    """``(t_s, sample)`` of the autopilot's attitude records (of the IMU frame), the
    compass the core takes its heading from with ``--heading autopilot``."""
    att = log.reference.get("autopilot_attitude")
    if att is None:
        return []
    e = autopilot_euler_imu_frame(att)
    src = f"log/{att.source}"
    return [(float(t), AttitudeReference(t_device_s=float(t), t_rx_s=float(t), source=src,
                                         roll_rad=float(r), pitch_rad=float(p),
                                         yaw_rad=float(y)))
            for t, (r, p, y) in zip(att.t_s, e) if np.isfinite([r, p, y]).all()]


# --- the replay ---------------------------------------------------------------------------
@dataclass
class Trace:
    """The KNS solution after every IMU sample (arrays after :meth:`freeze`)."""

    t_s: list = field(default_factory=list)
    lat_rad: list = field(default_factory=list)
    lon_rad: list = field(default_factory=list)
    h_m: list = field(default_factory=list)
    v_n_mps: list = field(default_factory=list)
    euler_rad: list = field(default_factory=list)
    sigma_ned_m: list = field(default_factory=list)
    mode: list = field(default_factory=list)
    quality: list = field(default_factory=list)
    reset_counter: list = field(default_factory=list)
    tau_gnss_s: list = field(default_factory=list)
    gnss_withheld: list = field(default_factory=list)

    def add(self, t_s: float, sol: NavSolution, withheld: bool) -> None:
        self.t_s.append(t_s)
        self.lat_rad.append(sol.lat_rad)
        self.lon_rad.append(sol.lon_rad)
        self.h_m.append(sol.h_m)
        self.v_n_mps.append(sol.v_n_mps)
        self.euler_rad.append(sol.euler_rad)
        self.sigma_ned_m.append(np.sqrt(np.clip(np.diag(sol.cov_pos_ned_m2), 0.0, None)))
        self.mode.append(sol.mode)
        self.quality.append(sol.quality)
        self.reset_counter.append(sol.reset_counter)
        self.tau_gnss_s.append(sol.tau_gnss_s)
        self.gnss_withheld.append(withheld)

    def freeze(self) -> "Trace":
        out = Trace()
        for name in self.__dataclass_fields__:
            values = getattr(self, name)
            dtype = object if name == "mode" else None
            arr = np.asarray(values, dtype=dtype)
            if name in ("v_n_mps", "euler_rad", "sigma_ned_m"):
                arr = arr.reshape(-1, 3)
            setattr(out, name, arr)
        return out


@dataclass
class OutageResult:
    """One GNSS outage: KNS and the dead-reckoning baseline against the log's GPS.

    ``t_eval_s``: the last GPS epoch in the window; ``*_drift_h_m``: horizontal distance
    to GPS there, m; ``*_max_h_m``: largest over the window's GPS epochs; ``start_error_h_m``:
    KNS against GPS at the last epoch before the window; ``curve``: per GPS epoch in the
    window (t_s, KNS, baseline horizontal differences, m)."""

    outage: Outage
    t_eval_s: float = float("nan")
    kns_drift_h_m: float = float("nan")
    dr_drift_h_m: float = float("nan")
    kns_max_h_m: float = float("nan")
    dr_max_h_m: float = float("nan")
    start_error_h_m: float = float("nan")
    kns_sigma_h_m: float = float("nan")
    started: bool = False
    curve: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def as_dict(self) -> dict:
        ratio = self.dr_drift_h_m / self.kns_drift_h_m if self.kns_drift_h_m > 0 else float("nan")
        return {"start_s": self.outage.start_s, "duration_s": self.outage.duration_s,
                "started": self.started, "t_eval_s": self.t_eval_s,
                "kns_drift_h_m": self.kns_drift_h_m, "dr_drift_h_m": self.dr_drift_h_m,
                "kns_max_h_m": self.kns_max_h_m, "dr_max_h_m": self.dr_max_h_m,
                "start_error_h_m": self.start_error_h_m, "dr_over_kns": ratio,
                "kns_sigma_h_m": self.kns_sigma_h_m,
                "kns_error_over_sigma": self.kns_drift_h_m / self.kns_sigma_h_m
                if self.kns_sigma_h_m > 0 else float("nan")}


class _DeadReckoning:
    """The baseline: strapdown mechanization of the raw IMU samples from a start state,
    with the increments formed as FusionCore forms them (trapezoidal from rates, restarted
    at gaps longer than ``IMU_GAP_PERIODS`` nominal intervals)."""

    def __init__(self, sol: NavSolution, max_dt_s: float):
        state = NavState(np.array([sol.lat_rad]), np.array([sol.lon_rad]), np.array([sol.h_m]),
                         np.array([sol.v_n_mps]), np.array([sol.q_nb]))
        self.ins = Strapdown(state)
        self.rates = RateIntegrator()
        self.max_dt_s = max_dt_s
        self.t_s: list[float] = []
        self.lat_rad: list[float] = []
        self.lon_rad: list[float] = []

    def push(self, s: ImuSample, t_s: float) -> None:
        if not s.valid:
            return
        if s.dtheta_b_rad is not None:
            dth, dv, dt = np.asarray(s.dtheta_b_rad), np.asarray(s.dv_b_mps), s.dt_s
        else:
            dt = s.dt_s
            if dt is None or not 0.0 < dt <= self.max_dt_s:
                self.rates = RateIntegrator()          # as FusionCore: restart after a gap
                self.ins.reset_history()
                return
            dth, dv = self.rates.push(np.asarray(s.omega_b_radps), np.asarray(s.f_b_mps2), dt)
        st = self.ins.step(dth[None], dv[None], dt)
        self.t_s.append(t_s)
        self.lat_rad.append(float(st.lat_rad[0]))
        self.lon_rad.append(float(st.lon_rad[0]))


@dataclass
class ReplayResult:
    """Everything a replay computed (see the module docstring)."""

    log: LogData
    config: FusionConfig
    config_note: dict
    imu_source: str
    gnss_source: str | None
    t0_log_s: float
    trace: Trace
    outages: list[OutageResult]
    fusion_counters: dict
    transitions: list
    comparisons: dict
    dr_baselines: list = field(default_factory=list)
    window_s: tuple[float, float] | None = None
    summary: dict = field(default_factory=dict)
    headings: list = field(default_factory=list)       # FusionCore.headings, t_s from log start
    notices: list = field(default_factory=list)        # (t_s from log start, severity, text)
    imu_gaps: list = field(default_factory=list)       # (t_s from log start, length s)
    ended_unaligned_s: float | None = None              # re-aligning since (log s) at the end


_IMU_PREFERENCE = ("HIGHRES_IMU", "SCALED_IMU", "RAW_IMU")   # calibrated before raw


def _imu_rank(source: str) -> int:
    name = source.rsplit("/", 1)[-1]
    return next((k for k, p in enumerate(_IMU_PREFERENCE) if name.startswith(p)), 1)


def _pick(counts: dict[str, int], wanted: str | None, kind: str) -> str | None:
    """The source to fuse: ``wanted``, else the one with most samples (for IMUs, MAVLink's
    calibrated messages before RAW_IMU, whose gyros carry the uncalibrated offsets)."""
    if wanted is not None:
        if wanted not in counts:
            raise ValueError(f"{kind} source {wanted!r} not in the log; it has: "
                             + (", ".join(counts) or "none"))
        return wanted
    if kind == "IMU":
        return min(counts, key=lambda src: (_imu_rank(src), -counts[src]), default=None)
    return next(iter(counts), None)


def input_stream(log: LogData, imu_src: str, gnss_src: str | None, gnss_delay_s: float,
                 attitude: bool = False):
    """``(t_valid_s, sample)`` of the samples KNS is given, in valid-time order: the IMU
    and GNSS sources chosen, and radar altitudes (with ``attitude`` the autopilot's
    attitude too); a GNSS fix is valid ``gnss_delay_s`` before its log time (the
    receiver's fix-to-message delay)."""
    items = attitude_samples(log) if attitude else []
    for s in log.samples:
        if isinstance(s, GnssFix):
            if s.source == gnss_src:
                items.append((log.time_s(s) - gnss_delay_s, s))
        elif s.source == imu_src or isinstance(s, RadarAltitude):
            items.append((log.time_s(s), s))
    items.sort(key=lambda item: item[0])
    return items


def _filter_counters(core: FusionCore) -> dict:
    """The filter's update and gate-rejection counts (``filter_<name>``), when aligned."""
    if core.filter is None:
        return {}
    return {f"filter_{k}": int(np.asarray(v).sum()) for k, v in core.filter.counters.items()}


def replay_log(log: LogData, cfg: FusionConfig, options: ReplayOptions = ReplayOptions()
               ) -> ReplayResult:
    """Run ``log`` through a :class:`FusionCore` built from ``cfg`` (adapted to the log by
    :func:`config_for_log`) and compare with the log's references."""
    imu_src = _pick(log.imu_sources(), options.imu_source, "IMU")
    if imu_src is None:
        raise ValueError(f"{log.path}: the log has no IMU samples; expected a flight log with "
                         "IMU records")
    gnss_src = _pick(log.gnss_sources(), options.gnss_source, "GNSS")
    if gnss_src is None:
        raise ValueError(f"{log.path}: the log has no GNSS samples; KNS needs GNSS fixes to "
                         "align and to be compared with")
    t0 = log.span_s()[0]
    imu_t = np.array([log.time_s(s) for s in log.samples if s.source == imu_src])
    cfg, note = config_for_log(cfg, log, measured_rate_hz(imu_t), options)
    core = FusionCore(cfg)
    max_dt_s = IMU_GAP_PERIODS / cfg.imu_rate_hz           # as FusionCore: longer is a gap
    outages = [OutageResult(o) for o in options.outages]
    dr: list[_DeadReckoning | None] = [None] * len(outages)
    trace = Trace()
    lo, hi = options.window_s or (-np.inf, np.inf)
    attitude = cfg.alignment.heading_source == "autopilot"
    gaps, t_imu_prev = [], None
    for t, s in input_stream(log, imu_src, gnss_src, options.gnss_delay_s, attitude):
        rel = t - t0
        if not lo <= rel <= hi:
            continue
        if isinstance(s, ImuSample):
            if t_imu_prev is not None and rel - t_imu_prev > max_dt_s:
                gaps.append((t_imu_prev, rel - t_imu_prev))
            t_imu_prev = rel
        active = [k for k, o in enumerate(options.outages) if o.contains(rel)]
        if isinstance(s, GnssFix) and active:
            continue                                  # withheld from KNS
        core.push(s, t)
        if not isinstance(s, ImuSample):
            continue
        sol = core.solution()
        if sol is None:
            continue
        for k in active:
            if dr[k] is None and not outages[k].started:
                dr[k] = _DeadReckoning(sol, max_dt_s)
                outages[k].started = True
            elif dr[k] is not None:
                dr[k].push(s, rel)
        trace.add(rel, sol, bool(active))
    if not trace.t_s:
        raise ValueError(f"{log.path}: no KNS solution: the filter never aligned in "
                         f"{np.ptp(imu_t):.0f} s of IMU samples (it needs "
                         f"{cfg.alignment.static_s:g} s at rest and a valid GNSS fix)")
    trace = trace.freeze()
    comparisons = compare(trace, log, t0, options, outages, dr)
    result = ReplayResult(log, cfg, note, imu_src, gnss_src, t0, trace, outages,
                          {k: int(v) for k, v in core.counters.items()}
                          | _filter_counters(core),
                          [(t.t_s - t0, t.old, t.new, t.reason) for t in core.modes.transitions],
                          comparisons, dr, options.window_s)
    result.headings = [dict(h, t_s=h["t_s"] - t0) for h in core.headings]
    result.notices = [(t - t0, sev, text) for t, sev, text in core.notices]
    result.imu_gaps = gaps
    if core.filter is None:                # re-aligning when the log ended
        result.ended_unaligned_s = next((t.t_s - t0 for t in reversed(core.modes.transitions)
                                         if t.new == "align"), None)
    result.summary = summarize(result, imu_t)
    return result


# --- comparison ---------------------------------------------------------------------------
def _interp(t_query, t, y, max_gap_s: float = np.inf):
    """Linear interpolation of the rows of ``y`` at ``t_query``; NaN outside ``t`` and
    between samples more than ``max_gap_s`` apart (a gap is not bridged)."""
    y = np.asarray(y, float)
    if len(t) == 0:
        return np.full((len(t_query),) + y.shape[1:], np.nan)
    if y.ndim == 1:
        out = np.interp(t_query, t, y, left=np.nan, right=np.nan)
    else:
        out = np.stack([np.interp(t_query, t, y[:, k], left=np.nan, right=np.nan)
                        for k in range(y.shape[1])], axis=-1)
    if np.isfinite(max_gap_s) and len(t) > 1:
        j = np.clip(np.searchsorted(t, t_query), 1, len(t) - 1)
        out[(t[j] - t[j - 1]) > max_gap_s] = np.nan
    return out


def _horizontal_m(lat_a, lon_a, lat_b, lon_b, h_b):
    """NED (north, east) of position a relative to b, m, shape (N, 2)."""
    d = earth.position_error_ned_m(np.asarray(lat_a), np.asarray(lon_a), np.asarray(h_b),
                                   np.asarray(lat_b), np.asarray(lon_b), np.asarray(h_b))
    return d[..., :2]


def autopilot_euler_imu_frame(att: ReferenceSeries) -> np.ndarray:
    """The autopilot's roll, pitch, yaw (rad) of the IMU frame, (N, 3): for a series of the
    vehicle frame, ``C_n_imu = C_n_vehicle R(trim)`` (ArduPilot DCM's AHRS_TRIM)."""
    e = np.stack([att["roll_rad"], att["pitch_rad"], att["yaw_rad"]], axis=-1)
    if att.attrs.get("frame") != "vehicle":
        return e
    tx, ty, tz = att.attrs.get("trim_rad", (0.0, 0.0, 0.0))
    C = euler_to_dcm(e) @ euler_to_dcm(np.array([tx, ty, tz]))
    return dcm_to_euler(C)


def compare(trace: Trace, log: LogData, t0: float, options: ReplayOptions,
            outages: list[OutageResult], dr: list) -> dict:
    """Differences KNS minus reference per reference epoch, and the outage figures (filled
    into ``outages``). Returns ``{name: dict of arrays}`` for ``gps`` and ``autopilot``."""
    out: dict = {}
    tt = trace.t_s
    if len(tt) == 0:
        return out
    _interp_kns = partial(_interp, t=tt, max_gap_s=TRACE_GAP_S)   # no solution in a gap
    lat, lon, h = trace.lat_rad, trace.lon_rad, trace.h_m
    mode_gnss = np.array([m == "gnss" for m in trace.mode])
    first_gnss = tt[np.argmax(mode_gnss)] if mode_gnss.any() else np.inf

    def settled(t):
        ok = t >= first_gnss + options.settle_s
        for o in options.outages:
            ok &= ~((t >= o.start_s) & (t < o.end_s + options.settle_s))
        idx = np.clip(np.searchsorted(tt, t, side="right") - 1, 0, len(tt) - 1)
        return ok & mode_gnss[idx] & (t >= tt[0]) & (t <= tt[-1])

    g = log.reference.get("gps")
    if g is not None and len(g):
        tg = g.t_s - t0 - options.gnss_delay_s          # GPS at its valid time
        k_lat, k_lon, k_h = (_interp_kns(tg, y=a) for a in (lat, lon, h))
        d_ne = _horizontal_m(k_lat, k_lon, g["lat_rad"], g["lon_rad"], g["h_m"])
        k_v = _interp_kns(tg, y=trace.v_n_mps)
        g_v = np.stack([g["v_n_mps"], g["v_e_mps"], g["v_d_mps"]], axis=-1)
        in_outage = np.zeros(len(tg), bool)
        for o in options.outages:
            in_outage |= o.contains(tg)
        out["gps"] = {"t_s": tg, "d_ned_m": np.column_stack([d_ne, k_h - g["h_m"]]),
                      "d_v_ned_mps": k_v - g_v, "sigma_ned_m": _interp_kns(tg, y=trace.sigma_ned_m),
                      "in_outage": in_outage, "settled": settled(tg)}
        for res, base in zip(outages, dr):
            o = res.outage
            before = np.nonzero((tg < o.start_s) & np.isfinite(d_ne[:, 0]))[0]
            if len(before):
                res.start_error_h_m = float(np.hypot(*d_ne[before[-1]]))
            inside = np.nonzero(o.contains(tg))[0]
            if base is None or len(inside) == 0 or len(base.t_s) < 2:
                continue
            ti = tg[inside]
            b_ne = _horizontal_m(_interp(ti, np.array(base.t_s), base.lat_rad),
                                 _interp(ti, np.array(base.t_s), base.lon_rad),
                                 g["lat_rad"][inside], g["lon_rad"][inside], g["h_m"][inside])
            kns_h = np.hypot(d_ne[inside, 0], d_ne[inside, 1])
            dr_h = np.hypot(b_ne[:, 0], b_ne[:, 1])
            ok = np.isfinite(kns_h) & np.isfinite(dr_h)
            if not ok.any():
                continue
            last = np.nonzero(ok)[0][-1]
            res.t_eval_s = float(ti[last])
            res.kns_drift_h_m = float(kns_h[last])
            sig = out["gps"]["sigma_ned_m"][inside[last]]
            res.kns_sigma_h_m = float(np.hypot(sig[0], sig[1]))   # as ODOMETRY reports it
            res.dr_drift_h_m = float(dr_h[last])
            res.kns_max_h_m = float(np.max(kns_h[ok]))
            res.dr_max_h_m = float(np.max(dr_h[ok]))
            res.curve = np.column_stack([ti[ok], kns_h[ok], dr_h[ok]])

    att = log.reference.get("autopilot_attitude")
    if att is not None and len(att):
        ta = att.t_s - t0
        e_ap = autopilot_euler_imu_frame(att)
        e_k = trace.euler_rad.copy()
        e_k[:, 0] = np.unwrap(e_k[:, 0])                  # roll and yaw pass +-180 deg
        e_k[:, 2] = np.unwrap(e_k[:, 2])
        k_e = _interp_kns(ta, y=e_k)
        d_e = k_e - e_ap
        d_e[:, 0] = wrap_pi(d_e[:, 0])
        d_e[:, 2] = wrap_pi(d_e[:, 2])
        # tilt: angle between the two estimates of the down direction in the body frame
        # (the bottom rows of C_nb; independent of heading, defined at any attitude)
        z_k, z_ap = euler_to_dcm(k_e)[..., 2, :], euler_to_dcm(e_ap)[..., 2, :]
        tilt = np.arccos(np.clip(np.sum(z_k * z_ap, axis=-1), -1.0, 1.0))
        d = {"t_s": ta, "d_euler_rad": d_e, "tilt_rad": tilt, "settled": settled(ta)}
        vel = log.reference.get("autopilot_velocity")
        if vel is not None and len(vel):
            v_ap = np.stack([_interp(ta, vel.t_s - t0, vel[c])
                             for c in ("v_n_mps", "v_e_mps", "v_d_mps")], axis=-1)
            d["d_v_ned_mps"] = _interp_kns(ta, y=trace.v_n_mps) - v_ap
        pos = log.reference.get("autopilot_position")
        if pos is not None and len(pos):
            p_lat = _interp(ta, pos.t_s - t0, pos["lat_rad"])
            p_lon = _interp(ta, pos.t_s - t0, pos["lon_rad"])
            p_h = _interp(ta, pos.t_s - t0, pos["h_m"])
            d_ne = _horizontal_m(_interp_kns(ta, y=lat), _interp_kns(ta, y=lon), p_lat, p_lon, p_h)
            d["d_ned_m"] = np.column_stack([d_ne, _interp_kns(ta, y=h) - p_h])
        out["autopilot"] = d
    return out


def _stats(x) -> dict:
    """RMS, largest magnitude, 95th percentile of |x| and the count (finite values)."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return {"rms": None, "max": None, "p95": None, "n": 0}
    a = np.abs(x)
    return {"rms": float(np.sqrt(np.mean(x * x))), "max": float(a.max()),
            "p95": float(np.percentile(a, 95)), "n": int(len(x))}


_REACHED_END_S = 1.0   # the solution reached the end: within this of the last IMU sample, s
# below this IMU rate a warning: between samples a manoeuvring vehicle turns by degrees
# (a copter's 100-200 deg/s, a plane's roll-in) that the mechanization cannot resolve
MIN_IMU_RATE_HZ = 20.0


def warnings_and_failures(r: ReplayResult, imu_rate_hz: float) -> tuple[list[str], list[str]]:
    """What the replay warns about (gaps, a slow IMU, where the heading came from and
    when, time corrections, the core's warnings) and why it failed (ended unaligned)."""
    warnings, failures = [], []
    if r.imu_gaps:
        t, dt = max(r.imu_gaps, key=lambda g: g[1])
        c = r.fusion_counters
        warnings.append(
            f"{len(r.imu_gaps)} IMU gap(s), the longest {dt:.1f} s at {t:.1f} s; "
            f"{c.get('imu_gap_bridged', 0)} bridged, {c.get('realignments', 0)} re-alignment(s)")
    if np.isfinite(imu_rate_hz) and imu_rate_hz < MIN_IMU_RATE_HZ:
        warnings.append(f"IMU at {imu_rate_hz:.1f} Hz, below {MIN_IMU_RATE_HZ:g} Hz: "
                        "too slow for a manoeuvring vehicle's attitude (coning, turns "
                        "between samples); expect large errors in manoeuvres")
    for h in r.headings:
        sigma = f" +- {h['sigma_deg']:.1f} deg" if h.get("sigma_deg") is not None else ""
        warnings.append(f"heading from {h['source']} at {h['t_s']:.1f} s: "
                        f"{h['yaw_deg'] % 360.0:.1f} deg{sigma}")
    c = r.fusion_counters
    if c.get("imu_interval_fixed"):
        warnings.append(f"{c['imu_interval_fixed']} IMU sample(s) whose interval disagreed "
                        "with the timeline: integrated over the timeline's advance")
    if c.get("time_uncertain"):
        warnings.append(f"the timeline was uncertain {c['time_uncertain']} time(s) (clock restart)")
    if r.log.format == "tlog":
        warnings.append("timeline: the telemetry's receive times (the link's jitter and "
                        "latency are in every sample's time)")
    for t, sev, text in r.notices:
        if sev in ("warning", "critical"):
            warnings.append(f"{t:.1f} s: {text}")
    if r.ended_unaligned_s is not None:
        failures.append(f"the log ended unaligned: re-aligning since {r.ended_unaligned_s:.1f} s "
                        "(no solution at the end)")
    return warnings, failures


def summarize(r: ReplayResult, imu_t: np.ndarray) -> dict:
    """The summary JSON of a replay (figures in m, m/s, deg)."""
    log, c = r.log, r.comparisons
    t_first, t_last = log.span_s()
    gnss_t = [log.time_s(s) for s in log.samples if s.source == r.gnss_source]
    s: dict = {
        "log": log.path.name, "format": log.format, "firmware": log.meta.get("firmware"),
        "duration_s": t_last - t_first, "t0_log_s": r.t0_log_s,
        "imu_source": r.imu_source, "imu_rate_hz": measured_rate_hz(imu_t),
        "gnss_source": r.gnss_source, "gnss_rate_hz": measured_rate_hz(np.array(gnss_t)),
        "config": r.config_note, "window_s": r.window_s,
        "reached_end": bool(len(r.trace.t_s)) and bool(r.trace.t_s[-1] >= min(
            imu_t[-1] - t_first, r.window_s[1] if r.window_s else np.inf) - _REACHED_END_S),
        "aligned_at_s": next((t for t, old, new, _ in r.transitions if old == "align"), None),
        "mode_transitions": [{"t_s": t, "from": o, "to": n, "reason": why}
                             for t, o, n, why in r.transitions],
        "fusion_counters": r.fusion_counters, "log_counters": log.counters.as_dict(),
        "headings": r.headings,
        "imu_gaps": [{"t_s": t, "length_s": dt} for t, dt in r.imu_gaps],
        "references": {k: {"source": v.source, "records": len(v)}
                       for k, v in log.reference.items()},
    }
    if "gps" in c:
        g = c["gps"]
        m = g["settled"]
        s["vs_gps"] = {
            "epochs_settled": int(m.sum()),
            "horizontal_m": _stats(np.hypot(g["d_ned_m"][m, 0], g["d_ned_m"][m, 1])),
            "north_m": _stats(g["d_ned_m"][m, 0]), "east_m": _stats(g["d_ned_m"][m, 1]),
            "down_m": _stats(g["d_ned_m"][m, 2]),
            "velocity_h_mps": _stats(np.hypot(g["d_v_ned_mps"][m, 0], g["d_v_ned_mps"][m, 1])),
            "velocity_d_mps": _stats(g["d_v_ned_mps"][m, 2]),
        }
    if "autopilot" in c:
        a = c["autopilot"]
        m = a["settled"]
        d = np.degrees(a["d_euler_rad"][m])
        ap = {"epochs_settled": int(m.sum()), "roll_deg": _stats(d[:, 0]),
              "pitch_deg": _stats(d[:, 1]), "tilt_deg": _stats(np.degrees(a["tilt_rad"][m])),
              "yaw_deg": _stats(d[:, 2])}
        if "d_v_ned_mps" in a:
            dv = a["d_v_ned_mps"][m]
            ap["velocity_h_mps"] = _stats(np.hypot(dv[:, 0], dv[:, 1]))
            ap["velocity_d_mps"] = _stats(dv[:, 2])
        if "d_ned_m" in a:
            dp = a["d_ned_m"][m]
            ap["horizontal_m"] = _stats(np.hypot(dp[:, 0], dp[:, 1]))
            ap["down_m"] = _stats(dp[:, 2])
        every = np.isfinite(a["tilt_rad"])          # wherever KNS has a solution
        ap["tilt_all_deg"] = _stats(np.degrees(a["tilt_rad"][every]))
        s["vs_autopilot"] = ap
    s["gnss_outages"] = [o.as_dict() for o in r.outages]
    s["warnings"], s["failures"] = warnings_and_failures(r, s["imu_rate_hz"])
    return s


# --- outputs --------------------------------------------------------------------------------
def write_solution_csv(r: ReplayResult, path: Path, rate_hz: float = 10.0) -> Path:
    """The KNS solution at up to ``rate_hz`` (every IMU sample if slower), one row each:
    time (s from log start and log clock), mode, position (deg, m), NED velocity (m/s),
    Euler angles (deg), position sigmas (m), quality, reset counter, GNSS latency (s),
    whether GNSS was withheld."""
    tr = r.trace
    keep, last = [], -np.inf
    for i, t in enumerate(tr.t_s):
        if t - last >= 1.0 / rate_hz - 1e-9:
            keep.append(i)
            last = t
    cols = ("t_s,t_log_s,mode,lat_deg,lon_deg,h_m,v_n_mps,v_e_mps,v_d_mps,roll_deg,"
            "pitch_deg,yaw_deg,sigma_n_m,sigma_e_m,sigma_d_m,quality,reset_counter,"
            "tau_gnss_s,gnss_withheld")
    lines = [cols]
    for i in keep:
        e = np.degrees(tr.euler_rad[i])
        v, sg = tr.v_n_mps[i], tr.sigma_ned_m[i]
        lines.append(
            f"{tr.t_s[i]:.4f},{tr.t_s[i] + r.t0_log_s:.6f},{tr.mode[i]},"
            f"{math.degrees(tr.lat_rad[i]):.8f},{math.degrees(tr.lon_rad[i]):.8f},{tr.h_m[i]:.3f},"
            f"{v[0]:.3f},{v[1]:.3f},{v[2]:.3f},{e[0]:.3f},{e[1]:.3f},{e[2]:.3f},"
            f"{sg[0]:.3f},{sg[1]:.3f},{sg[2]:.3f},{tr.quality[i]},{tr.reset_counter[i]},"
            f"{tr.tau_gnss_s[i]:.4f},{int(tr.gnss_withheld[i])}")
    path.write_text("\n".join(lines) + "\n")
    return path


def _write_columns(path: Path, header: list[str], columns: list[np.ndarray],
                   fmt: str = "%.4f") -> Path:
    data = np.column_stack([np.asarray(c, float) for c in columns]) if columns else np.zeros((0, 0))
    np.savetxt(path, data, delimiter=",", header=",".join(header), comments="", fmt=fmt)
    return path


def write_comparison_csvs(r: ReplayResult, out: Path) -> list[Path]:
    """``compare_gps.csv`` (KNS minus GPS per GPS epoch: NED position m, NED velocity m/s,
    KNS sigmas m, flags) and ``compare_autopilot.csv`` (KNS minus the autopilot per
    attitude record: roll/pitch/yaw deg, NED velocity m/s, NED position m)."""
    paths = []
    c = r.comparisons
    if "gps" in c:
        g = c["gps"]
        paths.append(_write_columns(
            out / "compare_gps.csv",
            ["t_s", "d_n_m", "d_e_m", "d_d_m", "d_vn_mps", "d_ve_mps", "d_vd_mps",
             "sigma_n_m", "sigma_e_m", "sigma_d_m", "in_outage", "settled"],
            [g["t_s"], *g["d_ned_m"].T, *g["d_v_ned_mps"].T, *g["sigma_ned_m"].T,
             g["in_outage"], g["settled"]]))
    if "autopilot" in c:
        a = c["autopilot"]
        n = len(a["t_s"])
        nan3 = np.full((n, 3), np.nan)
        paths.append(_write_columns(
            out / "compare_autopilot.csv",
            ["t_s", "d_roll_deg", "d_pitch_deg", "d_yaw_deg", "d_vn_mps", "d_ve_mps",
             "d_vd_mps", "d_n_m", "d_e_m", "d_d_m", "settled"],
            [a["t_s"], *np.degrees(a["d_euler_rad"]).T, *a.get("d_v_ned_mps", nan3).T,
             *a.get("d_ned_m", nan3).T, a["settled"]]))
    if r.outages:
        rows = [np.column_stack([np.full(len(o.curve), k), o.curve])
                for k, o in enumerate(r.outages) if len(o.curve)]
        data = np.vstack(rows) if rows else np.zeros((0, 4))
        paths.append(_write_columns(out / "outage_drift.csv",
                                    ["outage", "t_s", "kns_h_m", "dead_reckoning_h_m"],
                                    list(data.T) if len(data) else []))
    return paths


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o).__name__)


def _clean(o):
    """NaN/inf -> None for strict JSON."""
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def write_outputs(r: ReplayResult, out: Path, plots: bool = True) -> list[Path]:
    """Solution CSV, comparison CSVs, plots (PNG) and ``summary.json`` into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [write_solution_csv(r, out / "kns_solution.csv")]
    paths += write_comparison_csvs(r, out)
    if plots:
        paths += write_plots(r, out)
    summary = dict(r.summary, files=[p.name for p in paths] + ["summary.json"])
    p = out / "summary.json"
    p.write_text(json.dumps(_clean(json.loads(json.dumps(summary, default=_json_default))),
                            indent=2) + "\n")
    return paths + [p]


# --- plots ----------------------------------------------------------------------------------
PLOT_DPI = 80


def _figure(rows: int, height_in: float = 2.2):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9.0, 0.6 + height_in * rows))
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, 1, sharex=True, squeeze=False)[:, 0]
    return fig, axes


def _save(fig, path: Path, paths: list[Path]) -> None:
    """Write ``fig`` to ``path`` (PNG, ``PLOT_DPI``) and note it in ``paths``."""
    fig.savefig(path, dpi=PLOT_DPI, bbox_inches="tight")
    paths.append(path)


def _shade_outages(ax, outages: list[OutageResult]) -> None:
    for o in outages:
        ax.axvspan(o.outage.start_s, o.outage.end_s, color="0.85", lw=0, zorder=0)


def _robust_limit(x, floor: float) -> float:
    x = np.abs(np.asarray(x, float))
    x = x[np.isfinite(x)]
    return max(floor, 1.3 * float(np.percentile(x, 99.5))) if len(x) else floor


def _difference_axis(ax, settled, floor: float, ylabel: str) -> None:
    """A difference panel's y axis: symmetric about 0, spanning the settled differences
    (see :func:`_robust_limit`; ``floor``: the least half-span, in the panel's unit), with
    ``ylabel`` and a grid."""
    lim = _robust_limit(settled, floor)
    ax.set_ylim(-lim, lim)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)


def _broken(t, y, max_gap_s: float = TRACE_GAP_S, wrap: float | None = None):
    """``(t, y)`` with NaN rows inserted where the samples are more than ``max_gap_s``
    apart (a gap is drawn as a gap) and, with ``wrap`` (e.g. 180 deg), where ``y`` jumps by
    more than ``wrap`` between samples (a +-180 deg wrap is not a vertical line)."""
    t, y = np.asarray(t, float), np.asarray(y, float)
    if len(t) < 2:
        return t, y
    brk = np.diff(t) > max_gap_s
    if wrap is not None:
        jump = np.abs(np.diff(y, axis=0)) > wrap
        brk |= jump if jump.ndim == 1 else jump.any(axis=1)
    idx = np.nonzero(brk)[0] + 1
    return (np.insert(t, idx, np.nan),
            np.insert(y, idx, np.nan, axis=0))


def _limits_of(*xs) -> tuple[float, float] | None:
    """Smallest and largest finite values over the arrays ``xs``; None when none."""
    v = np.concatenate([np.ravel(np.asarray(x, float)) for x in xs if len(x)] or [np.zeros(0)])
    v = v[np.isfinite(v)]
    return (float(v.min()), float(v.max())) if len(v) else None


def write_plots(r: ReplayResult, out: Path) -> list[Path]:
    """PNG plots: ``track.png`` (north/east, m, of KNS, GPS, the autopilot and the outage
    baselines), ``position_vs_gps.png`` (KNS minus GPS, NED m, with the KNS 2-sigma band),
    ``velocity_vs_gps.png`` (NED m/s), ``attitude_vs_autopilot.png`` (roll, pitch, yaw,
    deg) and ``outages.png`` (horizontal error to GPS during each outage, KNS and the
    dead-reckoning baseline, m). Grey bands mark the GNSS outages."""
    paths = []
    c, tr, log = r.comparisons, r.trace, r.log
    title = f"{log.path.name}: KNS ({r.config_note.get('imu_rate_hz', 0):.0f} Hz {r.imu_source})"
    g = log.reference.get("gps")
    if g is not None and len(g) and len(tr.t_s):
        lat0, lon0, h0 = g["lat_rad"][0], g["lon_rad"][0], g["h_m"][0]

        def ne(lat, lon):
            d = earth.position_error_ned_m(np.asarray(lat), np.asarray(lon), np.full(len(lat), h0),
                                           lat0, lon0, h0)
            return d[:, 0], d[:, 1]

        fig, (ax,) = _figure(1, 5.0)
        n, e = ne(g["lat_rad"], g["lon_rad"])
        ax.plot(e, n, ".", ms=2, color="0.5", label="GPS")
        drawn_n, drawn_e = [n], [e]                 # the axes hold every track drawn
        pos = log.reference.get("autopilot_position")
        if pos is not None and len(pos):
            pn, pe = ne(pos["lat_rad"], pos["lon_rad"])
            ax.plot(pe, pn, "-", lw=0.8, color="tab:blue", label=f"autopilot ({pos.source})")
            drawn_n.append(pn)
            drawn_e.append(pe)
        kn, ke = ne(tr.lat_rad, tr.lon_rad)
        jump = np.concatenate([[False], np.diff(tr.reset_counter) != 0])   # no line over resets
        gap = np.concatenate([[False], np.diff(tr.t_s) > TRACE_GAP_S])     # nor over gaps
        kn_aided = np.where(tr.gnss_withheld | jump | gap, np.nan, kn)
        ax.plot(ke, kn_aided, "-", lw=0.9, color="tab:red", label="KNS")
        drawn_n.append(kn)
        drawn_e.append(ke)
        for k, (o, base) in enumerate(zip(r.outages, r.dr_baselines)):
            if base is None or len(base.t_s) < 2:
                continue
            m = o.outage.contains(tr.t_s)
            ax.plot(ke[m], kn[m], "-", lw=1.6, color="tab:orange",
                    label="KNS, GNSS withheld" if k == 0 else None)
            bn, be = ne(np.array(base.lat_rad), np.array(base.lon_rad))
            ax.plot(be, bn, "--", lw=1.0, color="k", label="dead reckoning" if k == 0 else None)
            drawn_n.append(bn)
            drawn_e.append(be)
        (n_lo, n_hi), (e_lo, e_hi) = _limits_of(*drawn_n), _limits_of(*drawn_e)
        span = max(n_hi - n_lo, e_hi - e_lo, 10.0)
        cn, ce = 0.5 * (n_hi + n_lo), 0.5 * (e_hi + e_lo)
        ax.set_xlim(ce - 0.65 * span, ce + 0.65 * span)
        ax.set_ylim(cn - 0.65 * span, cn + 0.65 * span)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("east of the first fix, m")
        ax.set_ylabel("north, m")
        ax.set_title(title)
        ax.legend(loc="best", fontsize=8)
        ax.grid(alpha=0.3)
        _save(fig, out / "track.png", paths)
    if "gps" in c:
        d = c["gps"]
        m = d["settled"]
        fig, axes = _figure(3)
        for k, (ax, name) in enumerate(zip(axes, ("north", "east", "down"))):
            _shade_outages(ax, r.outages)
            sg = 2.0 * d["sigma_ned_m"][:, k]
            ax.fill_between(d["t_s"], -sg, sg, color="tab:red", alpha=0.12, lw=0,
                            label="KNS 2 sigma")
            ax.plot(*_broken(d["t_s"], d["d_ned_m"][:, k]), lw=0.8, color="tab:red",
                    label="KNS - GPS")
            # the axis spans the errors (a sigma far above them would flatten them), the
            # band up to three times that
            lim = _robust_limit(d["d_ned_m"][m, k], 0.2)
            band = np.nanmedian(sg[m]) if m.any() else np.nan
            if np.isfinite(band):
                lim = max(lim, min(1.15 * band, 3.0 * lim))
            _difference_axis(ax, [lim / 1.3], 0.2, f"{name}, m")
        axes[0].legend(loc="upper right", fontsize=8)
        axes[0].set_title(f"{title}: position minus GPS (grey: GNSS withheld)")
        axes[-1].set_xlabel("time from log start, s")
        _save(fig, out / "position_vs_gps.png", paths)
        fig, axes = _figure(3)
        a = c.get("autopilot", {})
        for k, (ax, name) in enumerate(zip(axes, ("north", "east", "down"))):
            _shade_outages(ax, r.outages)
            ax.plot(*_broken(d["t_s"], d["d_v_ned_mps"][:, k]), lw=0.8, color="tab:red",
                    label="KNS - GPS")
            if "d_v_ned_mps" in a:
                ax.plot(*_broken(a["t_s"], a["d_v_ned_mps"][:, k]), lw=0.8, color="tab:blue",
                        label="KNS - autopilot", alpha=0.8)
            _difference_axis(ax, d["d_v_ned_mps"][m, k], 0.3, f"v {name}, m/s")
        axes[0].legend(loc="upper right", fontsize=8)
        axes[0].set_title(f"{title}: velocity differences")
        axes[-1].set_xlabel("time from log start, s")
        _save(fig, out / "velocity_vs_gps.png", paths)
    if "autopilot" in c:
        a = c["autopilot"]
        m = a["settled"]
        fig, axes = _figure(3)
        d = np.degrees(a["d_euler_rad"])
        for k, (ax, name) in enumerate(zip(axes, ("roll", "pitch", "yaw"))):
            _shade_outages(ax, r.outages)
            ax.plot(*_broken(a["t_s"], d[:, k], wrap=180.0), lw=0.8, color="tab:purple")
            ax.axhline(0.0, color="k", lw=0.5)
            _difference_axis(ax, d[m, k], 2.0, f"{name}, deg")
        src = log.reference["autopilot_attitude"].source
        axes[0].set_title(f"{title}: attitude minus the autopilot's ({src})")
        axes[-1].set_xlabel("time from log start, s")
        _save(fig, out / "attitude_vs_autopilot.png", paths)
    curves = [o for o in r.outages if len(o.curve)]
    if curves:
        fig, (ax,) = _figure(1, 4.0)
        for k, o in enumerate(curves):
            t = o.curve[:, 0] - o.outage.start_s
            color = f"C{k % 10}"
            ax.plot(t, o.curve[:, 1], "-", color=color, lw=1.2,
                    label=f"{o.outage.start_s:g} s: KNS {o.kns_drift_h_m:.0f} m")
            ax.plot(t, o.curve[:, 2], "--", color=color, lw=1.0,
                    label=f"{o.outage.start_s:g} s: dead reckoning {o.dr_drift_h_m:.0f} m")
        ax.set_yscale("log")
        ax.set_ylim(bottom=0.1)
        ax.set_xlabel("time since GNSS was withheld, s")
        ax.set_ylabel("horizontal distance to GPS, m")
        ax.set_title(f"{title}: GNSS outages (solid KNS, dashed dead reckoning)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7, ncol=2)
        _save(fig, out / "outages.png", paths)
    return paths
