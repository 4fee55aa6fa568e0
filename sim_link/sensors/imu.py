"""Truth error model of a strapdown IMU block, applied to true increments for a batch.

Per triad (gyros, accelerometers) and per realization the measured increment over one
interval of ``dt`` seconds is

    y_k = M x_k + (b + d_k) dt + n_k,      M = I + diag(s) + N

x_k the true increment (delta-angle rad, or delta-velocity m/s) in the body frame b;
b the turn-on bias (constant per realization); d_k the in-run drift, the sum of a first-order
Gauss-Markov process (stationary from the start, held constant over each interval) and a
random walk (zero at the start); s the scale-factor errors; N the off-diagonal
non-orthogonality/misalignment angles (rad, the six elements independent); n_k white noise
of standard deviation ``q sqrt(dt)`` (q the angle / velocity random walk). Optionally y_k is
quantized to a least significant bit with the residual carried to the next interval, so the
quantization error of the summed output stays within half an LSB.

Default levels (1 sigma per axis) are those of a tactical-grade unit with ring-laser gyros
and quartz pendulous accelerometers, chosen because the paper gives no IMU numbers; the
paper's "attitude after alignment about 10 arcmin, at the accelerometer-bias level" and
"gyro drift and scale factor add at most 5-10 arcmin" are consistent with them:

    gyro: turn-on bias 0.05 deg/h, in-run Gauss-Markov drift 0.01 deg/h with 600 s
          correlation time, ARW 0.005 deg/sqrt(h), scale factor 50 ppm, misalignment
          20 arcsec, no quantization (an RLG quantum is about 1-2 arcsec if wanted);
    accel: turn-on bias 1 mg, in-run drift 0.05 mg / 600 s, VRW 0.03 m/s/sqrt(h),
          scale factor 100 ppm, misalignment 20 arcsec, no quantization.

They are placeholders to be calibrated from config against the paper's Table 1.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.signal import lfilter

from kns_service.nav.error_model import ErrorModelConfig

from .common import (ARCSEC_RAD, DPH_PSH_RADPS_PSS, DPH_RADPS, DPSH_RADPSS, MG_MPS2,
                     MG_PSH_MPS2_PSS, MPS_PSH_MPS_PSS, PPM, check_non_negative)


MANOEUVRE_S = 20.0     # a turn or a roll-in: the time misalignment and scale errors build up over


@dataclass(frozen=True)
class ImuErrorConfig:
    """Truth IMU error levels; every random level is 1 sigma per axis."""

    gyro_bias_dph: float = 0.05               # turn-on bias, deg/h
    gyro_drift_sigma_dph: float = 0.01        # in-run Gauss-Markov drift, deg/h
    gyro_drift_tau_s: float = 600.0           # its correlation time, s (> 0; inf = constant)
    gyro_drift_rw_dph_per_sqrth: float = 0.0  # in-run rate random walk, (deg/h)/sqrt(h)
    gyro_scale_ppm: float = 50.0              # scale-factor error, ppm
    gyro_misalign_arcsec: float = 20.0        # each off-diagonal element of N, arcsec
    gyro_arw_dpsh: float = 0.005              # angle random walk, deg/sqrt(h)
    gyro_lsb_rad: float = 0.0                 # delta-angle quantum, rad (0 = none)
    accel_bias_mg: float = 1.0                # turn-on bias, mg
    accel_drift_sigma_mg: float = 0.05        # in-run Gauss-Markov drift, mg
    accel_drift_tau_s: float = 600.0          # its correlation time, s (> 0; inf = constant)
    accel_drift_rw_mg_per_sqrth: float = 0.0  # in-run bias random walk, mg/sqrt(h)
    accel_scale_ppm: float = 100.0            # scale-factor error, ppm
    accel_misalign_arcsec: float = 20.0       # each off-diagonal element of N, arcsec
    accel_vrw_mps_per_sqrth: float = 0.03     # velocity random walk, (m/s)/sqrt(h)
    accel_lsb_mps: float = 0.0                # delta-velocity quantum, m/s (0 = none)

    def __post_init__(self):
        check_non_negative(self, [f for f in self.__dataclass_fields__])
        if self.gyro_drift_tau_s <= 0.0 or self.accel_drift_tau_s <= 0.0:
            raise ValueError("drift correlation times must be > 0")

    def datasheet_belief(self, model: ErrorModelConfig) -> ErrorModelConfig:
        """The filter's sensor belief taken from this datasheet, as an integrator tunes a
        filter for a known IMU: noise densities, turn-on bias (plus the in-run drift) as
        the initial uncertainty, in-run drift with its correlation time, scale factors, and
        the gyro misalignment and scale factor as attitude noise per body rate (sigma^2
        times MANOEUVRE_S: an error proportional to the angle turned, spread as a random
        walk over one manoeuvre), and the misalignment also as the prior of its states. Everything else in ``model`` is kept (the in-run random
        walks, zero in the shipped scenarios, are not mapped)."""
        return replace(
            model,
            vrw_mps_per_sqrt_s=self.accel_vrw_mps_per_sqrth * MPS_PSH_MPS_PSS,
            arw_rad_per_sqrt_s=self.gyro_arw_dpsh * DPSH_RADPSS,
            gyro_bias_sigma_radps=math.hypot(self.gyro_bias_dph,
                                             self.gyro_drift_sigma_dph) * DPH_RADPS,
            gyro_bias_drift_sigma_radps=self.gyro_drift_sigma_dph * DPH_RADPS,
            gyro_bias_tau_s=self.gyro_drift_tau_s,
            accel_bias_sigma_mps2=math.hypot(self.accel_bias_mg,
                                             self.accel_drift_sigma_mg) * MG_MPS2,
            accel_bias_drift_sigma_mps2=self.accel_drift_sigma_mg * MG_MPS2,
            accel_bias_tau_s=self.accel_drift_tau_s,
            gyro_scale_sigma=self.gyro_scale_ppm * PPM,
            accel_scale_sigma=self.accel_scale_ppm * PPM,
            gyro_rate_psd_s=(self.gyro_misalign_arcsec * ARCSEC_RAD) ** 2 * MANOEUVRE_S,
            gyro_scale_rate_psd_s=(self.gyro_scale_ppm * PPM) ** 2 * MANOEUVRE_S,
            gyro_misalign_sigma_rad=self.gyro_misalign_arcsec * ARCSEC_RAD)


class TriadErrors:
    """Error realizations of one sensor triad for ``batch`` realizations, in SI units:
    rates in rad/s (or m/s^2), increments in rad (or m/s)."""

    def __init__(self, batch: int, rng: np.random.Generator, *, bias_sigma: float,
                 drift_sigma: float, drift_tau_s: float, drift_rw: float,
                 scale_sigma: float, misalign_sigma_rad: float, white: float, lsb: float):
        self._rng = rng
        self._drift_sigma = drift_sigma
        self._drift_tau_s = drift_tau_s
        self._drift_rw = drift_rw              # per sqrt(s)
        self._white = white                    # per sqrt(s)
        self._lsb = lsb
        #: turn-on bias (B, 3), rad/s or m/s^2
        self.bias = bias_sigma * rng.standard_normal((batch, 3))
        #: scale-factor errors (B, 3), dimensionless
        self.scale = scale_sigma * rng.standard_normal((batch, 3))
        off = misalign_sigma_rad * rng.standard_normal((batch, 3, 3))
        off[:, [0, 1, 2], [0, 1, 2]] = 0.0
        #: off-diagonal non-orthogonality / misalignment angles (B, 3, 3), rad
        self.misalign_rad = off
        #: full sensing matrix M = I + diag(scale) + misalign (B, 3, 3)
        self.matrix = np.eye(3) + off
        self.matrix[:, [0, 1, 2], [0, 1, 2]] += self.scale
        self._gm = drift_sigma * rng.standard_normal((batch, 3))   # stationary start
        self._gm_steps = 0                     # intervals processed, for the drift's hold
        self._rw = np.zeros((batch, 3))
        self._residual = np.zeros((batch, 3))

    @property
    def drift(self) -> np.ndarray:
        """In-run drift (B, 3) during the last processed interval, rad/s or m/s^2."""
        return self._gm + self._rw

    @property
    def total_bias(self) -> np.ndarray:
        """Turn-on bias plus current drift (B, 3), rad/s or m/s^2."""
        return self.bias + self.drift

    @property
    def quantization_residual(self) -> np.ndarray:
        """Carried quantization residual (B, 3): sum of unquantized minus quantized output."""
        return self._residual

    def _drift_sequence(self, k: int, dt_s: float) -> np.ndarray | None:
        """Drift held over each of the next ``k`` intervals (K, B, 3); None if all zero."""
        b = self._gm.shape[0]
        out = None
        if self._drift_sigma > 0.0:
            # The Gauss-Markov drift moves on a coarse step (1 s, or tau / 100 if shorter,
            # never below dt) and is held in between: exact at those instants and a
            # negligible change of the increments for correlation times of minutes.
            hold = max(1, int(round(min(1.0, self._drift_tau_s / 100.0) / dt_s)))
            g = self._gm_steps + np.arange(k)
            coarse = g // hold - self._gm_steps // hold      # 0 = the current value
            n_new = int(coarse[-1]) if k else 0
            phi = np.exp(-hold * dt_s / self._drift_tau_s)
            if n_new:
                w = self._rng.standard_normal((n_new, b, 3))
                new = lfilter([self._drift_sigma * np.sqrt(1.0 - phi * phi)], [1.0, -phi], w,
                              axis=0, zi=phi * self._gm[None])[0]
                values = np.concatenate([self._gm[None], new])
            else:
                values = self._gm[None]
            gm = values[coarse]
            self._gm = values[-1].copy()
            self._gm_steps += k
            out = gm
        if self._drift_rw > 0.0:
            w = self._rng.standard_normal((k, b, 3))
            rw = self._rw + np.cumsum(self._drift_rw * np.sqrt(dt_s) * w, axis=0)
            self._rw = rw[-1].copy()
            out = rw if out is None else out + rw
        return out

    def apply(self, x_true, dt_s: float) -> np.ndarray:
        """Measured increments (K, B, 3) from true increments ``x_true`` (K, 3) or
        (K, B, 3) over intervals of ``dt_s`` seconds."""
        x = np.asarray(x_true, dtype=float)
        k, b = x.shape[0], self.bias.shape[0]
        if x.ndim == 2:
            y = (x @ self.matrix.reshape(3 * b, 3).T).reshape(k, b, 3)   # M x, all b at once
        else:
            y = np.einsum("bij,kbj->kbi", self.matrix, np.broadcast_to(x, (k, b, 3)))
        y += self.bias * dt_s
        drift = self._drift_sequence(k, dt_s)
        if drift is not None:
            y += drift * dt_s
        if self._white > 0.0:
            y += self._white * np.sqrt(dt_s) * self._rng.standard_normal((k, b, 3))
        if self._lsb > 0.0 and k > 0:
            s = self._residual + np.cumsum(y, axis=0)
            q = self._lsb * np.round(s / self._lsb)
            self._residual = s[-1] - q[-1]
            y = np.diff(q, axis=0, prepend=np.zeros((1, b, 3)))
        return y


class ImuErrorModel:
    """Truth IMU errors of ``batch`` realizations; ``corrupt`` streams chunks of increments
    and carries drift and quantization state from one call to the next."""

    def __init__(self, cfg: ImuErrorConfig, batch: int, rng: np.random.Generator):
        self.cfg = cfg
        self.batch = int(batch)
        self.gyro = TriadErrors(
            self.batch, rng, bias_sigma=cfg.gyro_bias_dph * DPH_RADPS,
            drift_sigma=cfg.gyro_drift_sigma_dph * DPH_RADPS, drift_tau_s=cfg.gyro_drift_tau_s,
            drift_rw=cfg.gyro_drift_rw_dph_per_sqrth * DPH_PSH_RADPS_PSS,
            scale_sigma=cfg.gyro_scale_ppm * PPM,
            misalign_sigma_rad=cfg.gyro_misalign_arcsec * ARCSEC_RAD,
            white=cfg.gyro_arw_dpsh * DPSH_RADPSS, lsb=cfg.gyro_lsb_rad)
        self.accel = TriadErrors(
            self.batch, rng, bias_sigma=cfg.accel_bias_mg * MG_MPS2,
            drift_sigma=cfg.accel_drift_sigma_mg * MG_MPS2, drift_tau_s=cfg.accel_drift_tau_s,
            drift_rw=cfg.accel_drift_rw_mg_per_sqrth * MG_PSH_MPS2_PSS,
            scale_sigma=cfg.accel_scale_ppm * PPM,
            misalign_sigma_rad=cfg.accel_misalign_arcsec * ARCSEC_RAD,
            white=cfg.accel_vrw_mps_per_sqrth * MPS_PSH_MPS_PSS, lsb=cfg.accel_lsb_mps)

    # realized parameters, SI units, for tests and truth-vs-estimate plots
    @property
    def gyro_bias_radps(self) -> np.ndarray:
        """Gyro turn-on bias (B, 3), rad/s, body axes."""
        return self.gyro.bias

    @property
    def gyro_total_bias_radps(self) -> np.ndarray:
        """Gyro turn-on bias plus in-run drift of the last processed interval (B, 3), rad/s."""
        return self.gyro.total_bias

    @property
    def gyro_scale(self) -> np.ndarray:
        """Gyro scale-factor errors (B, 3), dimensionless."""
        return self.gyro.scale

    @property
    def gyro_misalign_rad(self) -> np.ndarray:
        """Gyro off-diagonal misalignment angles (B, 3, 3), rad."""
        return self.gyro.misalign_rad

    @property
    def gyro_matrix(self) -> np.ndarray:
        """Gyro sensing matrix I + diag(scale) + misalign (B, 3, 3)."""
        return self.gyro.matrix

    @property
    def accel_bias_mps2(self) -> np.ndarray:
        """Accelerometer turn-on bias (B, 3), m/s^2, body axes."""
        return self.accel.bias

    @property
    def accel_total_bias_mps2(self) -> np.ndarray:
        """Accelerometer turn-on bias plus in-run drift of the last interval (B, 3), m/s^2."""
        return self.accel.total_bias

    @property
    def accel_scale(self) -> np.ndarray:
        """Accelerometer scale-factor errors (B, 3), dimensionless."""
        return self.accel.scale

    @property
    def accel_misalign_rad(self) -> np.ndarray:
        """Accelerometer off-diagonal misalignment angles (B, 3, 3), rad."""
        return self.accel.misalign_rad

    @property
    def accel_matrix(self) -> np.ndarray:
        """Accelerometer sensing matrix I + diag(scale) + misalign (B, 3, 3)."""
        return self.accel.matrix

    def corrupt(self, dtheta_b_rad, dv_b_mps, dt_s: float):
        """Measured increments ``(dtheta_b_rad (K, B, 3), dv_b_mps (K, B, 3))`` from the true
        body-frame increments ``dtheta_b_rad`` (K, 3) rad and ``dv_b_mps`` (K, 3) m/s (or
        (K, B, 3) each) of K consecutive intervals of ``dt_s`` seconds."""
        return self.gyro.apply(dtheta_b_rad, dt_s), self.accel.apply(dv_b_mps, dt_s)
