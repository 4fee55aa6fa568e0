"""Helpers shared by the truth sensor error models: unit factors, epoch grids, outages."""
from __future__ import annotations

import numpy as np

from kns_service.nav.earth import G0_MPS2

DEG_RAD = np.pi / 180.0                       # degree -> rad
ARCMIN_RAD = DEG_RAD / 60.0                   # arc minute -> rad
ARCSEC_RAD = DEG_RAD / 3600.0                 # arc second -> rad
DPH_RADPS = DEG_RAD / 3600.0                  # deg/h -> rad/s
DPSH_RADPSS = DEG_RAD / 60.0                  # deg/sqrt(h) -> rad/sqrt(s)
DPH_PSH_RADPS_PSS = DPH_RADPS / 60.0          # (deg/h)/sqrt(h) -> (rad/s)/sqrt(s)
MPS_PSH_MPS_PSS = 1.0 / 60.0                  # (m/s)/sqrt(h) -> (m/s)/sqrt(s)
MG_MPS2 = G0_MPS2 * 1e-3                      # milli-g -> m/s^2 (standard gravity)
MG_PSH_MPS2_PSS = MG_MPS2 / 60.0              # mg/sqrt(h) -> (m/s^2)/sqrt(s)
PPM = 1e-6                                    # part per million -> dimensionless


def epochs(t0_s: float, t1_s: float, rate_hz: float) -> np.ndarray:
    """Epoch times t0 + k / rate_hz (s) for k = 0, 1, ... up to t1 inclusive."""
    if rate_hz <= 0.0:
        raise ValueError("rate_hz must be positive")
    n = int(np.floor((t1_s - t0_s) * rate_hz + 1e-9)) + 1
    return t0_s + np.arange(max(n, 0)) / rate_hz


def in_outage(t_s, outages) -> np.ndarray:
    """True where the times ``t_s`` (s) fall inside a scripted outage [start, start + dur)."""
    t = np.asarray(t_s, dtype=float)
    out = np.zeros(t.shape, dtype=bool)
    for start_s, duration_s in outages:
        out |= (t >= start_s) & (t < start_s + duration_s)
    return out


def check_outages(outages) -> None:
    """Raise ValueError on a malformed outage list of (start_s, duration_s) pairs."""
    for item in outages:
        if len(item) != 2 or item[1] < 0.0:
            raise ValueError(f"outage {item!r} must be (start_s, duration_s >= 0)")


def check_non_negative(cfg, names) -> None:
    """Raise ValueError if any of the named config fields is negative."""
    for name in names:
        if getattr(cfg, name) < 0.0:
            raise ValueError(f"{type(cfg).__name__}.{name} must be >= 0, got {getattr(cfg, name)}")
