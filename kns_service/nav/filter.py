"""The navigation filter: strapdown INS + error-state closed-loop Kalman filter, batched.

Wires the mechanization, the error model and the Kalman engine. The INS runs at the IMU
rate on bias-compensated increments; the covariance is propagated at ``cov_rate_hz``;
measurement models (``kns_service.aiding``) hand in ``(innovation, H, R)``; estimated
INS errors are fed back after every update and their states reset. Pure: no I/O, no
clock; time is the IMU timeline handed in.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from ..aiding.baro import BaroConfig
from ..aiding.drag import DragConfig
from ..aiding.sideslip import SideslipConfig
from ..aiding.heading import HeadingConfig
from ..aiding.zupt import ZuptConfig
from ..aiding.radar_altitude import RadarAltitudeConfig
from ..aiding.rvs_velocity import DopplerConfig
from ..aiding.spoofing import SpoofConfig
from ..configschema import param
from . import earth
from .consistency import NisMonitor
from .attitude import (as_batch, quat_mul, quat_mul_rows, quat_normalize,
                       quat_normalize_rows, quat_to_dcm, rotvec_to_quat_rows)
from .error_model import (ErrorModelConfig, SamplingError, continuous_F, misalignment_matrix,
                          noise_psd, rate_attitude_psd, static_transition)
from .kalman import chi2_gate, guard_covariance, predict_blocks, transition, update
from .state_layout import StateLayout
from .strapdown import NavState, Strapdown

HISTORY_ATTITUDE_CORRECTION_RAD = 1e-3
# the kinematic acceleration of the history is the velocity change over this baseline,
# centred: a one-sample difference carries the accelerometer's noise (for a vibrating
# MEMS IMU ~1 m/s^2 at 50 Hz), which the latency state would take for acceleration
ACCEL_BASELINE_S = 0.2
PAPER_BLOCKS = ("dv_h", "psi", "tau_gnss")
FULL_BLOCKS = ("dr", "dv", "psi", "bg", "ba", "tau_gnss", "gnss_pb", "gnss_pc", "gnss_vb")
PAPER_RVS_BLOCKS = ("gamma", "tau_rvs")
FULL_RVS_BLOCKS = ("gamma", "tau_rvs", "k_rvs")
DRAG_BLOCKS = ("wind", "drag_mu", "drag_c")
# the blocks whose estimates live in ``SensorEstimates.extra`` (name -> (B, size))
EXTRA_BLOCKS = ("mg", "gamma", "tau_rvs", "k_rvs") + DRAG_BLOCKS + ("baro_bias", "heading_bias")


@dataclass(frozen=True)
class InitialSigma:
    """1-sigma of the initial error state (used where the state has the block)."""

    pos_h_m: float = param(200.0, min=0.0, unit="m")
    pos_v_m: float = param(50.0, min=0.0, unit="m")
    vel_mps: float = param(0.5, min=0.0, unit="m/s")
    tilt_rad: float = param(1e-3, min=0.0, unit="rad")
    heading_rad: float = param(0.05, min=0.0, unit="rad")
    tau_gnss_s: float = param(0.3, min=0.0, unit="s")
    gamma_rad: float = param(0.012, min=0.0, unit="rad", doc="RVS antenna misalignment")
    tau_rvs_s: float = param(0.15, min=0.0, unit="s")
    k_rvs: float = param(0.01, min=0.0, doc="Doppler scale factor")


@dataclass(frozen=True)
class FilterConfig:
    """One configuration of the engine: which blocks, which measurements, which rates."""

    mode: str = param("full", choices=("paper", "full"))
    scale_factors: bool = param(False, doc="add gyro/accel scale-factor states (full only)")
    gyro_misalignment: bool = param(False, doc="add the six gyro misalignment states "
                                               "(full only)")
    cov_rate_hz: float = param(10.0, min=1.0, max=200.0, unit="Hz")
    gate_probability: float = param(0.9999, min=0.5, max=1.0,
                                    doc="chi-square innovation gate; 1 = no gate")
    gnss_vel_latency_s: float = param(1.0, min=0.0, max=3.0, unit="s",
                                      doc="nominal latency compensated from INS history")
    gnss_heading_alignment: bool = param(True, doc="at acquisition, heading from GNSS "
                                         "velocity against the INS velocity")
    gnss_gap_reset_s: float = param(3.0, min=0.1, max=120.0, unit="s",
                                    doc="GNSS back after a gap this long: reset to it")
    gnss_use_position: bool = param(True)
    gnss_use_vertical_velocity: bool = param(True)
    gnss_pos_white_sigma_m: float = param(
        0.2, min=0.01, unit="m", doc="white position noise; the floor under the receiver's "
                                     "reported accuracy (docs/config.md, GNSS accuracy)")
    gnss_vel_sigma_mps: float = param(
        0.015, min=0.001, unit="m/s", doc="white velocity noise; the floor under the "
                                          "receiver's reported speed accuracy")
    rvs_states: bool = param(True, doc="estimate the RVS misalignment, latency (and "
                                       "Doppler scale in full)")
    rvs_learn_with_gnss: bool = param(True, doc="fuse the Doppler while GNSS is valid too")
    rvs_use_altitude: bool = param(True, doc="fuse the radar height (needs position states)")
    doppler: DopplerConfig = param(default_factory=DopplerConfig)
    radar_altitude: RadarAltitudeConfig = param(default_factory=RadarAltitudeConfig)
    drag: DragConfig = param(default_factory=DragConfig)
    sideslip: SideslipConfig = param(default_factory=SideslipConfig)
    heading: HeadingConfig = param(default_factory=HeadingConfig)
    baro: BaroConfig = param(default_factory=BaroConfig)
    zupt: ZuptConfig = param(default_factory=ZuptConfig)
    spoofing: SpoofConfig = param(default_factory=SpoofConfig)
    model: ErrorModelConfig = param(default_factory=ErrorModelConfig)
    initial: InitialSigma = param(default_factory=InitialSigma)

    def blocks(self) -> tuple[str, ...]:
        if self.mode == "paper":
            return PAPER_BLOCKS + (PAPER_RVS_BLOCKS if self.rvs_states else ())
        extra = (("sg", "sa") if self.scale_factors else ()) + (
            ("mg",) if self.gyro_misalignment else ())
        rvs = FULL_RVS_BLOCKS if self.rvs_states else ()
        drag = DRAG_BLOCKS if self.drag.enabled else ("wind",) if self.sideslip.enabled else ()
        baro = ("baro_bias",) if self.baro.enabled else ()
        heading = ("heading_bias",) if self.heading.enabled else ()
        return FULL_BLOCKS[:5] + extra + FULL_BLOCKS[5:] + rvs + drag + baro + heading

    def __post_init__(self):
        if self.drag.enabled and self.sideslip.enabled:
            raise ValueError("drag.enabled and sideslip.enabled: give one of them (the rotor "
                             "drag is a multirotor's model, zero sideslip a fixed-wing's)")

    @property
    def wind(self):
        """The model that owns the wind states' prior (wind_sigma_mps, wind_psd_m2ps3):
        the rotor drag's when fused, else the sideslip's."""
        return self.drag if self.drag.enabled else self.sideslip

    @classmethod
    def paper(cls) -> "FilterConfig":
        """The paper's reduced SINS+GNSS filter (SPEC §1.4)."""
        return cls(mode="paper", gnss_vel_latency_s=0.0, gnss_use_position=False,
                   gnss_heading_alignment=False, gate_probability=1.0,
                   rvs_learn_with_gnss=False, rvs_use_altitude=False,
                   gnss_use_vertical_velocity=False, initial=InitialSigma(tau_gnss_s=1.0))


