"""Recorded flight logs as sensor sources: ArduPilot DataFlash ``.bin``, MAVLink ``.tlog``,
PX4 ULog ``.ulg``.

Each reader turns a log into the typed samples of :mod:`drivers.samples` (the very classes
the live drivers produce) with the log's own timestamps, plus a separate set of
*reference* series: the raw GPS and the autopilot's own navigation solution, for
comparison only (they never enter the fusion core).

Conventions of every reader:

- ``LogData.timeline`` names the sample time that is the log's common clock:
  ``"device"`` (DataFlash, ULog: the autopilot's boot clock, s) or ``"rx"`` (tlog: the
  record's receive time, s since 1970, monotonic across autopilot reboots).
  :meth:`LogData.time_s` returns it; reference series carry times on the same clock.
- Heights: ``GnssFix.h_m`` is ellipsoidal = MSL height + the reader's
  ``geoid_undulation_m`` (default 0: the log's MSL height is used as is). KNS and every
  reference height get the same offset, so the comparisons are unaffected by it.
- Corrupt records (bad headers, CRC errors, short records, NaN or out-of-range values)
  are skipped and counted in ``LogData.counters`` under the reasons of
  :class:`drivers.counters.Reason`; reading never stops on them.

Reference series and their columns (SI units, NED, radians; NaN where not logged):

- ``gps``: the log's GPS fixes (those of fix type >= 3): ``lat_rad, lon_rad, h_m,
  v_n_mps, v_e_mps, v_d_mps, sigma_h_m, fix_type, num_sats``;
- ``autopilot_attitude``: ``roll_rad, pitch_rad, yaw_rad``; of the IMU (autopilot body)
  frame unless ``attrs["frame"] == "vehicle"``: then of the vehicle body frame, which is
  the IMU frame turned by ``attrs["trim_rad"]`` (ArduPilot's AHRS_TRIM_X/Y/Z, as its DCM
  reports it);
- ``autopilot_velocity``: ``v_n_mps, v_e_mps, v_d_mps``;
- ``autopilot_position``: ``lat_rad, lon_rad, h_m``.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drivers.counters import Counters
from drivers.samples import GnssFix, ImuSample, Sample

REFERENCE_COLUMNS = {
    "gps": ("lat_rad", "lon_rad", "h_m", "v_n_mps", "v_e_mps", "v_d_mps", "sigma_h_m",
            "fix_type", "num_sats"),
    "autopilot_attitude": ("roll_rad", "pitch_rad", "yaw_rad"),
    "autopilot_velocity": ("v_n_mps", "v_e_mps", "v_d_mps"),
    "autopilot_position": ("lat_rad", "lon_rad", "h_m"),
}


@dataclass(frozen=True)
class ReferenceSeries:
    """One reference stream as columns: times ``t_s`` (the log's timeline, s, increasing)
    and ``columns`` of equal length; ``source`` names the log records it came from;
    ``attrs`` what a consumer must know to use the columns (see the module docstring)."""

    name: str
    source: str
    t_s: np.ndarray
    columns: dict[str, np.ndarray]
    attrs: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.t_s)

    def __getitem__(self, column: str) -> np.ndarray:
        return self.columns[column]


def reference_from_rows(name: str, source: str, rows: list[tuple],
                        attrs: dict | None = None) -> ReferenceSeries | None:
    """A series from rows ``(t_s, *values)`` in the column order of
    :data:`REFERENCE_COLUMNS` ``[name]``; sorted by time, repeated times dropped;
    None when there are no rows."""
    if not rows:
        return None
    a = np.asarray(rows, dtype=float).reshape(len(rows), -1)
    a = a[np.argsort(a[:, 0], kind="stable")]
    keep = np.concatenate([[True], np.diff(a[:, 0]) > 0.0])
    a = a[keep]
    names = REFERENCE_COLUMNS[name]
    return ReferenceSeries(name, source, a[:, 0].copy(),
                           {c: a[:, i + 1].copy() for i, c in enumerate(names)}, dict(attrs or {}))


@dataclass
class LogData:
    """A decoded log: samples in timeline order, reference series, counters, metadata.

    ``meta`` holds what the log says about itself: ``format``, ``firmware`` (when logged),
    ``params`` (autopilot parameters, when logged) and per-format notes."""

    path: Path
    format: str
    timeline: str
    samples: list[Sample]
    reference: dict[str, ReferenceSeries]
    counters: Counters
    meta: dict = field(default_factory=dict)

    def time_s(self, sample: Sample) -> float:
        """The sample's time on the log's common timeline, s."""
        return sample.t_rx_s if self.timeline == "rx" else sample.t_device_s

    def imu_sources(self) -> dict[str, int]:
        """IMU sources and their sample counts, most samples first."""
        return self._source_counts(ImuSample)

    def gnss_sources(self) -> dict[str, int]:
        """GNSS sources and their sample counts, most samples first."""
        return self._source_counts(GnssFix)

    def _source_counts(self, kind: type) -> dict[str, int]:
        """Sources of the samples of type ``kind`` and their counts, most samples first
        (sources with equal counts in the order they first appear)."""
        counts: dict[str, int] = {}
        for s in self.samples:
            if isinstance(s, kind):
                counts[s.source] = counts.get(s.source, 0) + 1
        return dict(sorted(counts.items(), key=lambda kv: -kv[1]))

    def span_s(self) -> tuple[float, float]:
        """First and last sample time on the timeline, s."""
        times = [self.time_s(s) for s in self.samples]
        return (min(times), max(times)) if times else (np.nan, np.nan)


def sort_samples(samples: list[Sample], time_of: Callable[[Sample], float]) -> list[Sample]:
    """Samples in non-decreasing timeline order (stable: same-time samples keep the log's
    order)."""
    return sorted(samples, key=time_of)


def gps_reference(fixes: list[GnssFix],
                  time_of: Callable[[Sample], float]) -> ReferenceSeries | None:
    """The ``gps`` reference series from the fixes a reader produced (valid ones only)."""
    rows = []
    for f in fixes:
        if not f.valid or f.h_m is None:
            continue
        v = f.v_ned_mps or (np.nan, np.nan, np.nan)
        rows.append((time_of(f), f.lat_rad, f.lon_rad, f.h_m, v[0], v[1],
                     np.nan if v[2] is None else v[2],
                     np.nan if f.sigma_h_m is None else f.sigma_h_m, f.fix_type,
                     np.nan if f.num_sats is None else f.num_sats))
    return reference_from_rows("gps", fixes[0].source if fixes else "", rows)


# MAVLink MAV_TYPE -> the vehicle class a replay needs (the rotor-drag model is for
# multirotors only): QUADROTOR, HEXAROTOR, OCTOROTOR, TRICOPTER, DODECAROTOR, DECAROTOR
_MULTIROTOR_MAV_TYPES = {2, 13, 14, 15, 29, 35}
_FIXED_WING_MAV_TYPE = 1


def vehicle_from_mav_type(mav_type) -> str | None:
    """``multirotor``, ``fixed_wing`` or ``other`` for a MAVLink MAV_TYPE; None if unknown."""
    if mav_type is None:
        return None
    t = int(mav_type)
    if t in _MULTIROTOR_MAV_TYPES:
        return "multirotor"
    return "fixed_wing" if t == _FIXED_WING_MAV_TYPE else "other"


LOG_SUFFIXES = (".bin", ".tlog", ".ulg")


def read_log(path, **options) -> LogData:
    """Decode the log at ``path`` with the reader its suffix names (``.bin`` DataFlash,
    ``.tlog`` MAVLink telemetry, ``.ulg`` PX4 ULog); ``options`` go to the reader."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix in LOG_SUFFIXES and p.is_file() and p.stat().st_size == 0:
        raise ValueError(f"{p}: empty file; expected a flight log ({suffix})")
    if suffix == ".bin":
        from .dataflash import read_dataflash
        return read_dataflash(p, **options)
    if suffix == ".tlog":
        from .tlog import read_tlog
        return read_tlog(p, **options)
    if suffix == ".ulg":
        from .ulog import read_ulog
        return read_ulog(p, **options)
    raise ValueError(f"{p}: not a flight log this reader knows ({', '.join(LOG_SUFFIXES)})")
