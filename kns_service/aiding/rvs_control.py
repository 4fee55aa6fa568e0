"""Control of RVS fusion, apart from its math: which realizations fuse the Doppler and the
radar height now (GNSS priority, learning while GNSS is valid, validity and range)."""
from __future__ import annotations

import numpy as np

from .radar_altitude import radar_altitude_measurement
from .rvs_velocity import doppler_measurement
from .spoofing import level_velocity_innovation


class RvsControl:
    """RVS fusion for the B realizations of a NavFilter.

    With ``rvs_learn_with_gnss`` the Doppler is fused also while GNSS is fused (so the
    misalignment, latency and scale are learnt before GNSS is lost); otherwise only when
    GNSS is not. The paper configuration does not estimate attitude from the RVS: its
    attitude states are frozen in these updates."""

    def __init__(self, cfg, batch: int, terrain, monitor=None):
        self.cfg = cfg
        self.monitor = monitor              # a SpoofMonitor told every Doppler innovation
        self.terrain = terrain
        self.fused = np.zeros(batch, int)
        self.out_of_range = np.zeros(batch, int)
        self._last_altitude_s = -np.inf

    def _use(self, valid, gnss_active):
        use = np.asarray(valid, bool).copy()
        if not self.cfg.rvs_learn_with_gnss:
            use &= ~np.asarray(gnss_active, bool)
        return use

    def _frozen(self):
        return ("psi",) if self.cfg.mode == "paper" else ()

    def altitude(self, filt, t_s: float, height_m, valid, gnss_active):
        """One radar height (B,) at t_s; returns the realizations whose height was fused."""
        cfg, L = self.cfg, filt.layout
        use = self._use(valid, gnss_active)
        due = t_s - self._last_altitude_s >= cfg.radar_altitude.min_interval_s - 1e-9
        if not (cfg.rvs_use_altitude and "dr" in L and due and use.any()):
            return np.zeros_like(use)
        self._last_altitude_s = t_s
        z, H, R, in_range = radar_altitude_measurement(filt, L, t_s, height_m, self.terrain,
                                                       cfg.radar_altitude)
        self.out_of_range += use & ~in_range
        return filt.apply_update("radar_alt", z, H, R, mask=use & in_range,
                                 frozen=self._frozen()).accepted

    def doppler(self, filt, t_s: float, vx_a_mps, vz_a_mps, valid, gnss_active):
        """One Doppler sample (B,) at t_s; returns the realizations whose velocity was fused."""
        use = self._use(valid, gnss_active)
        if not use.any():
            return use
        if self.monitor is not None:
            self.monitor.calibration(filt, t_s)
        z, H, R, speed_ok = doppler_measurement(filt, filt.layout, t_s, vx_a_mps, vz_a_mps,
                                                self.cfg.doppler)
        if self.monitor is not None:
            self._tell_monitor(filt, t_s, z, H, R, use & speed_ok,
                               np.asarray(gnss_active, bool) & ~self.monitor.suspected)
        fused = filt.apply_update("doppler", z, H, R, mask=use & speed_ok,
                                  frozen=self._frozen()).accepted
        self.fused += fused
        return fused

    def _tell_monitor(self, filt, t_s, z, H, R, used, gnss_fused) -> None:
        """The Doppler innovation (antenna x, y) in the level frame, to the monitor."""
        lv = level_velocity_innovation(filt, z, H, R)
        if lv is not None:
            dv, S_l, ok = lv
            self.monitor.velocity_aid("doppler", t_s, dv, S_l, used & ok, gnss_fused)
