"""Truth model of the autopilot's own attitude estimate (its AHRS / EKF, what MAVLink
ATTITUDE carries): the true roll, pitch and yaw plus a constant error per realization and a
small white jitter. The numbers are those of a healthy ArduPilot EKF3 on a MEMS IMU with a
compass (tilt well under a degree, heading a degree or two)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kns_service.configschema import param


@dataclass(frozen=True)
class AhrsErrorConfig:
    """Errors of the autopilot's attitude estimate (1 sigma)."""

    rate_hz: float = param(10.0, min=0.1, max=400.0, unit="Hz", doc="ATTITUDE rate")
    tilt_bias_sigma_deg: float = param(0.3, min=0.0, unit="deg")
    yaw_bias_sigma_deg: float = param(1.5, min=0.0, unit="deg")
    jitter_sigma_deg: float = param(0.05, min=0.0, unit="deg", doc="white, per sample")


class AhrsErrorModel:
    """Truth autopilot attitude of ``batch`` realizations."""

    def __init__(self, cfg: AhrsErrorConfig, batch: int, rng: np.random.Generator):
        self.cfg = cfg
        self.batch = int(batch)
        self._rng = rng
        sig = np.radians([cfg.tilt_bias_sigma_deg, cfg.tilt_bias_sigma_deg, cfg.yaw_bias_sigma_deg])
        #: constant (roll, pitch, yaw) errors (B, 3), rad
        self.bias_rad = sig * rng.standard_normal((self.batch, 3))

    def measure(self, traj, t_epochs_s) -> np.ndarray:
        """(roll, pitch, yaw) reported at ``t_epochs_s`` (J,) s along ``traj``: (J, B, 3) rad,
        yaw wrapped to (-pi, pi]."""
        t = np.atleast_1d(np.asarray(t_epochs_s, dtype=float))
        euler = traj.state_at(t).euler_rad[:, None, :] + self.bias_rad[None]
        euler = euler + np.radians(self.cfg.jitter_sigma_deg) * self._rng.standard_normal(euler.shape)
        euler[..., 2] = np.angle(np.exp(1j * euler[..., 2]))
        return euler