@dataclass
class SensorEstimates:
    """Estimated sensor errors used to compensate the IMU and the aiding sources (B, ...)."""

    gyro_bias_radps: np.ndarray
    accel_bias_mps2: np.ndarray
    gyro_scale: np.ndarray
    accel_scale: np.ndarray
    tau_gnss_s: np.ndarray
    extra: dict = field(default_factory=dict)


@dataclass
class UpdateStatus:
    """What one measurement update did, per realization."""

    name: str
    innovation: np.ndarray       # (B, m)
    nis: np.ndarray              # (B,) normalized innovation squared
    accepted: np.ndarray         # (B,) bool
    rejected_gate: np.ndarray    # (B,) bool


REFERENCE_GATE_PROBABILITY = 0.9999    # test ratios when the innovation gate is off


class NavFilter:
    """Strapdown INS with a closed-loop error-state Kalman filter for B realizations."""

    def __init__(self, cfg: FilterConfig, nav0: NavState, imu_dt_s: float,
                 t0_s: float = 0.0, history_s: float = 3.0, sampled_rates: bool = False):
        self.cfg = cfg
        self.layout = StateLayout(cfg.blocks())
        self.ins = Strapdown(nav0)
        B = np.shape(nav0.lat_rad)[0]
        self.B = B
        self.t_s = float(t0_s)            # time of the INS solution on the fusion timeline
        self.imu_dt_s = imu_dt_s
        self.x = np.zeros((B, self.layout.n))
        self.P = np.broadcast_to(self._initial_P(), (B, self.layout.n, self.layout.n)).copy()
        self.q_psd = noise_psd(self.layout, cfg.model)
        if "wind" in self.layout:
            self.q_psd[self.layout["wind"]] = cfg.wind.wind_psd_m2ps3
        if "baro_bias" in self.layout:
            self.q_psd[self.layout["baro_bias"]] = cfg.baro.bias_psd_m2ps
        if "heading_bias" in self.layout:
            self.q_psd[self.layout["heading_bias"]] = cfg.heading.bias_psd_rad2ps
        self.est = SensorEstimates(np.zeros((B, 3)), np.zeros((B, 3)), np.zeros((B, 3)),
                                   np.zeros((B, 3)), np.full(B, cfg.gnss_vel_latency_s),
                                   {"mg": np.zeros((B, 6)), "gamma": np.zeros((B, 3)),
                                    "tau_rvs": np.full((B, 1), cfg.doppler.latency_s),
                                    "k_rvs": np.zeros((B, 1)), "wind": np.zeros((B, 2)),
                                    "drag_mu": np.tile(cfg.drag.mu_per_s, (B, 1)),
                                    "drag_c": np.zeros((B, 2)),
                                    "baro_bias": np.zeros((B, 1)),
                                    "heading_bias": np.zeros((B, 1))})
        # what the GNSS latency is reset to at an in-motion heading alignment (value s,
        # sigma s): the configured nominal, or a stored calibration (nav.calibration)
        self.tau_gnss_prior = (cfg.gnss_vel_latency_s, cfg.initial.tau_gnss_s)
        self._feedback_idx = np.array(self.layout.feedback_indices(), dtype=np.int64)
        self._nav_starts = np.array([self.layout[b].start if b in self.layout else -1
                                     for b in ("dr", "dv", "dv_h", "psi")])
        self._block_indices: dict[tuple, list[int]] = {}      # blocks -> their states
        self._gyro_N = None               # estimated gyro misalignment matrix, once learnt
        self._cov_dt_s = 1.0 / cfg.cov_rate_hz
        self._static_phi = {}                 # interval -> constant transition
        self._acc_t = 0.0
        self._acc_dth = np.zeros((B, 3))
        self._acc_dv = np.zeros((B, 3))
        # an IMU of rate samples (MAVLink, logs), not increments: the full model's INS
        # noise adds what integrating them misses between samples
        self._sampling = (SamplingError(B) if sampled_rates and "dv" in self.layout
                          and "psi" in self.layout else None)
        n_hist = int(np.ceil(history_s / imu_dt_s)) + 3
        self._hist_v = np.zeros((n_hist, B, 3))
        self._hist_f = np.zeros((n_hist, B, 3))
        self._hist_p = np.zeros((n_hist, B, 3))    # lat_rad, lon_rad, h_m
        self._hist_q = np.zeros((n_hist, B, 4))    # q_nb
        self._hist_t = np.full(n_hist, -np.inf)
        self._hist_i = 0
        self._hist_order_at = -1          # _hist_i at which _hist_order was found
        self._hist_order = None
        self.counters = {"gate_rejected": np.zeros(B, int), "updates": np.zeros(B, int)}
        # latest innovation test ratio per update name: (NIS / gate threshold (B,), t_s)
        self.test_ratios: dict[str, tuple[np.ndarray, float]] = {}
        self.nis = NisMonitor(B)              # windowed NIS of every update name

    # --- covariance ---------------------------------------------------------------
    def _initial_P(self):
        L, s = self.layout, self.cfg.initial
        d = np.zeros(L.n)
        m = self.cfg.model

        def put(block, value):
            if block in L:
                d[L[block]] = np.asarray(value) ** 2

        put("dr", [s.pos_h_m, s.pos_h_m, s.pos_v_m])
        put("dv", [s.vel_mps] * 3)
        put("dv_h", [s.vel_mps] * 2)
        put("psi", [s.tilt_rad, s.tilt_rad, s.heading_rad])
        put("bg", [m.gyro_bias_sigma_radps] * 3)
        put("ba", [m.accel_bias_sigma_mps2] * 3)
        put("sg", [m.gyro_scale_sigma] * 3)
        put("sa", [m.accel_scale_sigma] * 3)
        put("mg", [m.gyro_misalign_sigma_rad] * 6)
        put("tau_gnss", s.tau_gnss_s)
        put("gamma", [s.gamma_rad] * 3)
        put("tau_rvs", s.tau_rvs_s)
        put("k_rvs", s.k_rvs)
        put("wind", [self.cfg.wind.wind_sigma_mps] * 2)
        put("drag_mu", [self.cfg.drag.mu_sigma_per_s] * 2)
        put("drag_c", [self.cfg.drag.offset_sigma_mps2] * 2)
        put("baro_bias", self.cfg.baro.bias_sigma_m)
        put("heading_bias", np.radians(self.cfg.heading.bias_sigma_deg))
        put("gnss_pb", [m.gnss_pos_sys_h_sigma_m, m.gnss_pos_sys_h_sigma_m,
                        m.gnss_pos_sys_v_sigma_m])
        if "gnss_pc" in L:
            beta = 1.0 / m.gnss_pos_corr_tau_s
            d[L["gnss_pc"]] = np.tile([m.gnss_pos_corr_sigma_m**2,
                                       (beta * m.gnss_pos_corr_sigma_m) ** 2], 3)
        put("gnss_vb", [m.gnss_vel_sys_sigma_mps] * 3)
        return np.diag(d)

    def _ins_transition(self, T: float):
        """(Phi of the INS blocks (B, m, m), noise PSD (n,) or (B, n)) over the T seconds
        accumulated since the last propagation."""
        s = self.ins.state
        f_b = self._acc_dv / T
        w_b = self._acc_dth / T
        C_nb = quat_to_dcm(s.q_nb)
        F = continuous_F(self.layout, self.cfg.model, C_nb, f_b, w_b,
                         s.lat_rad, s.h_m, s.v_n_mps)
        Phi = transition(F, T)
        q = self.q_psd
        if "psi" in self.layout:
            q = np.empty((self.B, self.layout.n))
            q[:] = self.q_psd
            q[:, self.layout["psi"]] += rate_attitude_psd(self.layout, self.cfg.model, C_nb, w_b)
        if self._sampling is not None:
            C2 = C_nb * C_nb                     # diagonal of C diag(var) C^T, to the nav axes
            var_th, var_v = self._sampling.peek()
            q[:, self.layout["psi"]] += np.einsum("bij,bj->bi", C2, var_th) / T
            q[:, self.layout["dv"]] += np.einsum("bij,bj->bi", C2, var_v) / T
        return Phi, q

    def propagate_covariance(self) -> None:
        """Propagate x and P over the time accumulated since the last propagation."""
        T = self._acc_t
        if T <= 0.0:
            return
        Phi, q = self._ins_transition(T)
        key = round(T, 4)       # IMU steps jitter by microseconds: 0.1 ms classes suffice
        if key not in self._static_phi:
            self._static_phi[key] = static_transition(self.layout, self.cfg.model, T)
        self.x, self.P = predict_blocks(self.x, self.P, Phi, self._static_phi[key], q, T)
        if self._sampling is not None:
            self._sampling.reset()
        self._acc_t = 0.0
        self._acc_dth[:] = 0.0
        self._acc_dv[:] = 0.0

    def velocity_noise_over(self, tau_s):
        """Variance (B, 3) of the INS velocity noise accumulated over ``tau_s`` (B,) s: a
        measurement of the velocity ``tau_s`` ago misses it, as the state at t already
        holds it (added to that measurement's R; zero in the paper's reduced model, which
        keeps the paper's equations)."""
        if "dv" not in self.layout:
            return np.zeros((self.B, 3))
        return np.asarray(tau_s, float)[:, None] * self.q_psd[self.layout["dv"]][None, :]

    def ins_covariance_now(self):
        """Covariance of the INS blocks (B, n_ins, n_ins) at ``t_s``: P propagated over the
        time since the last propagation (up to 1 / cov_rate_hz) without committing it, so
        that a reported covariance includes the noise of that time. The transition is
        block-diagonal, so the INS blocks need no other state."""
        m, T = self.layout.n_ins, self._acc_t
        P_ii = self.P[:, :m, :m]
        if T <= 0.0:
            return P_ii.copy()
        Phi, q = self._ins_transition(T)
        q_ins = np.broadcast_to(q, (self.B, self.layout.n))[:, :m]
        idx = np.arange(m)
        P = Phi @ P_ii @ np.swapaxes(Phi, -1, -2)
        P[:, idx, idx] += q_ins * T
        return P

    # --- INS ----------------------------------------------------------------------
    def compensate(self, dtheta_b_rad, dv_b_mps, dt_s):
        """Increments corrected with the estimated biases, scale factors and gyro
        misalignment."""
        e = self.est
        u = dtheta_b_rad - e.gyro_bias_radps * dt_s
        dth = u / (1.0 + e.gyro_scale)
        if self._gyro_N is not None:     # (I + N)^-1 ~ I - N: N is of order 1e-4
            dth = dth - np.einsum("bij,bj->bi", self._gyro_N, u)
        dv = (dv_b_mps - e.accel_bias_mps2 * dt_s) / (1.0 + e.accel_scale)
        return dth, dv

    def propagate(self, dtheta_b_rad, dv_b_mps, dt_s) -> NavState:
        """One IMU interval: compensation, mechanization, history, covariance when due."""
        dth, dv = self.compensate(dtheta_b_rad, dv_b_mps, dt_s)
        if self._sampling is not None:
            self._sampling.push(dth, dv, dt_s)
        s = self.ins.step(dth, dv, dt_s)
        self.t_s += dt_s
        _record(self._hist_i % len(self._hist_t), self.t_s, float(dt_s), s.lat_rad, s.lon_rad,
                s.h_m, s.v_n_mps, s.q_nb, self.ins.last_dv_sf_n,
                np.ascontiguousarray(dth), np.ascontiguousarray(dv), self._hist_t,
                self._hist_v, self._hist_f, self._hist_p, self._hist_q, self._acc_dth,
                self._acc_dv)
        self._hist_i += 1
        self._acc_t += dt_s
        if self._acc_t >= self._cov_dt_s - 1e-9:
            self.propagate_covariance()
        return s

    def history_at(self, t_s, with_attitude: bool = False):
        """INS velocity v_n (m/s), kinematic acceleration dv_n/dt (m/s^2) and specific
        force f_n (m/s^2) at times t_s (B,), interpolated from the IMU-rate history; with
        ``with_attitude`` also q_nb."""
        hist = self._history()
        if hist is None:                                      # just reset: the present only
            s, zero = self.ins.state, np.zeros((self.B, 3))
            return (s.v_n_mps, zero, zero, s.q_nb) if with_attitude else (s.v_n_mps, zero, zero)
        ring, ht = hist
        B = self.B
        v, a, f = np.empty((B, 3)), np.empty((B, 3)), np.empty((B, 3))
        q = np.empty((B, 4))
        _history_at(ht, ring, as_batch(t_s, (self.B,)), ACCEL_BASELINE_S, self._hist_v,
                    self._hist_f, self._hist_q, with_attitude, v, a, f, q)
        return (v, a, f, q) if with_attitude else (v, a, f)

    def position_at(self, t_s):
        """INS (lat_rad, lon_rad, h_m) at times t_s (B,), from the IMU-rate history."""
        hist = self._history()
        if hist is None:
            s = self.ins.state
            return s.lat_rad, s.lon_rad, s.h_m
        ring, ht = hist
        p = np.empty((self.B, 3))
        _interpolate(ht, ring, as_batch(t_s, (self.B,)), self._hist_p, p)
        return p[:, 0], p[:, 1], p[:, 2]

    def _history(self):
        """(ring indices in time order, their times) of the history buffers, or None
        while fewer than two entries are held (just reset); found once per entry."""
        if self._hist_order_at != self._hist_i:
            n = len(self._hist_t)
            order = (np.arange(n) + self._hist_i) % n            # oldest first
            ring = order[np.isfinite(self._hist_t[order])]
            self._hist_order = (ring, self._hist_t[ring]) if len(ring) >= 2 else None
            self._hist_order_at = self._hist_i
        return self._hist_order

    def _forget_history(self) -> None:
        """Empty the history (after a reset of the solution)."""
        self._hist_t[:] = -np.inf
        self._hist_order_at = -1

    # --- updates ------------------------------------------------------------------
    def apply_update(self, name, innov, H, R, mask=None, gate=True,
                     frozen=()) -> UpdateStatus:
        """Kalman update with a measurement model's (innovation, H, R), then feedback.
        Blocks in ``frozen`` are considered but not corrected."""
        self.propagate_covariance()
        innov = innov - np.einsum("bij,bj->bi", H, self.x)
        thr = chi2_gate(innov.shape[1], self.cfg.gate_probability) if gate else None
        self.x, self.P, nis, acc = update(self.x, self.P, innov, H, R, thr, mask,
                                          self._state_indices(tuple(frozen)))
        self.P = guard_covariance(self.P)
        considered = np.ones(self.B, bool) if mask is None else mask
        rejected = considered & ~acc
        self.counters["gate_rejected"] += rejected
        per_source = self.counters.get(f"{name}_rejected")
        if per_source is None:
            per_source = self.counters[f"{name}_rejected"] = np.zeros(self.B, int)
        per_source += rejected
        self.counters["updates"] += acc
        self._test_ratio(name, nis, innov.shape[1], thr, considered)
        self.nis.observe(name, nis, innov.shape[1], considered, thr)
        self.feedback()
        return UpdateStatus(name, innov, nis, acc, rejected)

    def _state_indices(self, blocks) -> list[int]:
        """Indices of the states of those ``blocks`` that the layout has."""
        idx = self._block_indices.get(blocks)
        if idx is None:
            L = self.layout
            idx = self._block_indices[blocks] = [i for b in blocks if b in L
                                                 for i in range(L[b].start, L[b].stop)]
        return idx

    def _test_ratio(self, name, nis, dof, thr, considered) -> None:
        """Keep NIS / gate threshold of the realizations ``considered`` (> 1: rejected);
        with the gate off, against the threshold of ``REFERENCE_GATE_PROBABILITY``."""
        if thr is None or not math.isfinite(thr):
            thr = chi2_gate(dof, REFERENCE_GATE_PROBABILITY)          # cached
        old = self.test_ratios.get(name)
        old = np.full(self.B, np.nan) if old is None else old[0]
        self.test_ratios[name] = (np.where(considered, nis / thr, old), self.t_s)

    def feedback(self) -> None:
        """Move the estimated INS errors into the solution and sensor estimates; reset.
        Position, velocity and attitude (and their history, which the latency-compensated
        measurements read) in a compiled loop over the realizations, see _feed_back_nav."""
        L, x, s = self.layout, self.x, self.ins.state
        B = self.B
        lat, lon, h = np.empty(B), np.empty(B), np.empty(B)
        v_n, q_nb = np.empty((B, 3)), np.empty((B, 4))
        dq = np.empty((B, 4))
        psi_max = _feed_back_nav(x, self._nav_starts, as_batch(s.lat_rad, (B,)),
                                 as_batch(s.lon_rad, (B,)), as_batch(s.h_m, (B,)),
                                 as_batch(s.v_n_mps, (B, 3)), as_batch(s.q_nb, (B, 4)),
                                 self._hist_p, self._hist_v, lat, lon, h, v_n, q_nb, dq)
        s.lat_rad, s.lon_rad, s.h_m, s.v_n_mps, s.q_nb = lat, lon, h, v_n, q_nb
        if psi_max > HISTORY_ATTITUDE_CORRECTION_RAD:
            # a large correction (alignment): the attitude history follows; small ones
            # change the RVS velocity prediction by less than V * 1e-3 for one latency
            self._hist_q = quat_mul(dq[None], self._hist_q)
        e = self.est
        if "bg" in L:
            e.gyro_bias_radps = e.gyro_bias_radps + x[:, L["bg"]]
        if "ba" in L:
            e.accel_bias_mps2 = e.accel_bias_mps2 + x[:, L["ba"]]
        if "sg" in L:
            e.gyro_scale = e.gyro_scale + x[:, L["sg"]]
        if "sa" in L:
            e.accel_scale = e.accel_scale + x[:, L["sa"]]
        if "tau_gnss" in L:
            e.tau_gnss_s = e.tau_gnss_s + x[:, L["tau_gnss"]][:, 0]
        for name in EXTRA_BLOCKS:
            if name in L:
                e.extra[name] = e.extra[name] + x[:, L[name]]
        if "mg" in L:
            self._gyro_N = misalignment_matrix(e.extra["mg"])
        x[:, self._feedback_idx] = 0.0

    def inflate(self, block: str, sigma) -> None:
        """Add sigma^2 (per state of ``block``, in the block's unit) to the variances of
        ``block`` in every realization: uncertainty the model did not see accrue (e.g. an
        IMU gap bridged by holding the rates)."""
        sl = self.layout[block]
        idx = np.arange(sl.start, sl.stop)
        self.P[:, idx, idx] += np.broadcast_to(np.asarray(sigma, float) ** 2, idx.shape)

    def restore_estimates(self, mask, values: dict, variances: dict) -> None:
        """Set the estimates of ``est.extra`` blocks (name -> (B, k) values, in the block's
        unit) where ``mask`` (B,) and decouple them from the other states, each variance
        the larger of ``variances`` (name -> (B, k)) and the current one: what was learnt
        since those values is discarded, not trusted."""
        m = np.flatnonzero(np.asarray(mask, bool))
        for name, v in values.items():
            idx = np.arange(self.layout[name].start, self.layout[name].stop)
            self.est.extra[name][m] = v[m]
            var = np.maximum(self.P[m][:, idx, idx], variances[name][m])
            rows = self.P[m]
            rows[:, idx, :] = 0.0
            rows[:, :, idx] = 0.0
            rows[:, idx, idx] = var
            self.P[m] = rows

    def turn_heading(self, d_psi_rad) -> None:
        """Turn the solution by ``d_psi_rad`` (B,) about the navigation frame's down axis
        (a heading aligned from outside the filter): the attitude, the velocity and the
        history of velocity, specific force and attitude (the INS integrated them with the
        heading that was wrong by as much)."""
        d = np.asarray(d_psi_rad, float)
        dq = np.zeros((self.B, 4))
        dq[:, 0], dq[:, 3] = np.cos(0.5 * d), np.sin(0.5 * d)
        c, sn = np.cos(d), np.sin(d)

        def turn(v):                                   # (..., B, 3) about down
            out = v.copy()
            out[..., 0] = c * v[..., 0] - sn * v[..., 1]
            out[..., 1] = sn * v[..., 0] + c * v[..., 1]
            return out
        s = self.ins.state
        s.q_nb = quat_normalize(quat_mul(dq, s.q_nb))
        s.v_n_mps = turn(s.v_n_mps)
        self._hist_v, self._hist_f = turn(self._hist_v), turn(self._hist_f)
        self._hist_q = quat_normalize(quat_mul(dq[None], self._hist_q))

    def couple_tilt_to_accel_bias(self) -> None:
        """After levelling at rest: the tilt error is the accelerometer bias's image,
        [f_n x] psi + C_nb ba = 0 horizontally with f_n = (0, 0, -g), so psi_N = (C_nb ba)_E
        / g and psi_E = -(C_nb ba)_N / g. Adds that part (L P_ba L^T, and the cross terms
        L P_ba) to the tilt prior, which keeps the levelling's other errors."""
        L = self.layout
        if "psi" not in L or "ba" not in L:
            return
        s = self.ins.state
        g = earth.gravity_mps2(s.lat_rad, s.h_m)
        swap = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
        Lm = (swap @ quat_to_dcm(s.q_nb)) / g[:, None, None]             # (B, 2, 3)
        ip = np.arange(L["psi"].start, L["psi"].start + 2)
        ib = np.arange(L["ba"].start, L["ba"].stop)
        P_ba = self.P[:, ib][:, :, ib]
        cross = Lm @ P_ba                                                  # (B, 2, 3)
        self.P[:, ip[:, None], ip[None, :]] += cross @ np.swapaxes(Lm, -1, -2)
        self.P[:, ip[:, None], ib[None, :]] += cross
        self.P[:, ib[:, None], ip[None, :]] += np.swapaxes(cross, -1, -2)

    def reset_states(self, block: str, index: int, sigma, mask) -> None:
        """Set one state's variance to sigma^2 (per realization) and clear its
        correlations, for the realizations in ``mask`` (after an external alignment)."""
        i = self.layout[block].start + index
        P = self.P[mask]
        P[:, i, :] = 0.0
        P[:, :, i] = 0.0
        P[:, i, i] = np.broadcast_to(np.asarray(sigma, float) ** 2, mask.shape)[mask]
        self.P[mask] = P

    def _fix_error_map(self, block):
        """G with (reset state) = G x_fix_error + white: the fix's modelled error states
        (GNSS systematic and correlated position error, systematic velocity error)."""
        L = self.layout
        err_blocks = {"dr": ("gnss_pb", "gnss_pc"), "dv": ("gnss_vb",)}.get(block, ())
        m = L[block].stop - L[block].start
        G = np.zeros((m, L.n))
        for eb in err_blocks:
            if eb in L:
                step = 2 if eb == "gnss_pc" else 1          # the shaping filter's x states
                G[np.arange(m), L[eb].start + step * np.arange(m)] = 1.0
        return G

    def reset_position_velocity(self, lat_rad, lon_rad, h_m, v_n_mps, sigma_pos_ned_m,
                                sigma_vel_mps, mask=None) -> None:
        """Reset position and velocity to an external fix (GNSS-on, GNSS back), corrected
        by the fix's currently estimated errors; the covariance of the reset states is
        rebuilt from dr = pb + pc_x + white, dv = vb + white (white: the given sigmas)."""
        mask = np.ones(self.B, bool) if mask is None else mask
        self.propagate_covariance()
        s, L = self.ins.state, self.layout
        lat, lon, h = (np.asarray(a, float) for a in (lat_rad, lon_rad, h_m))
        v_n = np.array(v_n_mps, dtype=float)
        if "dr" in L:
            e = np.einsum("ij,bj->bi", self._fix_error_map("dr"), self.x)   # NED, m
            r_n, r_e = earth.radii_m(lat)
            lat = lat - e[:, 0] / (r_n + h)
            lon = lon - e[:, 1] / ((r_e + h) * np.cos(lat))
            h = h + e[:, 2]
        if "dv" in L:
            v_n = v_n - np.einsum("ij,bj->bi", self._fix_error_map("dv"), self.x)
        s.lat_rad = np.where(mask, lat, s.lat_rad)
        s.lon_rad = np.where(mask, lon, s.lon_rad)
        s.h_m = np.where(mask, h, s.h_m)
        s.v_n_mps = np.where(mask[:, None], v_n, s.v_n_mps)
        self.ins.reset_history()
        for block, sig in (("dr", sigma_pos_ned_m), ("dv", sigma_vel_mps),
                           ("dv_h", np.asarray(sigma_vel_mps)[..., :2])):
            if block not in L:
                continue
            sl = L[block]
            m = sl.stop - sl.start
            G = self._fix_error_map(block)
            P = self.P[mask]
            cross_cov = G @ P                     # (Bm, m, n)
            P[:, sl, :] = cross_cov
            P[:, :, sl] = np.swapaxes(cross_cov, -1, -2)
            sig_b = np.broadcast_to(np.asarray(sig, float), (self.B, m))[mask]   # per realization
            P[:, sl, sl] = cross_cov @ G.T + np.eye(m) * sig_b[:, None, :] ** 2
            self.P[mask] = P
        self._forget_history()


