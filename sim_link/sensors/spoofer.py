"""GNSS threats (spoofing and jamming) applied to what the simulated receiver reports.

A spoofer that captures a receiver makes it report a position and a velocity that agree
with each other (the receiver solves both from the same counterfeit signals), so every
threat here is an apparent offset ``d(t)`` (NED, m) with the velocity offset its rate
``d'(t)``, or an apparent time ``t_app(t)`` at which the truth is taken:

- ``drag_off``: ``|d|`` grows at up to ``rate_mps``, reached with at most ``accel_mps2``
  (``|d| = a t^2 / 2`` until ``a t = rate``, then linear), towards ``azimuth_deg``
  (horizontal), or upwards with ``vertical``;
- ``jump``: a step ``offset_ned_m`` at the start, the velocity unchanged after it;
- ``meaconing``: the receiver reports the solution of ``delay_s`` ago (replayed signals);
- ``time``: the receiver's time is shifted by ``delay_s``: its solution is that of
  ``delay_s`` ago, reached at ``rate_mps`` s/s (a slow walk of the clock; 0 = a step);
- ``jamming``: the reported accuracies and the noise grow by up to ``jam_factor`` over
  ``ramp_s``, then the fixes are lost until the end of the threat.

Each threat lasts ``duration_s`` (inf: to the end); after it the receiver recovers, as a
genuine one does. Pure computation on arrays.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kns_service.configschema import param

THREAT_KINDS = ("drag_off", "jump", "meaconing", "time", "jamming")


@dataclass(frozen=True)
class GnssThreat:
    """One scripted threat to the GNSS receiver (see the module docstring)."""

    kind: str = param(choices=THREAT_KINDS)
    start_s: float = param(min=0.0, unit="s")
    duration_s: float = param(float("inf"), min=0.0, unit="s")
    rate_mps: float = param(0.5, min=0.0, max=50.0, unit="m/s",
                            doc="drag_off: final offset rate; time: clock walk, s/s")
    accel_mps2: float = param(0.5, min=0.001, max=0.5, unit="m/s^2",
                              doc="drag_off: how fast the rate is reached")
    azimuth_deg: float = param(90.0, min=-360.0, max=360.0, unit="deg",
                               doc="drag_off: direction of the offset from north")
    vertical: bool = param(False, doc="drag_off: upwards instead of horizontal")
    offset_ned_m: tuple[float, float, float] = param((50.0, 0.0, 0.0), unit="m",
                                                     doc="jump: the step")
    delay_s: float = param(2.0, min=0.0, max=60.0, unit="s",
                           doc="meaconing, time: how old the reported solution is")
    jam_factor: float = param(20.0, min=1.0, max=1000.0,
                              doc="jamming: largest growth of accuracy and noise")
    ramp_s: float = param(20.0, min=0.0, unit="s", doc="jamming: growth before the loss")

    def active(self, t_s) -> np.ndarray:
        """Where the threat acts at the times ``t_s`` (s)."""
        t = np.asarray(t_s, float)
        return (t >= self.start_s) & (t < self.start_s + self.duration_s)

    def offset(self, t_s) -> tuple[np.ndarray, np.ndarray]:
        """Apparent position offset (J, 3) NED m and its rate (J, 3) m/s at ``t_s`` (J,)."""
        t = np.asarray(t_s, float)
        on = self.active(t)
        tau = np.where(on, t - self.start_s, 0.0)
        d, rate = np.zeros(t.shape + (3,)), np.zeros(t.shape + (3,))
        if self.kind == "jump":
            d[on] = self.offset_ned_m
        elif self.kind == "drag_off":
            a, r = self.accel_mps2, self.rate_mps
            t_ramp = r / a
            mag = np.where(tau < t_ramp, 0.5 * a * tau**2, 0.5 * r * t_ramp + r * (tau - t_ramp))
            mag_rate = np.minimum(a * tau, r)
            if self.vertical:
                u = np.array([0.0, 0.0, -1.0])
            else:
                az = np.radians(self.azimuth_deg)
                u = np.array([np.cos(az), np.sin(az), 0.0])
            d = np.where(on[..., None], mag[..., None] * u, 0.0)
            rate = np.where(on[..., None], mag_rate[..., None] * u, 0.0)
        return d, rate

    def apparent_time(self, t_s) -> np.ndarray:
        """The time (J,) s whose truth the receiver reports at ``t_s`` (J,)."""
        t = np.asarray(t_s, float)
        if self.kind not in ("meaconing", "time"):
            return t
        on = self.active(t)
        lag = np.full(t.shape, self.delay_s)
        if self.kind == "time" and self.rate_mps > 0.0:
            lag = np.minimum(self.rate_mps * (t - self.start_s), self.delay_s)
        return np.where(on, t - np.maximum(lag, 0.0), t)

    def jamming(self, t_s) -> tuple[np.ndarray, np.ndarray]:
        """(noise and accuracy factor (J,) >= 1, fix lost (J,) bool) at ``t_s`` (J,)."""
        t = np.asarray(t_s, float)
        if self.kind != "jamming":
            return np.ones(t.shape), np.zeros(t.shape, bool)
        on = self.active(t)
        tau = t - self.start_s
        grow = np.where(on, np.minimum(tau / max(self.ramp_s, 1e-9), 1.0), 0.0)
        factor = self.jam_factor ** grow
        return factor, on & (tau >= self.ramp_s)


def apparent_time(threats, t_s) -> np.ndarray:
    """The time (J,) whose truth the receiver reports at ``t_s`` under ``threats``."""
    t_app = np.asarray(t_s, float)
    for th in threats:
        t_app = np.minimum(t_app, th.apparent_time(t_s))
    return t_app


def offsets(threats, t_s) -> tuple[np.ndarray, np.ndarray]:
    """Sum of the threats' apparent offsets (J, 3) NED m and their rates (J, 3) m/s."""
    t = np.asarray(t_s, float)
    d, rate = np.zeros(t.shape + (3,)), np.zeros(t.shape + (3,))
    for th in threats:
        dd, rr = th.offset(t)
        d, rate = d + dd, rate + rr
    return d, rate


def jamming(threats, t_s) -> tuple[np.ndarray, np.ndarray]:
    """(largest noise/accuracy factor (J,), any fix lost (J,)) under ``threats``."""
    t = np.asarray(t_s, float)
    factor, lost = np.ones(t.shape), np.zeros(t.shape, bool)
    for th in threats:
        f, l_ = th.jamming(t)
        factor, lost = np.maximum(factor, f), lost | l_
    return factor, lost
