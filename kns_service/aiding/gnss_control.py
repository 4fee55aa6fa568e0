"""Control of GNSS fusion, apart from its math: when to acquire (reset position and
velocity to the fix, align heading from velocity), when to fuse, when to re-acquire."""
from __future__ import annotations

import numpy as np

from ..nav.alignment import heading_from_velocity
from ..nav.attitude import quat_mul, quat_normalize, rotvec_to_quat, wrap_pi
from ..nav.filter import REFERENCE_GATE_PROBABILITY
from ..nav.kalman import chi2_gate
from .gnss import (GnssEpoch, position_measurement, position_white_sigma_m,
                   velocity_measurement, velocity_white_sigma_mps)
from .spoofing import SpoofMonitor

HEADING_ALIGN_MIN_SPEED_MPS = 5.0
HEADING_PENDING_MAX_FUSE_SPEED_MPS = 0.2
# heading sigma after the alignment from velocity: this many GNSS velocity sigmas and the
# INS velocity's own cross-track sigma (the part a heading error does not explain) over
# the speed, combined with a floor
HEADING_ALIGN_VEL_SIGMAS = 3.0
HEADING_ALIGN_SIGMA_FLOOR_RAD = np.radians(0.2)
RESET_VEL_SIGMA_MPS = 0.1               # velocity sigma (white part) after a reset to a fix