@njit(cache=True, error_model="numpy")
def _bracket(ht, t):
    """Where time t (s, the filter's IMU timeline) falls in the history's times ht (s,
    oldest first): (t clipped to [ht[0], ht[-1]] as np.clip does, the index j in ht of
    the entry at or before it (at most n - 2), the linear weight of entry j + 1)."""
    n = ht.shape[0]
    if t < ht[0]:
        t = ht[0]
    elif t > ht[n - 1]:
        t = ht[n - 1]
    j = min(max(np.searchsorted(ht, t) - 1, 0), n - 2)
    return t, j, (t - ht[j]) / (ht[j + 1] - ht[j])


@njit(cache=True, error_model="numpy")
def _blend(buf, ring, b, j, w, out):
    """out = buf[ring[j], b] (1 - w) + buf[ring[j + 1], b] w: a history buffer (n, B, m)
    of realization b blended between its entries j and j + 1 in time order (``ring``: the
    ring indices in time order); in the buffer's frame and units."""
    i0, i1 = ring[j], ring[j + 1]
    for c in range(buf.shape[2]):
        out[c] = buf[i0, b, c] * (1.0 - w) + buf[i1, b, c] * w


@njit(cache=True, error_model="numpy")
def _interpolate(ht, ring, t, buf, out):
    """out[b] = the history buffer buf (n, B, m) linearly interpolated at time t[b] (s,
    clipped to the history), in the buffer's frame and units (position_at: lat_rad,
    lon_rad, h_m)."""
    for b in range(t.shape[0]):
        _, j, w = _bracket(ht, t[b])
        _blend(buf, ring, b, j, w, out[b])


