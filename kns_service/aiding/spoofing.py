"""GNSS spoofing monitor: evidence independent of GNSS that the fixes are counterfeit, for
the B realizations of a NavFilter (docs/spoofing.md). Pure computation.

Two tests, each naming its evidence and its estimated onset:

- **Refused fixes** (a jump, a fast drag-off, meaconing): ``suspect_after`` GNSS positions
  in a row outside the innovation gate (a velocity alone is refused in hard manoeuvres)
  while an independent aid (the Doppler velocity, the
  rotor-drag velocity) is fused, inside its gate and consistent: the INS is confirmed,
  the fixes are not. Onset: the first refused epoch.
- **A pull below the gate** (a slow drag-off the filter follows): while GNSS is fused, the
  independent velocity aid's innovations, turned into the local level frame, acquire a
  mean -- the filter's velocity is pulled off the one the aid measures, in a fixed
  direction (a body-fixed calibration error of the aid turns with the vehicle and averages
  out). Their exponentially weighted mean ``m`` (time constant ``window_s``) is tested
  against its own covariance ``V`` (``m <- l m + (1 - l) z``, ``V <- l^2 V + (1 - l)^2 S``):
  ``g = m^T V^-1 m`` is chi-square with 2 degrees of freedom for white innovations, and
  the alarm is ``g`` above its ``false_alarm_probability`` quantile (2e-6: 26.2, above the
  largest g of 230 nominal paper-rvs runs, 21.0). Onset: the last time
  ``g`` was below 2 (its mean) before the alarm, less a window. Armed only after GNSS has
  been fused ``arm_after_s`` since its last acquisition (the aid's calibration settles).

At a detection 10 s or more after its onset the Doppler's calibration, which a spoof below
the gates pulls while GNSS is fused, is put back to its value before the onset
(:meth:`SpoofMonitor.calibration`).

A suspected receiver is refused (not fused, not reset onto) until its fixes agree with the
INS for ``readmit_s`` without a break: each inside the gates, and the weighted mean of their
horizontal velocity innovations (the same test as the pull's) below its 99 % quantile -- a
slow drag-off passes every gate but keeps a mean.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.special import chdtri

from ..configschema import param

EVIDENCE_NAMES = {"doppler": "Doppler velocity", "drag": "rotor-drag velocity"}
# aids precise enough to testify against GNSS: the Doppler (about 0.3 m/s per sample); the
# rotor-drag model (about 5 m/s per 0.2 s window in velocity terms, its wind state absorbing
# any slow offset) is consistent with almost anything and only spares the INS a reset (its
# innovations do feed a pull test of their own: velocity_aid("drag", ...))
WITNESS_AIDS = ("Doppler velocity",)
MEAN_G = 2.0                       # mean of chi-square(2): "no pull" level for the onset
READMIT_G = float(chdtri(2, 0.01))   # 9.2: the refused fixes' velocity mean is no pull
INDEPENDENT_AID_MAX_AGE_S = 2.0    # an aid counts while its latest update is this recent
# the Doppler's calibration, learnt against GNSS: a spoof below the gates pulls it too, so
# at a detection it is put back to its value at the estimated onset (kept every
# CALIBRATION_PERIOD_S for CALIBRATION_HISTORY_S)
CALIBRATION_BLOCKS = ("gamma", "tau_rvs", "k_rvs")
CALIBRATION_PERIOD_S = 1.0
CALIBRATION_HISTORY_S = 600.0
# a detection this soon after its onset leaves the calibration as it is: it is learnt over
# minutes, seconds of a spoof have not moved it (and decoupling it would lose information)
CALIBRATION_PULL_MIN_S = 10.0


@dataclass(frozen=True)
class SpoofConfig:
    """The spoofing monitor's tests and the re-admission of GNSS."""

    enabled: bool = param(True, doc="test GNSS against the independent aids")
    # 2: the nominal paper-rvs Monte Carlo (230 runs) raised no alarm with 2 either, and the
    # 2 m/s drag-off is caught within 5 s (3 took 6 s at worst)
    suspect_after: int = param(2, min=1, max=100,
                               doc="GNSS positions in a row refused by the gate while an "
                                   "independent aid confirms the INS -> spoofing suspected")
    window_s: float = param(20.0, min=1.0, max=600.0, unit="s",
                            doc="time constant of the pull test's weighted mean")
    # the nominal Monte Carlo (paper-rvs, 230 runs, 300 s of GNSS and Doppler each): the
    # largest g 21.0, its 99th percentile 18.9; 2e-6 puts the alarm at 26.2
    false_alarm_probability: float = param(2e-6, min=1e-15, max=0.1,
                                           doc="per test of the pull (chi-square 2 dof "
                                               "tail); set from the nominal Monte Carlo")
    arm_after_s: float = param(60.0, min=0.0, max=3600.0, unit="s",
                               doc="the pull test waits this long after a GNSS acquisition")
    rollback_max_s: float = param(
        60.0, min=0.0, max=600.0, unit="s",
        doc="at a detection the fusion core goes back to its state when GNSS was last "
            "known clean, at most this far (and 6000 IMU samples: 60 s at 100 Hz), and re-runs "
            "the other sensors without GNSS, the spoof's pull removed; the re-run blocks "
            "the fusion loop for its CPU time, about 1/70 of the span at 100 Hz; "
            "0 = no rollback")
    readmit_s: float = param(30.0, min=0.0, max=3600.0, unit="s",
                             doc="a suspected receiver is fused again after agreeing with "
                                 "the INS this long")

    @property
    def threshold(self) -> float:
        """Alarm level of the pull statistic g."""
        return float(chdtri(2, self.false_alarm_probability))