class GnssControl:
    """GNSS acquisition and fusion for the B realizations of a NavFilter.

    Acquisition (the first valid fix, ``reacquire_after`` consecutive rejected epochs, the
    first valid fix after a gap in valid fixes longer than ``gnss_gap_reset_s``, the next
    valid fix after :meth:`request_reacquire`, or the first fix in motion while the heading
    is still unknown): heading from GNSS velocity against the INS velocity (in motion),
    then position and velocity reset to the fix with the covariance set to match. Each
    acquisition after the first is a reset, counted in ``resets``.

    A reset after rejected epochs or a gap happens only where no independent aid sides with
    the INS (``aid`` of :meth:`handle`: e.g. a Doppler velocity fused and consistent) after
    GNSS and the INS agreed for ``trust_epochs`` fused epochs since the last reset: there
    the fix that disagrees is suspect, not the INS, and the spoofing ``monitor``
    (:class:`SpoofMonitor`) is told; otherwise persistent rejections mean the solution
    diverged: the reset is counted in ``divergence_resets``. A receiver the monitor
    suspects is refused -- neither fused nor reset onto, counted in ``refused_epochs`` --
    its fixes only tested against the INS until the monitor re-admits it."""

    def __init__(self, cfg, batch: int, reacquire_after: int = 10,
                 heading_unknown: bool = False, heading_aligner: str = "velocity",
                 monitor: SpoofMonitor | None = None):
        """``heading_unknown``: the INS starts without a heading. ``heading_aligner``:
        ``"velocity"`` = aligned here from GNSS velocity against the INS velocity (when
        ``cfg.gnss_heading_alignment``); ``"external"`` = by the caller (the yaw estimator
        of :mod:`.yaw_gsf`), who says so with :meth:`heading_aligned`. ``monitor``: the
        spoofing monitor shared with the other aids (default: one of its own)."""
        self.cfg = cfg
        self.monitor = monitor or SpoofMonitor(cfg.spoofing, batch)
        self.acquired = np.zeros(batch, bool)
        self.aligns_heading = heading_aligner == "velocity" and cfg.gnss_heading_alignment
        # heading still to be aligned (the vehicle was too slow, or the aligner not sure)
        self.heading_pending = np.full(batch, heading_unknown and (
            self.aligns_heading or heading_aligner == "external"))
        self.consecutive_rejections = np.zeros(batch, int)
        self.resets = np.zeros(batch, int)
        self.reacquire_after = reacquire_after
        self.last_valid_s = np.full(batch, -np.inf)     # previous valid epoch
        self.forced = np.zeros(batch, bool)             # reset to the next valid fix
        self.refused_epochs = np.zeros(batch, int)
        self.divergence_resets = np.zeros(batch, int)
        self.first_rejected_s = np.full(batch, np.nan)  # of the current run of refused positions
        self.consecutive_pos_rejections = np.zeros(batch, int)
        # the independent aid siding with the INS at the first rejection of the run: a pull
        # of the filter by the refused fixes may make the aid look inconsistent afterwards
        self._aid_at_first: list = [None] * batch
        self.trust_epochs = 2 * reacquire_after
        self.fused_since_reset = np.zeros(batch, int)   # epochs fused inside the gate

    def heading_aligned(self, mask=True) -> None:
        """The caller aligned the heading (``heading_aligner="external"``): GNSS is fused
        again after a reset of position and velocity to the next valid fix (the INS
        velocity was integrated with the wrong heading meanwhile)."""
        m = np.broadcast_to(mask, self.heading_pending.shape)
        self.heading_pending &= ~m
        self.forced |= m & self.acquired

    def request_reacquire(self, mask=True) -> None:
        """Re-acquire (reset to) the next valid fix whatever the other aids say: the caller
        knows the INS coasted unobserved (e.g. over a gap in the IMU data)."""
        self.forced |= np.broadcast_to(mask, self.forced.shape)

    def handle(self, filt, ep: GnssEpoch, aid: list | None = None) -> None:
        """Process one GNSS epoch. ``aid``: per realization, the name of an aid independent
        of GNSS that currently sides with the INS, or None (see the class docstring)."""
        valid = np.asarray(ep.valid, bool)
        mon = self.monitor
        aid = [None] * filt.B if aid is None else aid
        independent = (np.array([a is not None for a in aid])
                       & (self.fused_since_reset >= self.trust_epochs))
        speed_gnss = np.hypot(ep.v_n_mps[:, 0], ep.v_n_mps[:, 1])
        acquire = valid & ~self.acquired
        refused = valid & self.acquired & mon.suspected
        if refused.any():
            agree, dv_n, S_n = self._agrees(filt, ep, refused)
            back = mon.gnss_agreement(ep.t_s, agree, refused, dv_n, S_n)
            refused &= ~back
            self.consecutive_rejections[back] = 0
            self.consecutive_pos_rejections[back] = 0
        self.refused_epochs += refused
        gap = ep.t_s - self.last_valid_s > self.cfg.gnss_gap_reset_s
        stuck = self.consecutive_rejections >= self.reacquire_after
        again = (valid & self.acquired & ~refused
                 & (self.forced | ((stuck | gap) & ~independent)))
        self.divergence_resets += again & stuck & ~self.forced
        self.forced &= ~(valid & ~refused)
        # the alignment compares the two velocity directions: both must be fast enough, or
        # the reset to the fix would leave nothing to compare at the next epoch (only
        # while the heading is pending does the INS speed matter)
        speed_ins = np.zeros(filt.B)
        if self.heading_pending.any():
            v_ins = filt.history_at(np.full(filt.B, ep.t_s) - filt.est.tau_gnss_s)[0]
            speed_ins = np.hypot(v_ins[:, 0], v_ins[:, 1])
        late_heading = (valid & self.acquired & ~again & self.heading_pending & self.aligns_heading
                        & (np.minimum(speed_gnss, speed_ins) >= HEADING_ALIGN_MIN_SPEED_MPS))
        # with the heading unknown the INS velocity has no direction: fuse only at rest
        speed = np.maximum(speed_gnss, speed_ins)
        creeping = self.heading_pending & (speed > HEADING_PENDING_MAX_FUSE_SPEED_MPS)
        fuse = valid & self.acquired & ~again & ~late_heading & ~creeping & ~refused
        if fuse.any():
            self._fuse(filt, ep, fuse)
            for b in np.flatnonzero(fuse & (self.consecutive_pos_rejections == 1)):
                self._aid_at_first[b] = aid[b] if independent[b] else None
            # a run of refused positions: a velocity alone is refused in hard manoeuvres (the
            # latency model's doubt), for ten epochs and more in a take-off run
            run = self.consecutive_pos_rejections >= mon.cfg.suspect_after
            mon.refused_fixes(ep.t_s, self.first_rejected_s, fuse & run, self._aid_at_first)
        self.resets += again | late_heading
        reset = acquire | again | late_heading
        if reset.any():
            self._acquire(filt, ep, reset)
        self.last_valid_s = np.where(valid, ep.t_s, self.last_valid_s)

    def _measurements(self, filt, ep):
        """The fix's (name, innovation, H, R) updates, position (when used) then velocity,
        each built when it is reached (after the update before it)."""
        cfg, L = self.cfg, filt.layout
        if cfg.gnss_use_position and "dr" in L:
            yield ("gnss_pos",) + position_measurement(filt, L, ep, cfg.gnss_pos_white_sigma_m)
        yield ("gnss_vel",) + velocity_measurement(filt, L, ep, cfg.gnss_vel_sigma_mps,
                                                   cfg.gnss_use_vertical_velocity)

    def _fuse(self, filt, ep, mask) -> None:
        rejected = np.zeros_like(mask)
        for name, z, H, R in self._measurements(filt, ep):
            rejected |= filt.apply_update(name, z, H, R, mask=mask).rejected_gate
            if name == "gnss_pos":
                self.first_rejected_s = np.where(           # a run of refused positions
                    mask & rejected & (self.consecutive_pos_rejections == 0), ep.t_s,
                    self.first_rejected_s)
                self.consecutive_pos_rejections = np.where(
                    mask, np.where(rejected, self.consecutive_pos_rejections + 1, 0),
                    self.consecutive_pos_rejections)
        self.consecutive_rejections = np.where(mask, np.where(rejected,
                                               self.consecutive_rejections + 1, 0),
                                               self.consecutive_rejections)
        self.fused_since_reset += mask & ~rejected

    def _agrees(self, filt, ep, mask):
        """A refused receiver's fix tested without an update: (B,) whether it is inside the
        position and velocity gates, and its horizontal velocity innovation (B, 2) m/s
        (north, east; fix minus INS) with that innovation's covariance (B, 2, 2)."""
        cfg = self.cfg
        gate_p = (cfg.gate_probability if cfg.gate_probability < 1.0
                  else REFERENCE_GATE_PROBABILITY)
        ok = mask.copy()
        for name, z, H, R in self._measurements(filt, ep):
            st = filt.apply_update(name, z, H, R, mask=np.zeros(filt.B, bool))
            ok &= st.nis <= chi2_gate(z.shape[1], gate_p)
        S = H @ filt.P @ np.swapaxes(H, -1, -2) + R              # the velocity's
        return ok, -st.innovation[:, :2], S[:, :2, :2]

    def _acquire(self, filt, ep, mask) -> None:
        cfg, L = self.cfg, filt.layout
        v_ins, a_n, _ = filt.history_at(np.full(filt.B, ep.t_s) - filt.est.tau_gnss_s)
        # in-motion heading: the INS velocity is rotated from the true one by the heading
        # error (dominant before GNSS); rotate the attitude back about the Down axis.
        psi_gnss = heading_from_velocity(ep.v_n_mps, HEADING_ALIGN_MIN_SPEED_MPS)
        psi_ins = heading_from_velocity(v_ins, HEADING_ALIGN_MIN_SPEED_MPS)
        # only at the first acquisition or while the heading is unknown: a re-acquisition
        # after a gap keeps the heading the filter has
        first = mask & (~self.acquired | self.heading_pending)
        aligned = (first & np.isfinite(psi_gnss) & np.isfinite(psi_ins)
                   & self.aligns_heading)
        d_psi = np.where(aligned, wrap_pi(psi_ins - psi_gnss), 0.0)
        s = filt.ins.state
        rot = np.zeros((filt.B, 3))
        rot[:, 2] = -d_psi
        s.q_nb = quat_normalize(quat_mul(rotvec_to_quat(rot), s.q_nb))
        self.heading_pending &= ~aligned
        if aligned.any() and "psi" in L:
            speed = np.maximum(np.hypot(ep.v_n_mps[:, 0], ep.v_n_mps[:, 1]), 1.0)
            sig_v = np.hypot(HEADING_ALIGN_VEL_SIGMAS * cfg.gnss_vel_sigma_mps,
                             _cross_track_sigma_mps(filt, ep.v_n_mps))
            sig = np.hypot(sig_v / speed, HEADING_ALIGN_SIGMA_FLOOR_RAD)
            filt.reset_states("psi", 2, sig, aligned)
            if "tau_gnss" in L:
                # what the latency state learnt with a wrong heading is not to be trusted
                tau_s, sigma_s = filt.tau_gnss_prior
                filt.est.tau_gnss_s[aligned] = tau_s
                filt.reset_states("tau_gnss", 0, sigma_s, aligned)
        c, sn = np.cos(-d_psi), np.sin(-d_psi)               # the INS acceleration, turned
        a_n = np.stack([c * a_n[:, 0] - sn * a_n[:, 1], sn * a_n[:, 0] + c * a_n[:, 1],
                        a_n[:, 2]], axis=-1)
        v_now = ep.v_n_mps + a_n * filt.est.tau_gnss_s[:, None]   # latency-compensated
        sigma_pos = position_white_sigma_m(filt, L, ep, cfg.gnss_pos_white_sigma_m)
        # the fix's velocity is tau late: the compensation a_n tau is as good as tau is known
        sigma_vel = np.repeat(velocity_white_sigma_mps(filt, L, ep, RESET_VEL_SIGMA_MPS)[:, None],
                              3, axis=1)
        if "tau_gnss" in L:
            i = L["tau_gnss"].start
            sigma_tau = np.sqrt(np.maximum(filt.P[:, i, i], 0.0))
            sigma_vel = np.hypot(sigma_vel, np.abs(a_n) * sigma_tau[:, None])
        filt.reset_position_velocity(ep.lat_rad, ep.lon_rad, ep.h_m, v_now, sigma_pos,
                                     sigma_vel, mask=mask)
        if "psi" in L and (mask & self.heading_pending).any():
            # heading still unknown: keep the filter off it until the alignment in motion
            filt.reset_states("psi", 2, 0.0, mask & self.heading_pending)
        self.acquired |= mask
        self.monitor.gnss_acquired(ep.t_s, mask)
        self.consecutive_rejections[mask] = 0
        self.consecutive_pos_rejections[mask] = 0
        self.fused_since_reset[mask] = 0