@njit(cache=True, error_model="numpy")
def _history_at(ht, ring, t, baseline, hist_v, hist_f, hist_q, with_q, v, a, f, q):
    """NavFilter.history_at per realization b at time t[b] (s, clipped to the history):
    the INS velocity v (NED m/s), specific force f (NED m/s^2) and, with ``with_q``, the
    attitude q (q_nb, normalized), linearly interpolated; the kinematic acceleration a
    (NED m/s^2) = the velocity change between the ends of the ``baseline`` (s) centred on
    that time (each end clipped again) over their interval."""
    lo, hi = np.empty(3), np.empty(3)
    for b in range(t.shape[0]):
        tb, j, w = _bracket(ht, t[b])
        _blend(hist_v, ring, b, j, w, v[b])
        _blend(hist_f, ring, b, j, w, f[b])
        if with_q:
            _blend(hist_q, ring, b, j, w, q[b])
        t_lo, j, w = _bracket(ht, tb - 0.5 * baseline)
        _blend(hist_v, ring, b, j, w, lo)
        t_hi, j, w = _bracket(ht, tb + 0.5 * baseline)
        _blend(hist_v, ring, b, j, w, hi)
        for c in range(3):
            a[b, c] = (hi[c] - lo[c]) / (t_hi - t_lo)
    if with_q:
        quat_normalize_rows(q, q)


