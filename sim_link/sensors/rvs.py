"""Truth error model of the RVS: radar altimeter and Doppler velocity sensor (SPEC §1.3).

Height: the geometric height above the terrain, H = h - elevation(lat, lon), taken
``height_latency_s`` (3.5 ms) before the epoch, plus white noise of 3 sigma = 0.7 + 0.03 H m.

Velocity: the ground velocity ``vel_latency_s`` (400 ms) before the epoch, projected on the
antenna axes a (forward, right, down),

    v_a = C_ab C_bn v_n,   C_ab = exp(-[gamma_a x]) ~ I - [gamma_a x],

gamma_a the rotation vector of the antenna axes relative to the body axes (so C_ba =
exp([gamma_a x]): a vector fixed in a is turned by gamma_a from b). The outputs are Vx =
(1 + k) v_a[0] (forward) and Vz = (1 + k) v_a[1] (right), k an optional per-realization
scale-factor error, each with white noise of 3 sigma = 0.5 + 0.005 V m/s, V = |v_n|.

Both channels are invalid when H is outside [height_min_m, height_max_m] or in a scripted
outage.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from kns_service.nav.attitude import rotvec_to_dcm

from .common import ARCMIN_RAD, PPM, check_non_negative, check_outages, in_outage


class Terrain(Protocol):
    """Terrain elevation above the WGS-84 ellipsoid."""

    def elevation_m(self, lat_rad, lon_rad) -> np.ndarray:
        """Ellipsoidal height of the ground (m) at the given geodetic position."""
        ...


@dataclass(frozen=True)
class FlatTerrain:
    """Flat ground at the ellipsoidal height ``level_m`` (m)."""

    level_m: float = 0.0

    def elevation_m(self, lat_rad, lon_rad) -> np.ndarray:
        """Ellipsoidal height of the ground (m), shape of ``lat_rad``."""
        return np.full(np.shape(lat_rad), self.level_m)


@dataclass(frozen=True)
class RvsErrorConfig:
    """Truth RVS error levels (the paper's 3 sigma formulas), mounting, timing, range."""

    rate_hz: float = 10.0                       # output rate, Hz
    height_3sigma_const_m: float = 0.7          # 3 sigma height error = const + per_h * H
    height_3sigma_per_h: float = 0.03           #   (per metre of height, dimensionless)
    vel_3sigma_const_mps: float = 0.5           # 3 sigma velocity error = const + per_v * V
    vel_3sigma_per_v: float = 0.005             #   (per m/s of speed, dimensionless)
    height_latency_s: float = 0.0035            # height is the truth this long before the epoch
    vel_latency_s: float = 0.4                  # velocity is the truth this long before
    gamma_mean_arcmin: tuple[float, float, float] = (0.0, 0.0, 0.0)   # antenna misalignment
    gamma_sigma_arcmin: float = 30.0            # its 1 sigma per axis (0 = fixed at the mean)
    vel_scale_sigma_ppm: float = 0.0            # Doppler scale-factor error, 1 sigma, ppm
    height_min_m: float = 0.0                   # working range of H, m: outside -> invalid
    height_max_m: float = 3000.0
    terrain_elevation_m: float = 0.0            # flat terrain height (ellipsoidal), m
    outages: tuple[tuple[float, float], ...] = ()   # scripted (start_s, duration_s): invalid

    def __post_init__(self):
        check_non_negative(self, ["height_3sigma_const_m", "height_3sigma_per_h",
                                  "vel_3sigma_const_mps", "vel_3sigma_per_v",
                                  "height_latency_s", "vel_latency_s", "gamma_sigma_arcmin",
                                  "vel_scale_sigma_ppm"])
        if self.rate_hz <= 0.0:
            raise ValueError("rate_hz must be > 0")
        if len(self.gamma_mean_arcmin) != 3:
            raise ValueError("gamma_mean_arcmin must have 3 components")
        if self.height_max_m <= self.height_min_m:
            raise ValueError("height_max_m must exceed height_min_m")
        check_outages(self.outages)

    def sigma_height_m(self, height_agl_m):
        """1-sigma height error (m) at the true height above ground ``height_agl_m`` (m)."""
        return (self.height_3sigma_const_m
                + self.height_3sigma_per_h * np.abs(height_agl_m)) / 3.0

    def sigma_vel_mps(self, speed_mps):
        """1-sigma error of each velocity channel (m/s) at the true speed (m/s)."""
        return (self.vel_3sigma_const_mps + self.vel_3sigma_per_v * np.abs(speed_mps)) / 3.0


@dataclass(frozen=True)
class RvsBatch:
    """RVS output at J epochs for B realizations; time axis first."""

    t_s: np.ndarray              # (J,) epoch time tag, s
    height_m: np.ndarray         # (J, B) measured height above ground
    vx_a_mps: np.ndarray         # (J, B) measured forward velocity, antenna axes
    vz_a_mps: np.ndarray         # (J, B) measured right velocity, antenna axes
    valid: np.ndarray            # (J, B) bool, both channels
    height_true_m: np.ndarray    # (J,) true height above ground at t - height latency
    v_n_true_mps: np.ndarray     # (J, 3) true NED ground velocity at t - velocity latency
    v_a_true_mps: np.ndarray     # (J, B, 3) it, in the (misaligned) antenna axes
    height_err_m: np.ndarray     # (J, B) measured minus true height
    vel_err_a_mps: np.ndarray    # (J, B, 2) measured minus true [Vx, Vz] (scale + noise)
    sigma_height_m: np.ndarray   # (J,) true 1-sigma height error
    sigma_vel_mps: np.ndarray    # (J,) true 1-sigma error per velocity channel


class RvsErrorModel:
    """Truth RVS of ``batch`` realizations over a terrain (flat at the configured elevation
    unless one is given)."""

    def __init__(self, cfg: RvsErrorConfig, batch: int, rng: np.random.Generator,
                 terrain: Terrain | None = None):
        self.cfg = cfg
        self.batch = int(batch)
        self._rng = rng
        self.terrain = FlatTerrain(cfg.terrain_elevation_m) if terrain is None else terrain
        mean = np.asarray(cfg.gamma_mean_arcmin, dtype=float) * ARCMIN_RAD
        #: antenna misalignment rotation vectors (B, 3), rad
        self.gamma_a_rad = mean + cfg.gamma_sigma_arcmin * ARCMIN_RAD * rng.standard_normal(
            (self.batch, 3))
        #: body -> antenna projection C_ab = exp(-[gamma_a x]) (B, 3, 3)
        self.C_ab = rotvec_to_dcm(-self.gamma_a_rad)
        #: Doppler scale-factor errors (B,), dimensionless
        self.vel_scale = cfg.vel_scale_sigma_ppm * PPM * rng.standard_normal(self.batch)

    def measure(self, traj, t_epochs_s) -> RvsBatch:
        """RVS output at the epoch times ``t_epochs_s`` (J,) s along the truth ``traj``."""
        cfg = self.cfg
        t = np.atleast_1d(np.asarray(t_epochs_s, dtype=float))
        j, b = t.size, self.batch

        st_h = traj.state_at(t - cfg.height_latency_s)
        height_true = st_h.h_m - self.terrain.elevation_m(st_h.lat_rad, st_h.lon_rad)
        sig_h = cfg.sigma_height_m(height_true)
        h_err = sig_h[:, None] * self._rng.standard_normal((j, b))

        st_v = traj.state_at(t - cfg.vel_latency_s)
        v_b = np.einsum("kji,kj->ki", st_v.C_nb, st_v.v_n_mps)          # C_bn v_n
        v_a = np.einsum("bij,kj->kbi", self.C_ab, v_b)
        sig_v = cfg.sigma_vel_mps(np.linalg.norm(st_v.v_n_mps, axis=-1))
        v_err = (self.vel_scale[None, :, None] * v_a[..., :2]
                 + sig_v[:, None, None] * self._rng.standard_normal((j, b, 2)))
        v_meas = v_a[..., :2] + v_err

        ok = ((height_true >= cfg.height_min_m) & (height_true <= cfg.height_max_m)
              & ~in_outage(t, cfg.outages))
        valid = np.broadcast_to(ok[:, None], (j, b)).copy()
        return RvsBatch(t, height_true[:, None] + h_err, v_meas[..., 0], v_meas[..., 1], valid,
                        height_true, st_v.v_n_mps, v_a, h_err, v_err, sig_h, sig_v)
