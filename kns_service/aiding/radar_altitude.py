"""Radar altimeter measurement model (SPEC §1.3): height above ground, latency 3.5 ms,
noise 3 sigma = 0.7 + 0.03 H.

z = (h_INS(t - tau_h) - T(lat, lon)) - H_meas; with dh = -dr_D and the terrain slope s,
z = -s_N dr_N - s_E dr_E - dr_D + noise.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..configschema import param


@dataclass(frozen=True)
class RadarAltitudeConfig:
    """The filter's belief about the radar altimeter."""

    latency_s: float = param(0.0035, min=0.0, max=1.0, unit="s")
    sigma3_const_m: float = param(0.7, min=0.0, unit="m")
    sigma3_per_h: float = param(0.03, min=0.0, doc="3 sigma per metre of height")
    min_height_m: float = param(0.5, min=0.0, unit="m", doc="working range of the altimeter")
    max_height_m: float = param(3000.0, min=1.0, unit="m")
    min_interval_s: float = param(0.5, min=0.0, max=60.0, unit="s",
                                  doc="fuse at most one height per interval")

    def sigma_m(self, height_m):
        """1-sigma error (m) at the height above ground (m)."""
        return (self.sigma3_const_m + self.sigma3_per_h * np.abs(height_m)) / 3.0


def radar_altitude_measurement(nav, layout, t_s: float, height_m, terrain,
                               cfg: RadarAltitudeConfig):
    """(innovation (B,1), H (B,1,n), R (B,1,1), in_range (B,)) of a height above ground."""
    lat, lon, h = nav.position_at(np.full(nav.B, t_s - cfg.latency_s))
    h_agl_ins = h - terrain.elevation_m(lat, lon)
    z = (h_agl_ins - np.asarray(height_m, float))[:, None]
    B = nav.B
    H = np.zeros((B, 1, layout.n))
    slope = terrain.gradient_ne(lat, lon)
    H[:, 0, layout["dr"]] = np.stack([-slope[:, 0], -slope[:, 1], -np.ones(B)], axis=-1)
    R = (cfg.sigma_m(height_m) ** 2)[:, None, None]
    in_range = (np.asarray(height_m) >= cfg.min_height_m) & (np.asarray(height_m) <= cfg.max_height_m)
    return z, H, R, in_range