@njit(cache=True, error_model="numpy")
def _record(i, t_s, dt_s, lat, lon, h, v_n, q_nb, dv_sf_n, dth, dv, hist_t, hist_v, hist_f,
            hist_p, hist_q, acc_dth, acc_dv):
    """History entry i (ring index) of the IMU interval just integrated, for every
    realization: time t_s (s), NED velocity v_n (m/s), NED specific force (the interval's
    specific-force increment dv_sf_n (m/s) / dt_s), position (lat, lon rad, h m) and
    attitude q_nb; and its body-frame increments dth (rad), dv (m/s) added to acc_dth,
    acc_dv, accumulated for the next covariance propagation."""
    hist_t[i] = t_s
    for b in range(lat.shape[0]):
        for c in range(3):
            hist_v[i, b, c] = v_n[b, c]
            hist_f[i, b, c] = dv_sf_n[b, c] / dt_s
            acc_dth[b, c] += dth[b, c]
            acc_dv[b, c] += dv[b, c]
        hist_p[i, b, 0], hist_p[i, b, 1], hist_p[i, b, 2] = lat[b], lon[b], h[b]
        for c in range(4):
            hist_q[i, b, c] = q_nb[b, c]


@njit(cache=True, error_model="numpy")
def _feed_back_nav(x, starts, lat, lon, h, v_n, q_nb, hist_p, hist_v,
                   lat_out, lon_out, h_out, v_out, q_out, dq):
    """The error states dr (NED m), dv (NED m/s; or dv_h, its horizontal part) and psi (NED
    rad) of x (B, n) (``starts``: their first indices, -1 absent) moved into the solution
    (lat, lon rad, h m; v_n NED m/s; q_nb): lat -= dr_N / (R_N + h), lon -= dr_E /
    ((R_E + h) cos lat), h += dr_D (radii at the estimate), v_n -= dv, C_true =
    exp([psi x]) C_est (``dq`` (B, 4) receives the rotation's quaternion), written to the
    ``*_out`` arrays; the position and velocity histories (n, B, 3) shifted by the same
    amounts in place. Returns the largest |psi| component (rad; 0 without psi)."""
    i_dr, i_dv, i_dvh, i_psi = starts[0], starts[1], starts[2], starts[3]
    B = x.shape[0]
    psi_max = 0.0
    psi = np.empty((B, 3))
    for b in range(B):
        lat_out[b], lon_out[b], h_out[b] = lat[b], lon[b], h[b]
        if i_dr >= 0:
            r_n, r_e = earth.radii_scalar_m(lat[b])
            d_lat = x[b, i_dr] / (r_n + h[b])
            d_lon = x[b, i_dr + 1] / ((r_e + h[b]) * np.cos(lat[b]))
            d_h = -x[b, i_dr + 2]
            lat_out[b], lon_out[b], h_out[b] = lat[b] - d_lat, lon[b] - d_lon, h[b] - d_h
            for k in range(hist_p.shape[0]):
                hist_p[k, b, 0] -= d_lat
                hist_p[k, b, 1] -= d_lon
                hist_p[k, b, 2] -= d_h
        for c in range(3):
            dv = 0.0
            if i_dv >= 0:
                dv = x[b, i_dv + c]
            elif i_dvh >= 0 and c < 2:
                dv = x[b, i_dvh + c]
            v_out[b, c] = v_n[b, c] - dv
            for k in range(hist_v.shape[0]):
                hist_v[k, b, c] -= dv
        for c in range(3):
            psi[b, c] = x[b, i_psi + c] if i_psi >= 0 else 0.0
            psi_max = max(psi_max, abs(psi[b, c]))
    if i_psi >= 0:
        rotvec_to_quat_rows(psi, dq)
        quat_mul_rows(dq, q_nb, q_out)
        quat_normalize_rows(q_out, q_out)
    else:
        q_out[:] = q_nb
    return psi_max