def _cross_track_sigma_mps(filt, v_n_mps):
    """1-sigma (B,) of the INS velocity error across the track of ``v_n_mps``, given the
    heading error: the part of the velocity uncertainty an alignment of the heading from
    velocity cannot remove (tilt and bias effects, noise; all of it while the heading is
    unknown and its state held at zero). Schur complement of P on (dv, psi_D)."""
    L = filt.layout
    if "dv" in L:
        iv = [L["dv"].start, L["dv"].start + 1]
    elif "dv_h" in L:
        iv = [L["dv_h"].start, L["dv_h"].start + 1]
    else:
        return np.zeros(filt.B)
    P = filt.ins_covariance_now()
    speed = np.maximum(np.hypot(v_n_mps[:, 0], v_n_mps[:, 1]), 1e-9)
    u = np.stack([-v_n_mps[:, 1], v_n_mps[:, 0]], axis=-1) / speed[:, None]
    var = np.einsum("bi,bij,bj->b", u, P[:, iv][:, :, iv], u)
    if "psi" in L:
        k = L["psi"].start + 2
        p_vk = np.einsum("bi,bi->b", u, P[:, iv, k])
        p_kk = P[:, k, k]
        var = var - np.where(p_kk > 0.0, p_vk**2 / np.where(p_kk > 0.0, p_kk, 1.0), 0.0)
    return np.sqrt(np.maximum(var, 0.0))