def independent_aid(filt, t_s: float, names=tuple(EVIDENCE_NAMES)) -> list[str | None]:
    """Per realization, the first aid of ``names`` that sides with the INS now (its latest
    update at most INDEPENDENT_AID_MAX_AGE_S old and inside the gate, its windowed NIS
    consistent), or None."""
    out: list[str | None] = [None] * filt.B
    for name in names:
        r = filt.test_ratios.get(name)
        if r is None or t_s - r[1] > INDEPENDENT_AID_MAX_AGE_S:
            continue
        ok = (r[0] <= 1.0) & ~filt.nis.inconsistent(name)
        for b in np.flatnonzero(ok):
            out[b] = out[b] or EVIDENCE_NAMES[name]
    return out


def level_velocity_innovation(filt, z, H, R):
    """A velocity aid's innovation (B, 2) turned into the level frame (north, east; m/s,
    filter minus aid) through the block of H on the horizontal velocity error, with its
    covariance (B, 2, 2), and where that block is invertible (B,); None without a velocity
    block."""
    L = filt.layout
    block = "dv" if "dv" in L else "dv_h"
    if block not in L:
        return None
    filt.propagate_covariance()
    innov = z - np.einsum("bij,bj->bi", H, filt.x)
    S = H @ filt.P @ np.swapaxes(H, -1, -2) + R
    i = L[block].start
    A = H[:, :, i:i + 2]                                  # d z / d dv_NE (B, 2, 2)
    ok = np.abs(np.linalg.det(A)) > 1e-6
    A_inv = np.linalg.inv(np.where(ok[:, None, None], A, np.eye(2)))
    return (np.einsum("bij,bj->bi", A_inv, innov), A_inv @ S @ np.swapaxes(A_inv, -1, -2),
            ok)


class _Pull:
    """Weighted mean of one aid's level-frame velocity innovations (B, 2) and its covariance."""

    def __init__(self, batch: int):
        self.m = np.zeros((batch, 2))
        self.V = np.zeros((batch, 2, 2))
        self.t_s = np.full(batch, np.nan)
        self.quiet_s = np.full(batch, np.nan)       # last time g was at most its mean

    def reset(self, mask) -> None:
        self.m[mask] = 0.0
        self.V[mask] = 0.0
        self.t_s[mask] = np.nan
        self.quiet_s[mask] = np.nan

    def g(self) -> np.ndarray:
        det = self.V[:, 0, 0] * self.V[:, 1, 1] - self.V[:, 0, 1] ** 2
        ok = det > 0.0
        det = np.where(ok, det, 1.0)
        m0, m1 = self.m[:, 0], self.m[:, 1]
        q = (self.V[:, 1, 1] * m0**2 - 2.0 * self.V[:, 0, 1] * m0 * m1
             + self.V[:, 0, 0] * m1**2) / det
        return np.where(ok, q, 0.0)


