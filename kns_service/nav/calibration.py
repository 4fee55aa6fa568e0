"""Calibration learnt in flight: the slowly varying sensor errors a restart should not
forget, read from a NavFilter and set back into a new one as its prior.

Quantities (one realization; the state block, the estimate it lives in, its unit):

    bg        gyro bias, body frame                          rad/s   est.gyro_bias_radps
    ba        accelerometer bias, body frame                 m/s^2   est.accel_bias_mps2
    sg, sa    gyro / accelerometer scale factor errors       -       est.gyro_scale, accel_scale
    tau_gnss  GNSS velocity latency                          s       est.tau_gnss_s
    gamma     RVS antenna misalignment (small angles)        rad     est.extra["gamma"]
    tau_rvs   RVS (Doppler) velocity latency                 s       est.extra["tau_rvs"]
    k_rvs     Doppler scale factor error                     -       est.extra["k_rvs"]
    drag_mu   rotor-drag coefficient, body x, y              1/s     est.extra["drag_mu"]
    drag_c    rotor-drag model constant, body x, y           m/s^2   est.extra["drag_c"]

(The wind is weather, not calibration: it is not kept.)

A calibration is ``{block: {"value": [...], "sigma": [...]}}`` with the filter's 1-sigma
(square roots of the covariance diagonal) beside each value. Pure: no I/O.
"""
from __future__ import annotations

import numpy as np

# block -> (SensorEstimates attribute, key in est.extra or None)
CALIBRATION_BLOCKS = {
    "bg": ("gyro_bias_radps", None),
    "ba": ("accel_bias_mps2", None),
    "sg": ("gyro_scale", None),
    "sa": ("accel_scale", None),
    "tau_gnss": ("tau_gnss_s", None),
    "gamma": ("extra", "gamma"),
    "tau_rvs": ("extra", "tau_rvs"),
    "k_rvs": ("extra", "k_rvs"),
    "drag_mu": ("extra", "drag_mu"),
    "drag_c": ("extra", "drag_c"),
}


def _estimate(filt, block: str) -> np.ndarray:
    attr, key = CALIBRATION_BLOCKS[block]
    e = getattr(filt.est, attr)
    return e[key] if key is not None else e


def extract(filt, b: int = 0) -> dict[str, dict[str, list[float]]]:
    """The calibration of realization ``b`` of ``filt`` (blocks its layout has)."""
    out = {}
    for block in CALIBRATION_BLOCKS:
        if block not in filt.layout:
            continue
        sl = filt.layout[block]
        value = np.atleast_1d(_estimate(filt, block)[b]).astype(float)
        sigma = np.sqrt(np.maximum(np.diag(filt.P[b])[sl], 0.0))
        out[block] = {"value": value.tolist(), "sigma": sigma.tolist()}
    return out


def apply(filt, calibration: dict) -> list[str]:
    """Set ``calibration`` as the prior of every realization of ``filt``: the estimates
    take the stored values, the blocks' variances the stored sigma^2 (correlations with the
    rest cleared). Blocks the filter does not have, or of the wrong size, are skipped.
    Returns the blocks applied."""
    done = []
    for block, entry in calibration.items():
        if block not in CALIBRATION_BLOCKS or block not in filt.layout:
            continue
        sl = filt.layout[block]
        value = np.asarray(entry["value"], float)
        sigma = np.asarray(entry["sigma"], float)
        if value.shape != (sl.stop - sl.start,) or sigma.shape != value.shape:
            continue
        if not (np.isfinite(value).all() and np.isfinite(sigma).all() and (sigma >= 0).all()):
            continue
        est = _estimate(filt, block)
        if est.ndim == 1:
            est[:] = value[0]
        else:
            est[:] = value
        every = np.ones(filt.B, bool)
        for i, s in enumerate(sigma):
            filt.reset_states(block, i, s, every)
        done.append(block)
    if "tau_gnss" in done:
        filt.tau_gnss_prior = (float(np.atleast_1d(calibration["tau_gnss"]["value"])[0]),
                               float(np.atleast_1d(calibration["tau_gnss"]["sigma"])[0]))
    return done
