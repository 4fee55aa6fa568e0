"""Truth error model of the GNSS receiver (SPEC §1.2), for a batch of realizations.

Position error (NED, m) = systematic part (constant per realization; 2 sigma = 2 m per
horizontal axis, 12 m vertical) + random part, the output of a critically damped
second-order shaping filter (2 sigma = 1 m per axis, time constant tau = 30 s), and
optionally a white (fix-to-fix) part (none in the paper's receiver):

    x'' + 2 beta x' + beta^2 x = sqrt(q) w,   beta = 1 / tau,   q = 4 beta^3 sigma^2,

whose autocorrelation is sigma^2 exp(-beta |t|) (1 + beta |t|). It starts in its stationary
distribution (var x = sigma^2, var x' = beta^2 sigma^2, uncorrelated) and is discretized
exactly between epochs (Van Loan). Velocity error (NED, m/s) = systematic part (constant,
2 sigma = 0.05 m/s per axis) + white part (2 sigma = 0.03 m/s per axis and epoch).
Velocity is the truth 1.1 s before the epoch time; position has no latency. Truth before
t = 0 is the trajectory's initial state (``Trajectory.state_at`` clips).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from kns_service.nav import earth

from .common import check_non_negative, check_outages, in_outage
from .spoofer import apparent_time, jamming, offsets

JAM_SEED = 0x4A414D                      # the jamming noise generator's seed


@dataclass(frozen=True)
class GnssErrorConfig:
    """Truth GNSS error levels (the paper's 2 sigma values), timing and availability."""

    rate_hz: float = 1.0                     # epoch rate, Hz
    pos_sys_h_2sigma_m: float = 2.0          # systematic position error, per N/E axis, 2 sigma
    pos_sys_v_2sigma_m: float = 12.0         # systematic height error, 2 sigma
    pos_rand_2sigma_m: float = 1.0           # shaping-filter position error, per axis, 2 sigma
    pos_rand_tau_s: float = 30.0             # shaping-filter time constant 1 / beta, s
    pos_white_2sigma_m: float = 0.0          # white (fix-to-fix) position error, per axis, 2 sigma
    vel_sys_2sigma_mps: float = 0.05         # systematic velocity error, per axis, 2 sigma
    vel_white_2sigma_mps: float = 0.03       # white velocity error, per axis, 2 sigma
    vel_latency_s: float = 1.1               # velocity is the truth this long before the epoch
    pos_latency_s: float = 0.0               # position latency (none found in the paper)
    sigma_report_variation: float = 0.1      # relative 1-sigma per-epoch scatter of reported sigmas
    time_to_first_fix_s: float = 0.0         # not ready (and not valid) before this time, s
    dropout_prob: float = 0.0                # chance per epoch and realization of a lost fix
    outages: tuple[tuple[float, float], ...] = ()   # scripted (start_s, duration_s): no fix

    def __post_init__(self):
        check_non_negative(self, ["pos_sys_h_2sigma_m", "pos_sys_v_2sigma_m",
                                  "pos_rand_2sigma_m", "pos_white_2sigma_m", "vel_sys_2sigma_mps",
                                  "vel_white_2sigma_mps", "vel_latency_s", "pos_latency_s",
                                  "sigma_report_variation", "time_to_first_fix_s",
                                  "dropout_prob"])
        if self.rate_hz <= 0.0 or self.pos_rand_tau_s <= 0.0:
            raise ValueError("rate_hz and pos_rand_tau_s must be > 0")
        if self.dropout_prob > 1.0:
            raise ValueError("dropout_prob must be <= 1")
        check_outages(self.outages)

    @property
    def sigma_pos_sys_ned_m(self) -> np.ndarray:
        """1-sigma systematic position error per NED axis (3,), m."""
        h, v = self.pos_sys_h_2sigma_m / 2.0, self.pos_sys_v_2sigma_m / 2.0
        return np.array([h, h, v])

    @property
    def sigma_pos_rand_m(self) -> float:
        """1-sigma shaping-filter position error per axis, m."""
        return self.pos_rand_2sigma_m / 2.0


@dataclass(frozen=True)
class GnssBatch:
    """GNSS output at J epochs for B realizations; time axis first."""

    t_s: np.ndarray              # (J,) epoch time tag, s
    lat_rad: np.ndarray          # (J, B)
    lon_rad: np.ndarray          # (J, B)
    h_m: np.ndarray              # (J, B) ellipsoidal height
    v_n_mps: np.ndarray          # (J, B, 3) NED velocity
    sigma_h_m: np.ndarray        # (J, B) reported 1-sigma horizontal position error per axis
    sigma_v_m: np.ndarray        # (J, B) reported 1-sigma vertical position error
    sigma_vel_mps: np.ndarray    # (J, B) reported 1-sigma velocity error per axis
    ready: np.ndarray            # (J, B) bool: first fix obtained
    valid: np.ndarray            # (J, B) bool: this epoch's fix may be used
    pos_err_ned_m: np.ndarray    # (J, B, 3) true position error (NED, m)
    pos_rand_ned_m: np.ndarray   # (J, B, 3) its shaping-filter part
    vel_err_n_mps: np.ndarray    # (J, B, 3) true velocity error w.r.t. truth at t - latency
    vel_white_n_mps: np.ndarray  # (J, B, 3) its white part


def shaping_filter_matrices(beta_rps: float, sigma: float, dt_s: float):
    """Transition Phi (2, 2) and a square root L (2, 2), L L^T = Qd, of the process noise of the
    critically damped 2nd-order Gauss-Markov state [x, x'] over ``dt_s`` (Van Loan)."""
    F = np.array([[0.0, 1.0], [-beta_rps**2, -2.0 * beta_rps]])
    GQG = np.array([[0.0, 0.0], [0.0, 4.0 * beta_rps**3 * sigma**2]])
    A = np.zeros((4, 4))
    A[:2, :2], A[:2, 2:], A[2:, 2:] = -F, GQG, F.T
    E = expm(A * dt_s)
    phi = E[2:, 2:].T
    Qd = phi @ E[:2, 2:]
    Qd = 0.5 * (Qd + Qd.T)
    lam, V = np.linalg.eigh(Qd)              # Qd is positive semi-definite: L L^T = Qd
    return phi, V * np.sqrt(np.maximum(lam, 0.0))


class GnssErrorModel:
    """Truth GNSS receiver of ``batch`` realizations. ``measure`` calls must come in
    increasing time order: the shaping filter carries its state from one call to the next."""

    def __init__(self, cfg: GnssErrorConfig, batch: int, rng: np.random.Generator):
        self.cfg = cfg
        self.batch = int(batch)
        self._rng = rng
        b = self.batch
        #: systematic position error (B, 3), NED m
        self.pos_sys_ned_m = cfg.sigma_pos_sys_ned_m * rng.standard_normal((b, 3))
        #: systematic velocity error (B, 3), NED m/s
        self.vel_sys_n_mps = cfg.vel_sys_2sigma_mps / 2.0 * rng.standard_normal((b, 3))
        self._beta = 1.0 / cfg.pos_rand_tau_s
        s = cfg.sigma_pos_rand_m
        # shaping state (B, 3, 2): [error m, its rate m/s], stationary
        self._x = rng.standard_normal((b, 3, 2)) * np.array([s, s * self._beta])
        self._t_last_s: float | None = None
        self._cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        # jamming noise: its own draws, so a threat leaves the nominal errors as they were
        self._jam_rng = np.random.default_rng(JAM_SEED)

    def _advance(self, dt_s: float) -> None:
        if dt_s < 0.0:
            raise ValueError("GNSS epochs must not go backwards in time")
        if dt_s == 0.0 or self.cfg.sigma_pos_rand_m == 0.0:
            return
        key = round(dt_s, 9)
        if key not in self._cache:
            self._cache[key] = shaping_filter_matrices(self._beta, self.cfg.sigma_pos_rand_m,
                                                       key)
        phi, L = self._cache[key]
        w = self._rng.standard_normal(self._x.shape)
        self._x = self._x @ phi.T + w @ L.T

    def measure(self, traj, t_epochs_s, threats=()) -> GnssBatch:
        """GNSS output at the epoch times ``t_epochs_s`` (J,) s along the truth ``traj``
        (anything with ``state_at``), under the ``threats`` (:class:`GnssThreat`): their
        offsets are part of the reported error (``pos_err_ned_m``, ``vel_err_n_mps``)."""
        cfg = self.cfg
        t = np.atleast_1d(np.asarray(t_epochs_s, dtype=float))
        j, b = t.size, self.batch
        rand = np.empty((j, b, 3))
        for i in range(j):
            if self._t_last_s is not None:
                self._advance(t[i] - self._t_last_s)
            self._t_last_s = float(t[i])
            rand[i] = self._x[..., 0]
        jam, lost = jamming(threats, t)
        d_ned, _ = offsets(threats, t)
        _, d_rate = offsets(threats, t - cfg.vel_latency_s)
        t_app = apparent_time(threats, t)
        pos_err = self.pos_sys_ned_m + rand + d_ned[:, None, :]
        if cfg.pos_white_2sigma_m > 0.0:     # drawn only when there is one: other streams unchanged
            pos_err = pos_err + cfg.pos_white_2sigma_m / 2.0 * self._rng.standard_normal((j, b, 3))
        if (jam > 1.0).any():                    # jamming: extra white noise
            extra = (jam - 1.0)[:, None, None] * cfg.sigma_pos_rand_m
            pos_err = pos_err + extra * self._jam_rng.standard_normal((j, b, 3))

        st_p = traj.state_at(t_app - cfg.pos_latency_s)
        r_n, r_e = earth.radii_m(st_p.lat_rad)
        lat = st_p.lat_rad[:, None] + pos_err[..., 0] / (r_n + st_p.h_m)[:, None]
        lon = st_p.lon_rad[:, None] + pos_err[..., 1] / (
            (r_e + st_p.h_m) * np.cos(st_p.lat_rad))[:, None]
        h = st_p.h_m[:, None] - pos_err[..., 2]

        st_v = traj.state_at(t_app - cfg.vel_latency_s)
        white = cfg.vel_white_2sigma_mps / 2.0 * self._rng.standard_normal((j, b, 3))
        if (jam > 1.0).any():
            white = white + (cfg.vel_white_2sigma_mps / 2.0 * (jam - 1.0)[:, None, None]
                             * self._jam_rng.standard_normal((j, b, 3)))
        vel_err = self.vel_sys_n_mps + white + d_rate[:, None, :]
        v_n = st_v.v_n_mps[:, None, :] + vel_err

        sys_h, _, sys_v = cfg.sigma_pos_sys_ned_m
        sr = np.hypot(cfg.sigma_pos_rand_m, cfg.pos_white_2sigma_m / 2.0)
        scatter = (np.exp(cfg.sigma_report_variation * self._rng.standard_normal((j, b)))
                   * jam[:, None])
        sigma_h = np.hypot(sys_h, sr) * scatter
        sigma_v = np.hypot(sys_v, sr) * scatter
        sigma_vel = np.hypot(cfg.vel_sys_2sigma_mps, cfg.vel_white_2sigma_mps) / 2.0 * scatter

        ready = np.broadcast_to((t >= cfg.time_to_first_fix_s)[:, None], (j, b))
        valid = ready & ~(in_outage(t, cfg.outages) | lost)[:, None]
        if cfg.dropout_prob > 0.0:
            valid = valid & (self._rng.random((j, b)) >= cfg.dropout_prob)
        return GnssBatch(t, lat, lon, h, v_n, sigma_h, sigma_v, sigma_vel, ready.copy(),
                         np.array(valid), pos_err, rand, vel_err, white)
