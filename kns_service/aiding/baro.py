"""Barometric height (MAVLink SCALED_PRESSURE from the autopilot) with a bias state (issue
17: without it the height is free-inertial in a GNSS outage).

The pressure p (Pa) gives a height relative to a reference pressure p0 by the standard
atmosphere's troposphere (ICAO):

    h_baro(p) = (T0 / L) (1 - (p / p0)^(R L / g0)),   T0 / L = 44330.8 m,  R L / g0 = 0.190263

p0 is the first pressure after alignment and H0 the INS height then, so the measured height
is H0 + h_baro(p). Its error is a slowly wandering bias b (the weather, the temperature
profile, the INS height's error at the reference; a random walk state ``baro_bias``, m)
plus white noise. With the filter's conventions (dr_D = -(h^ - h): the position error
state is estimate minus truth, NED; sensor states are truth minus estimate, fed back by
adding) and the bias estimate b^:

    z = h^ - (H0 + h_baro(p) - b^) = -dr_D - x_b + noise,    H: dr_D -> -1, baro_bias -> -1
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..configschema import param

ISA_T0_OVER_L_M = 44330.8
ISA_EXPONENT = 0.190263


@dataclass(frozen=True)
class BaroConfig:
    """The filter's belief about the barometer."""

    enabled: bool = param(False, doc="fuse the barometric height (the FC link must fuse "
                                     "'baro'); adds the baro_bias state")
    sigma_m: float = param(0.5, min=0.01, max=100.0, unit="m",
                           doc="1 sigma of one height about the bias (noise, the "
                               "prop-wash and ground effect on a copter)")
    bias_sigma_m: float = param(3.0, min=0.0, max=1000.0, unit="m",
                                doc="initial 1 sigma of the bias (the INS height at the "
                                    "reference is only as good as its GNSS height)")
    bias_psd_m2ps: float = param(0.002, min=0.0, max=100.0, unit="m^2/s",
                                 doc="bias random walk (weather, temperature: about 0.35 m "
                                     "in a minute)")
    min_interval_s: float = param(0.2, min=0.0, max=60.0, unit="s",
                                  doc="fuse at most one height per interval")


def baro_height_m(pressure_pa, p0_pa):
    """Height (m) above the level of pressure ``p0_pa``, standard troposphere."""
    return ISA_T0_OVER_L_M * (1.0 - (np.asarray(pressure_pa, float) / p0_pa) ** ISA_EXPONENT)


def baro_measurement(nav, layout, t_s: float, height_m, cfg: BaroConfig):
    """(innovation (B,1), H (B,1,n), R (B,1,1)) of a barometric height ``height_m`` (B,)
    (the reference height plus h_baro) valid at ``t_s``."""
    _, _, h = nav.position_at(np.full(nav.B, t_s))
    b = nav.est.extra["baro_bias"][:, 0]
    z = (h - (np.asarray(height_m, float) - b))[:, None]
    H = np.zeros((nav.B, 1, layout.n))
    H[:, 0, layout["dr"].start + 2] = -1.0
    H[:, 0, layout["baro_bias"]] = -1.0
    R = np.full((nav.B, 1, 1), cfg.sigma_m ** 2)
    return z, H, R


class BaroControl:
    """The reference (first pressure after alignment, the INS height then) and when to
    fuse: at most once per ``min_interval_s``, from one barometer (the first source heard)."""

    def __init__(self, cfg: BaroConfig):
        self.cfg = cfg
        self.source: str | None = None
        self.p0_pa: float | None = None
        self.h0_m: float | None = None
        self.last_t_s = -np.inf
        self.updates = 0
        self.accepted = 0

    def push(self, filt, t_s: float, source: str, pressure_pa: float) -> bool:
        """One pressure at fusion time ``t_s``; whether a height update was fused."""
        if self.source is None:
            self.source = source
        if source != self.source:
            return False
        if self.p0_pa is None:
            self.p0_pa = float(pressure_pa)
            self.h0_m = float(filt.position_at(np.array([t_s]))[2][0])
            self.last_t_s = t_s
            return False
        if t_s - self.last_t_s < self.cfg.min_interval_s:
            return False
        self.last_t_s = t_s
        h = self.h0_m + baro_height_m(pressure_pa, self.p0_pa)
        z, H, R = baro_measurement(filt, filt.layout, t_s, np.array([h]), self.cfg)
        self.updates += 1
        ok = bool(filt.apply_update("baro", z, H, R).accepted[0])
        self.accepted += ok
        return ok