class SpoofMonitor:
    """Spoofing tests for B realizations (see the module docstring)."""

    def __init__(self, cfg: SpoofConfig, batch: int):
        self.cfg = cfg
        self.B = batch
        self.suspected = np.zeros(batch, bool)
        self.onset_s = np.full(batch, np.nan)          # estimated onset of the current spell
        self._declared_s = np.full(batch, np.nan)      # ... and its detection
        self.clean_until_s = np.full(batch, np.nan)    # GNSS clean until then (rollback)
        self.detected_s = np.full(batch, np.nan)       # first detection
        self.detections = np.zeros(batch, int)
        self.readmissions = np.zeros(batch, int)
        self.evidence: list[str] = [""] * batch
        self.armed_from_s = np.full(batch, np.inf)     # the pull test's start
        self._agree_since = np.full(batch, np.nan)
        self._pulls: dict[str, _Pull] = {}
        self._refused = _Pull(batch)                   # the refused fixes' velocity mean
        self._threshold = cfg.threshold
        self.g_max = np.zeros(batch)                   # largest pull statistic seen (tuning)
        self._calibrations: deque = deque()            # (t_s, values, variances) by block
        self._restore = np.zeros(batch, bool)          # detected: the onset's calibration due
        self.calibration_restores = np.zeros(batch, int)

    # --- what the controls report -------------------------------------------------------
    def gnss_acquired(self, t_s: float, mask) -> None:
        """A GNSS (re)acquisition: the pull test restarts, armed ``arm_after_s`` later."""
        mask = np.asarray(mask, bool)
        self.armed_from_s[mask] = t_s + self.cfg.arm_after_s
        for p in self._pulls.values():
            p.reset(mask)

    def velocity_aid(self, name: str, t_s: float, dv_l_mps, S_l, used, gnss_fused) -> None:
        """One update of the aid ``name``: its innovation turned into the local level frame
        (B, 2) (north, east; filter minus aid, m/s) and its covariance S_l (B, 2, 2), for
        the realizations ``used``; ``gnss_fused`` (B,): those fusing GNSS now."""
        if not self.cfg.enabled:
            return
        p = self._pulls.get(name)
        if p is None:
            p = self._pulls[name] = _Pull(self.B)
        use = np.asarray(used, bool) & np.asarray(gnss_fused, bool) & (t_s >= self.armed_from_s)
        p.reset(~np.asarray(gnss_fused, bool))
        if not use.any():
            return
        self._ewma(p, t_s, dv_l_mps, S_l, use)
        g = p.g()
        self.g_max = np.where(use, np.maximum(self.g_max, g), self.g_max)
        p.quiet_s = np.where(use & ((g <= MEAN_G) | ~np.isfinite(p.quiet_s)), t_s, p.quiet_s)
        alarm = use & (g > self._threshold) & ~self.suspected
        if alarm.any():
            speed = np.hypot(p.m[:, 0], p.m[:, 1])
            az = np.degrees(np.arctan2(p.m[:, 1], p.m[:, 0])) % 360.0
            for b in np.flatnonzero(alarm):
                self._declare(b, t_s, p.quiet_s[b] - self.cfg.window_s, p.quiet_s[b], (
                    f"the {EVIDENCE_NAMES.get(name, name)} disagrees with GNSS by "
                    f"{speed[b]:.2f} m/s towards {az[b]:.0f} deg"))

    def calibration(self, filt, t_s: float) -> None:
        """Keep the history of ``filt``'s Doppler calibration (CALIBRATION_BLOCKS); where a
        detection came CALIBRATION_PULL_MIN_S or more after its onset, put back the
        calibration of the latest time before the onset, with the larger of that time's
        and the current variances, decoupled from the other states
        (NavFilter.restore_estimates)."""
        blocks = [b for b in CALIBRATION_BLOCKS if b in filt.layout]
        if not (self.cfg.enabled and blocks):
            return
        hist = self._calibrations
        if self._restore.any() and hist:
            times = np.array([h[0] for h in hist])
            k = np.searchsorted(times, self.onset_s, side="right") - 1
            due = self._restore & (k >= 0) & (t_s - self.onset_s >= CALIBRATION_PULL_MIN_S)
            values = {n: filt.est.extra[n].copy() for n in blocks}
            variances = {n: np.zeros_like(values[n]) for n in blocks}
            for b in np.flatnonzero(due):
                _, v, var = hist[k[b]]
                for n in blocks:
                    values[n][b], variances[n][b] = v[n][b], var[n][b]
            filt.restore_estimates(due, values, variances)
            self.calibration_restores += due
        self._restore[:] = False
        if not hist or t_s - hist[-1][0] >= CALIBRATION_PERIOD_S:
            L = filt.layout
            hist.append((t_s, {n: filt.est.extra[n].copy() for n in blocks},
                         {n: np.diagonal(filt.P[:, L[n], L[n]], axis1=1, axis2=2).copy()
                          for n in blocks}))
            while t_s - hist[0][0] > CALIBRATION_HISTORY_S:
                hist.popleft()

    def rolled_back(self) -> None:
        """The filter was rolled back to before the onset (FusionCore's rollback): the
        calibration it restored supersedes putting back the onset's."""
        self._restore[:] = False

    def refused_fixes(self, t_s: float, first_refused_s, mask, aid: list) -> None:
        """GNSS epochs refused by the gate ``suspect_after`` times in a row, the first at
        ``first_refused_s`` (B,), while ``aid`` (per realization, a name or None) confirms
        the INS: spoofing suspected where ``mask`` and the aid is one of WITNESS_AIDS."""
        if not self.cfg.enabled:
            return
        for b in np.flatnonzero(np.asarray(mask, bool) & ~self.suspected):
            if aid[b] in WITNESS_AIDS:
                self._declare(b, t_s, first_refused_s[b], first_refused_s[b], (
                    f"fixes in a row outside the innovation gate, "
                    f"the {aid[b]} confirms the INS"))

    def receiver_flag(self, t_s: float, mask, evidence: str) -> None:
        """The receiver itself reports spoofing where ``mask``: suspected now (and not
        re-admitted while it does)."""
        if not self.cfg.enabled:
            return
        self._agree_since[np.asarray(mask, bool)] = np.nan
        for b in np.flatnonzero(np.asarray(mask, bool) & ~self.suspected):
            self._declare(b, t_s, t_s, t_s, evidence)

    def gnss_agreement(self, t_s: float, agree, mask, dv_n_mps, S_n) -> np.ndarray:
        """A fix of a suspected receiver for the realizations ``mask``: ``agree`` (B,) inside
        the gates, its horizontal velocity innovation ``dv_n_mps`` (B, 2) m/s with
        covariance ``S_n`` (B, 2, 2); returns the realizations re-admitted now (agreeing
        ``readmit_s`` without a break)."""
        # fixes from before the detection (a rollback's re-run) do not count
        mask = np.asarray(mask, bool) & self.suspected & (t_s > self._declared_s)
        p = self._refused
        self._ewma(p, t_s, dv_n_mps, S_n, mask)
        agree = np.asarray(agree, bool) & (p.g() <= READMIT_G)
        self._agree_since = np.where(mask & agree & ~np.isfinite(self._agree_since), t_s,
                                     self._agree_since)
        self._agree_since = np.where(mask & ~agree, np.nan, self._agree_since)
        back = mask & agree & (t_s - self._agree_since >= self.cfg.readmit_s)
        self.suspected &= ~back
        self.readmissions += back
        self._agree_since[back] = np.nan
        p.reset(back)
        return back

    def _ewma(self, p: _Pull, t_s: float, dv, S, use) -> None:
        """One step of the weighted mean ``p`` (time constant window_s) where ``use``."""
        dt = np.where(np.isfinite(p.t_s), t_s - p.t_s, 0.0)
        lam = np.exp(-np.maximum(dt, 0.0) / self.cfg.window_s)
        lam = np.where(np.isfinite(p.t_s), lam, 0.0)       # the first sample is the mean
        u = use[:, None]
        p.m = np.where(u, lam[:, None] * p.m + (1.0 - lam)[:, None] * dv, p.m)
        p.V = np.where(u[..., None], (lam**2)[:, None, None] * p.V
                       + ((1.0 - lam) ** 2)[:, None, None] * S, p.V)
        p.t_s = np.where(use, t_s, p.t_s)

    def _declare(self, b: int, t_s: float, onset_s: float, clean_s: float,
                 evidence: str) -> None:
        """Spoofing suspected in realization ``b`` at ``t_s``: the estimated onset, and the
        latest time the evidence still had GNSS clean (the pull test: its statistic at its
        mean; a rollback goes back to it)."""
        self.suspected[b] = True
        self._declared_s[b] = t_s
        self.clean_until_s[b] = clean_s if np.isfinite(clean_s) else t_s
        self.onset_s[b] = onset_s if np.isfinite(onset_s) else t_s
        if not np.isfinite(self.detected_s[b]):
            self.detected_s[b] = t_s
        self.detections[b] += 1
        self._restore[b] = True
        self.evidence[b] = evidence
        self._agree_since[b] = np.nan
        self._refused.reset(np.arange(self.B) == b)
