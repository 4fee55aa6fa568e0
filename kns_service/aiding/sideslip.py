"""Fixed-wing zero sideslip: in coordinated flight the air-relative velocity has no body-y
component (the synthetic sideslip fusion of ArduPilot's EKF for planes). With the
horizontal wind w_n as states (shared with the rotor-drag model's block), the pseudo-
measurement 0 = u_y, u = C_bn (v_n - w_n), ties the INS velocity to the heading: on a
straight leg the lateral velocity, and over a turn, as the body y axis sweeps round, every
horizontal direction. It learns the wind while GNSS is fused and holds the velocity in a
GNSS outage. No airspeed is needed.

With the estimates, x_w = w - w^ and C = C_bn^, z = u_y^ - 0 is to first order (the same
error conventions as aiding.drag):

    dz/d(dv) = C[y, :]      dz/d(psi) = -(C [(v_n - w_n) x])[y, :]      dz/d(w) = C[y, NE]
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..configschema import param
from ..nav.attitude import quat_to_dcm, skew


@dataclass(frozen=True)
class SideslipConfig:
    """The filter's belief about a fixed-wing's sideslip (off for other vehicles)."""

    enabled: bool = param(False, doc="fuse zero sideslip (fixed-wing only)")
    period_s: float = param(3.0, min=0.05, max=10.0, unit="s",
                            doc="one update each: a real sideslip is correlated over "
                                "seconds (a turn's entry, gusts), so updates closer than "
                                "that would count the same error as new information")
    sigma_mps: float = param(1.0, min=0.01, unit="m/s",
                             doc="1 sigma of the body-y air velocity about zero (3 deg of "
                                 "sideslip at 19 m/s; gusts, uncoordinated turns)")
    min_speed_mps: float = param(8.0, min=0.0, unit="m/s",
                                 doc="fused while the INS ground speed is above this "
                                     "(flying, not taxiing)")
    wind_sigma_mps: float = param(5.0, min=0.0, unit="m/s", doc="initial wind, per axis")
    wind_psd_m2ps3: float = param(0.01, min=0.0, unit="(m/s)^2/s", doc="wind random walk")


def sideslip_measurement(nav, layout, cfg: SideslipConfig):
    """(innovation (B,1), H (B,1,n), R (B,1,1)) of zero body-y air velocity at the INS
    solution's time: the predicted u_y (m/s) minus 0."""
    st = nav.ins.state
    w_n = np.zeros((nav.B, 3))
    w_n[:, :2] = nav.est.extra["wind"]
    C_bn = np.swapaxes(quat_to_dcm(st.q_nb), -1, -2)
    v_rel_n = st.v_n_mps - w_n
    c_y = C_bn[:, 1, :]                                      # (B, 3)
    z = np.einsum("bi,bi->b", c_y, v_rel_n)[:, None]
    H = np.zeros((nav.B, 1, layout.n))
    H[:, 0, layout["dv"]] = c_y
    H[:, 0, layout["psi"]] = -np.einsum("bi,bij->bj", c_y, skew(v_rel_n))
    H[:, 0, layout["wind"]] = c_y[:, :2]
    R = np.full((nav.B, 1, 1), cfg.sigma_mps ** 2)
    return z, H, R


class SideslipControl:
    """When to fuse: every ``period_s`` while the ground speed says the vehicle flies."""

    def __init__(self, cfg: SideslipConfig):
        self.cfg = cfg
        self.updates = 0              # tried; the filter counts the gate's rejections
        self._t = 0.0

    def push(self, filt, dt_s: float) -> bool:
        """One IMU interval ending at ``filt.t_s``; whether an update was fused."""
        self._t += dt_s
        if self._t < self.cfg.period_s - 1e-9:
            return False
        self._t = 0.0
        v = filt.ins.state.v_n_mps[0]
        if np.hypot(v[0], v[1]) < self.cfg.min_speed_mps:
            return False
        z, H, R = sideslip_measurement(filt, filt.layout, self.cfg)
        self.updates += 1
        return bool(filt.apply_update("sideslip", z, H, R).accepted[0])
